"""Every command the README shows runs as written, on a tiny budget.

The commands are read from the README's ``sh`` blocks (a trailing ``\\`` joins lines, ``#``
starts a comment) and its Python API block. Each command is matched to an entry of
:data:`TINY` by its leading words, which says how to shrink it: options replaced or added
(fewer episodes, one pair, one worker), never a different command. A README command that no
entry matches fails the test, so a new command cannot be shown untested. The commands run in
order, in a scratch folder laid out like a checkout (``examples/`` and ``benchmarks/`` linked
in), so relative paths (``data/...``, ``outputs/...``, ``videos/...``) mean what they mean to
a user, and the ``collect`` command's store is the one ``train`` reads.
"""
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"

# leading words -> options to set (None: drop the option), or a reason it is run elsewhere
TINY: dict[str, dict[str, str | None] | str] = {
    "make leaderboard": "make's own targets: a dry run (make -n) here; the commands it runs are the umiable ones below",
    "make test": "make's own targets: a dry run (make -n) here; CI runs it",
    "make checkpoints": "make's own targets: a dry run (make -n) here; tests/test_recipes.py checks what it runs",
    "umiable list": {},
    "umiable collect": {"--episodes": "2"},
    "umiable replay": {"--episodes": "1", "--embodiment": "Oracle"},
    "umiable evaluate": {"--episodes": "1", "--task": "PegInHole", "--embodiment": "Oracle", "--workers": "1"},
    "umiable leaderboard": {"--episodes": "1", "--task": "PegInHole", "--embodiment": "Oracle", "--workers": "1"},
    "umiable ablate": {"--episodes": "1", "--embodiment": "Oracle", "--scales": "0,1.5", "--gradient": "exact",
                       "--workers": "1"},
    "umiable --plugin examples/plugin.py evaluate": {"--episodes": "1", "--workers": "1"},
    "umiable video": {"--width": "96", "--height": "64", "--max-steps": "1", "--embodiment": "Oracle"},
    "umiable train": {"--steps": "2", "--batch-size": "8", "--down-dims": "8,16", "--val-every": "1",
                      "--save-every": "1"},
    "python -m umiable_bench.leaderboard.validate": {"--episodes": "1", "--embodiment": "Oracle,LaggyOracle",
                                                     "--workers": "1"},
    "python -m umiable_bench.leaderboard.regression":
        "the whole subset: tests/test_regression.py::test_success_rates_have_not_regressed runs its check",
    "python benchmarks/leaderboard_speed.py": {"--episodes": "1", "--embodiments": "Oracle", "--agents": "dp",
                                              "--workers": "1", "--batch-envs": "1"},
    "python benchmarks/peg_contact.py": {"--episodes": "1", "--embodiment": "Oracle", "--agents": "replay"},
    "python benchmarks/inference.py": {"--embodiments": "Oracle", "--repeats": "1", "--batch": "1"},
    "python benchmarks/sim_speed.py": {"--steps": "1", "--ids": "umiable/PegInHole-Oracle-v0"},
    "python benchmarks/speed_profile.py": {"--steps": "1", "--calls": "1", "--embodiments": "Oracle,UR10e"},
    "python benchmarks/env_ab.py": {"--steps": "1", "--embodiments": "Oracle"},
    "python benchmarks/tick_runner.py": {"--steps": "1", "--tasks": "PegInHole", "--embodiments": "Oracle"},
    "python benchmarks/first_call.py": {"--embodiments": "Oracle"},
    "python benchmarks/tracking_cost.py": {"--embodiments": "UR10e", "--repeats": "1"},
    "python benchmarks/import_time.py": {"--repeats": "1"},
}


def readme_commands() -> list[str]:
    """The shell commands of the README's ``sh`` blocks, continuation lines joined."""
    out, block, pending = [], None, ""
    for line in README.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            block = line[3:].strip() if block is None else None
            continue
        if block != "sh":
            continue
        code = line.split("#", 1)[0].rstrip() if "#" in line else line.rstrip()
        if not code.strip():
            continue
        if code.endswith("\\"):
            pending += code[:-1] + " "
            continue
        out.append(" ".join((pending + code).split()))
        pending = ""
    return out


def readme_python() -> str:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)
    assert blocks, "the README has no Python API block"
    return blocks[0]


def entry(cmd: str) -> tuple[str, dict | str]:
    matches = [k for k in TINY if cmd == k or cmd.startswith(k + " ")]
    assert matches, f"the README shows {cmd!r}, which no entry of TINY shrinks: add one"
    key = max(matches, key=len)
    return key, TINY[key]


def shrink(cmd: str, options: dict[str, str | None]) -> list[str]:
    words = shlex.split(cmd)
    for opt, value in options.items():
        if opt in words:
            i = words.index(opt)
            del words[i:i + 2]
        if value is not None:
            words += [opt, value]
    if words[0] == "umiable":
        return ["umiable", *words[1:]]
    if words[0] == "python":
        return [sys.executable, *words[1:]]
    raise AssertionError(f"cannot run {cmd!r}")


def test_every_readme_command_has_an_entry_and_the_table_nothing_stale():
    cmds = readme_commands()
    assert len(cmds) >= 15, cmds
    used = {entry(c)[0] for c in cmds}
    assert used == set(TINY), f"entries for commands the README no longer shows: {sorted(set(TINY) - used)}"


def test_the_make_commands_are_targets_of_the_makefile():
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKE")}
    for cmd in readme_commands():
        if cmd.startswith("make "):
            r = subprocess.run(["make", "-n", *shlex.split(cmd)[1:]], cwd=ROOT, capture_output=True, text=True,
                               env=env, timeout=60)
            assert r.returncode == 0, (cmd, r.stderr)


def test_every_readme_command_runs_on_a_tiny_budget(tmp_path, monkeypatch, capsys):
    """``umiable`` commands run in this process (``cli.main``: what the console script calls,
    without paying torch's import each time), except a ``--plugin`` one, whose registrations
    would outlive it; ``python`` commands in a subprocess."""
    from umiable_bench.cli import main

    for link in ("examples", "benchmarks"):
        (tmp_path / link).symlink_to(ROOT / link)
    monkeypatch.chdir(tmp_path)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    ran = []
    for cmd in readme_commands():
        key, options = entry(cmd)
        if isinstance(options, str):
            continue
        argv = shrink(cmd, options)
        if argv[0] == "umiable" and "--plugin" not in argv:
            rc = main(argv[1:])
            out = capsys.readouterr()
            assert rc == 0, f"{cmd}\n  run as: {' '.join(argv)}\n{out.out[-2000:]}\n{out.err[-3000:]}"
        else:
            if argv[0] == "umiable":
                argv = [sys.executable, "-m", "umiable_bench.cli", *argv[1:]]
            r = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, env=env, timeout=600,
                               stdin=subprocess.DEVNULL)
            assert r.returncode == 0, f"{cmd}\n  run as: {' '.join(argv)}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
        ran.append(key)
    assert (tmp_path / "videos" / "peg_ur10e.mp4").is_file()  # video makes its folder
    assert (tmp_path / "runs" / "PegInHole" / "policy.pt").is_file()  # train read collect's store
    assert (tmp_path / "outputs" / "plugin" / "LEADERBOARD.md").is_file()
    assert len(ran) == sum(not isinstance(TINY[entry(c)[0]], str) for c in readme_commands())


def test_the_readme_python_api_block_runs():
    code = readme_python()
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr[-3000:]
