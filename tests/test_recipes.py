"""The Makefile's `checkpoints` recipes are the commands that made the shipped checkpoints:
for each shipped checkpoint, the dry run of its recipe trains on the data the checkpoint
records (path and episode count), for the steps it records, and exports that run."""
import os
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "baselines" / "checkpoints").glob("*.pt"))


def _make(*args: str) -> subprocess.CompletedProcess:
    """`make --no-print-directory ARGS`, its output kept."""
    # under `make test` this is a sub-make: without the parent's variables, it prints no
    # "make[1]: Entering directory" lines and takes none of the parent's flags
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MAKELEVEL", "MFLAGS", "MAKEOVERRIDES")}
    return subprocess.run(["make", "--no-print-directory", *args], cwd=ROOT, capture_output=True, text=True, env=env)


def _commands(target: str) -> list[list[str]]:
    """The shell commands `make -n -B target` would run (continuation lines joined); a committed
    checkpoint's target with the OVERWRITE=1 it needs."""
    r = _make("-n", "-B", target, *(["OVERWRITE=1"] if target.startswith("baselines/checkpoints/") else []))
    assert r.returncode == 0, r.stderr
    return [shlex.split(line) for line in r.stdout.replace("\\\n", " ").splitlines() if line.strip()]


def _option(cmd: list[str], name: str, default=None):
    return cmd[cmd.index(name) + 1] if name in cmd else default


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
@pytest.mark.parametrize("ckpt", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_the_recipe_of_a_shipped_checkpoint_is_what_made_it(ckpt):
    task = ckpt.stem
    cmds = _commands(f"baselines/checkpoints/{task}.pt")
    trains = [c for c in cmds if c[1:4] == ["-m", "umiable_bench.cli", "train"]]
    assert trains, f"no train command in the recipe of {task}"
    assert all(_option(c, "--task") == task for c in trains)
    final = trains[-1]
    # each phase after the first starts from the one before it (its last.pt or its export, the same EMA weights)
    for prev, nxt in zip(trains, trains[1:]):
        assert _option(nxt, "--init-from") in (f"{_option(prev, '--out')}/last.pt", f"{_option(prev, '--out')}/policy.pt")
    last = cmds[-1][cmds[-1].index("cp"):] if "cp" in cmds[-1] else cmds[-1]
    assert last == ["cp", f"{_option(final, '--out')}/policy.pt", f"baselines/checkpoints/{task}.pt"]
    rec = torch.load(ckpt, map_location="cpu", weights_only=True)
    data = _option(final, "--data")
    assert rec["dataset"]["path"] == data
    assert rec["step"] == int(_option(final, "--steps", 15000))
    collect = [c for c in _commands(data) if c[1:3] == ["-m", "umiable_bench.cli"] and "collect" in c]
    assert len(collect) == 1 and _option(collect[0], "--task") == task and _option(collect[0], "--out") == data
    # what held the gripper while recording (a checkpoint from before the Hand: the Oracle)
    assert _option(collect[0], "--embodiment", "Oracle") == rec["dataset"].get("embodiment", "Oracle")
    if _option(collect[0], "--embodiment", "Oracle") != "Oracle":
        assert _option(collect[0], "--plugin") is not None and collect[0].index("--plugin") < collect[0].index("collect")
    # the demonstration style the recipe asks for (a checkpoint from before styles: clean)
    style = rec["dataset"].get("demo_style", {"name": "clean"})["name"]
    assert _option(collect[0], "--style") == _option(final, "--demo-style") == style
    # the seeds played: stores keep the successful demonstrations only (every clean one
    # succeeded); checkpoints trained before the attempted count was recorded have the stored one
    seeds = int(_option(collect[0], "--episodes"))
    attempted = rec["dataset"].get("episodes_attempted")
    if attempted is not None:
        assert attempted == seeds
    else:
        stored = rec["dataset"]["episodes"]
        assert stored == seeds if style == "clean" else 0.95 * seeds <= stored <= seeds
    assert re.fullmatch(r"data/[A-Za-z]+(-Hand)?(-\d+)?\.zarr", data)


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_make_checkpoints_replaces_the_committed_ones_only_with_overwrite():
    """`make checkpoints` writes runs/checkpoints/ and says so; the committed files are replaced
    only with OVERWRITE=1, which says so too; a committed file named without it is refused at once."""
    r = _make("-n", "checkpoints", "TASKS=PegInHole RotateValve")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == ("make checkpoints: writing runs/checkpoints/PegInHole.pt runs/checkpoints/RotateValve.pt; "
                        "the committed baselines/checkpoints/ are left as they are (OVERWRITE=1 replaces them)")
    copies = [shlex.split(x.split("&&")[-1]) for x in lines if " cp " in x]
    assert copies == [["cp", "runs/PegInHole/policy.pt", "runs/checkpoints/PegInHole.pt"],
                      ["cp", "runs/RotateValve-500s/policy.pt", "runs/checkpoints/RotateValve.pt"]]
    assert "baselines/checkpoints" not in "\n".join(lines[1:])
    assert "--style clean" in r.stdout  # RotateValve's recipe keeps its clean style at either place
    r = _make("-n", "checkpoints", "TASKS=PegInHole", "OVERWRITE=1")
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[0] == "make checkpoints: OVERWRITE=1: replacing the committed " \
                                       "baselines/checkpoints/PegInHole.pt"
    assert r.stdout.rstrip().endswith("cp runs/PegInHole/policy.pt baselines/checkpoints/PegInHole.pt")
    r = _make("-n", "baselines/checkpoints/PegInHole.pt")
    assert r.returncode == 2 and not r.stdout
    assert ("baselines/checkpoints/PegInHole.pt: a committed checkpoint; pass OVERWRITE=1 to replace it, or make "
            "runs/checkpoints/PegInHole.pt to write it there") in r.stderr
