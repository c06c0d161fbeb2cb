"""The documented plug-in example: a user's embodiment and agent, scored by the suite's command."""
import json
import sys
from pathlib import Path

import pytest
import torch

from umiable_bench import agent as agent_mod
from umiable_bench import cli, registry

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "plugin.py"


@pytest.fixture
def plugin():
    cli.load_plugin(str(EXAMPLE))
    yield sys.modules["plugin"]
    registry.EMBODIMENTS.pop("SlowGantry", None)
    agent_mod.AGENTS.pop("dp_zero_noise", None)


def test_the_users_tracking_cost_gradient_is_autograds_and_matches_finite_differences(plugin):
    env = registry.make("PegInHole", "SlowGantry")
    env.reset(seed=3)
    u = env.unwrapped
    a = torch.zeros(2, 16, 10, dtype=torch.float64)
    a[..., 3], a[..., 7] = 1.0, 1.0  # identity rotations
    a[0, :, 0] = torch.linspace(0.01, 0.3, 16)  # far faster than the gantry: saturates
    a[1, :, 1] = torch.linspace(0.001, 0.01, 16)  # slow: followed, small cost
    a.requires_grad_(True)
    cost = u.tracking_cost(a)
    assert cost[0] > 1e-2 and cost[1] < 1e-8  # the slow one is followed exactly
    g, = torch.autograd.grad(cost.sum(), a)
    d = torch.zeros_like(a)
    d[0, 5, 0] = 1e-6
    fd = (u.tracking_cost(a.detach() + d) - u.tracking_cost(a.detach() - d))[0] / 2e-6
    assert float(g[0, 5, 0]) == pytest.approx(float(fd), rel=1e-4)


def test_the_plugin_gets_its_umi_ability_from_the_same_command(tmp_path, capsys):
    # from the command line, as the example's docstring says (worker processes import it too)
    argv = ["--plugin", str(EXAMPLE), "evaluate", "--task", "PegInHole", "--embodiment", "Oracle,SlowGantry",
            "--agent", "dp_zero_noise", "--episodes", "1", "--workers", "2", "--out", str(tmp_path)]
    try:
        assert cli.main(argv) == 0
    finally:
        registry.EMBODIMENTS.pop("SlowGantry", None)
        agent_mod.AGENTS.pop("dp_zero_noise", None)
    out = capsys.readouterr().out
    assert "### dp_zero_noise" in out and "| SlowGantry |" in out
    assert "| UMI-ability (success / this agent's on the Oracle) |" in out
    recs = [json.loads(x) for x in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["embodiment"] for r in recs) == ["Oracle", "SlowGantry"]
    assert all(r["agent"] == "dp_zero_noise" and r["success"] is not None for r in recs)
    with pytest.raises(SystemExit, match="no such file"):
        cli.main(["--plugin", str(tmp_path / "none.py"), "list"])
