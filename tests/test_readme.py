"""Every command the README and the docs show runs as written, on a tiny budget.

The commands are read from the ``sh`` blocks of ``README.md`` and of every ``docs/*.md`` (a
trailing ``\\`` joins lines, ``#`` starts a comment): a command in a docs file is as much a
promise as one in the README. The README's Python API block runs too. Each command is matched
to an entry of :data:`TINY` by its leading words, which says how to shrink it: options
replaced or added (fewer episodes, one pair, one worker), never a different command. A
command that no entry matches fails the test, so a new command cannot be shown untested. The
commands run in order, the README's first and then each docs file's (sorted by name), in a
scratch folder laid out like a checkout (``examples/`` and ``benchmarks/`` linked in), so
relative paths (``data/...``, ``outputs/...``, ``videos/...``) mean what they mean to a user,
and the ``collect`` command's store is the one ``train`` reads. A command that shrinks to one
already run is not run again.

The README is a user's document: at most :data:`README_MAX_LINES` lines, and neither it nor a
docs file other than ``docs/CHANGELOG.md`` names a commit or an issue number (history lives in
the changelog).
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
DOCS = sorted((ROOT / "docs").glob("*.md"))
SOURCES = [README, *DOCS]
CHANGELOG = ROOT / "docs" / "CHANGELOG.md"
README_MAX_LINES = 200

# leading words -> options to set (None: drop the option), or a reason it is run elsewhere
TINY: dict[str, dict[str, str | None] | str] = {
    "make leaderboard": "make's own targets: a dry run (make -n) here; the commands it runs are the umiable ones below",
    "make test": "make's own targets: a dry run (make -n) here; CI runs it",
    "make checkpoints": "make's own targets: a dry run (make -n) here; tests/test_recipes.py checks what it runs",
    "source .venv/bin/activate": "the user's shell: this test runs in the environment it activates",
    "umiable list": {},
    "umiable collect": {"--episodes": "2"},
    "umiable --plugin umiable_bench.embodiments.hand collect": {"--episodes": "1"},
    "umiable replay": {"--episodes": "1", "--embodiment": "Oracle"},
    "umiable evaluate": {"--episodes": "1", "--task": "PegInHole", "--embodiment": "Oracle", "--workers": "1"},
    "umiable leaderboard": {"--episodes": "1", "--task": "PegInHole", "--embodiment": "Oracle", "--workers": "1"},
    "umiable ablate": {"--episodes": "1", "--embodiment": "Oracle", "--scales": "0,1.5", "--gradient": "exact",
                       "--workers": "1"},
    "umiable --plugin examples/plugin.py evaluate": {"--episodes": "1", "--workers": "1"},
    "umiable --plugin examples/plugin.py card": {"--tasks": "PegInHole", "--episodes": "1", "--workers": "1"},
    "umiable --plugin umiable_bench.embodiments.validation evaluate": {"--episodes": "1", "--workers": "1"},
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
    "python benchmarks/first_call.py": {"--embodiments": "Oracle"},
    "python benchmarks/tracking_cost.py": {"--embodiments": "UR10e", "--repeats": "1"},
    "python benchmarks/import_time.py": {"--repeats": "1"},
    "python benchmarks/tick_qp.py": {"--steps": "2"},
    "python benchmarks/cost_fidelity.py": {"--embodiments": "UAM", "--tasks": "PegInHole", "--anchors": "measured",
                                           "--episodes": "1", "--every": "1", "--states": "1", "--samples": "2",
                                           "--cost-config": None},
    "python benchmarks/guidance_figure.py": {"--embodiments": "UAM", "--samples": "2", "--at": "1"},
    "python benchmarks/guidance_scale.py": {"--embodiments": "UAM", "--seeds": "1", "--at": "1", "--samples": "2",
                                            "--lambdas": "1.5"},
    "python benchmarks/calibrate_disturbance.py": {"--seconds": "2", "--seeds": "1"},
    "python benchmarks/anchor_cap.py": {"--episodes": "1", "--tasks": "PegInHole", "--caps": "30", "--capped": "",
                                        "--hold-seeds": "1", "--workers": "1"},
    "python benchmarks/hold_still.py": {"--embodiments": "LaggyOracle", "--tasks": "PegInHole", "--seeds": "1"},
    "python benchmarks/anchor_guidance.py": {"--embodiments": "UAM", "--seeds": "1", "--at": "1", "--samples": "2"},
    "python benchmarks/demo_forces.py": {"--embodiments": "Oracle", "--seeds": "1"},
}
# commands run by a test of their own (which checks what they write), not by the loop
OWN_TEST = {"umiable --plugin examples/plugin.py card"}


def sh_commands(path: Path) -> list[str]:
    """The shell commands of a Markdown file's ``sh`` blocks, continuation lines joined."""
    out, block, pending = [], None, ""
    for line in path.read_text(encoding="utf-8").splitlines():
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


def readme_commands() -> list[str]:
    """The README's commands, then each docs file's, in the order they run."""
    return [cmd for path in SOURCES for cmd in sh_commands(path)]


def readme_python() -> str:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)
    assert blocks, "the README has no Python API block"
    return blocks[0]


def entry(cmd: str) -> tuple[str, dict | str]:
    matches = [k for k in TINY if cmd == k or cmd.startswith(k + " ")]
    assert matches, f"the README or docs/ show {cmd!r}, which no entry of TINY shrinks: add one"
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
    assert len(sh_commands(README)) >= 10, sh_commands(README)
    assert len(DOCS) >= 6, DOCS
    used = {entry(c)[0] for c in cmds}
    assert used == set(TINY), f"entries for commands the README and docs/ no longer show: {sorted(set(TINY) - used)}"
    assert set(OWN_TEST) <= set(TINY)


# a commit as git abbreviates it (7 to 40 hex digits, a letter and a digit among them), or "issue N"
_COMMIT = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")
_ISSUE = re.compile(r"\bissues? #?\d+", re.I)


@pytest.mark.parametrize("path", [p for p in SOURCES if p != CHANGELOG], ids=lambda p: p.name)
def test_history_lives_in_the_changelog_only(path):
    text = path.read_text(encoding="utf-8")
    assert not _COMMIT.findall(text), f"{path.name} names commits {_COMMIT.findall(text)}: docs/CHANGELOG.md's"
    assert not _ISSUE.findall(text), f"{path.name} names {_ISSUE.findall(text)}: docs/CHANGELOG.md's"


def test_the_readme_is_short_and_links_every_docs_file():
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= README_MAX_LINES, len(text.splitlines())
    for path in DOCS:
        assert f"docs/{path.name}" in text or f"]({path.name})" in text, f"the README does not link {path.name}"
    for cmd in ("make leaderboard", "make test", "source .venv/bin/activate", "umiable list"):
        assert cmd in sh_commands(README), cmd


def test_the_make_commands_are_targets_of_the_makefile():
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKE")}
    for cmd in readme_commands():
        if cmd.startswith("make "):
            r = subprocess.run(["make", "-n", *shlex.split(cmd)[1:]], cwd=ROOT, capture_output=True, text=True,
                               env=env, timeout=60)
            assert r.returncode == 0, (cmd, r.stderr)


@pytest.mark.slow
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
    ran, seen = [], set()
    for cmd in readme_commands():
        key, options = entry(cmd)
        if isinstance(options, str) or key in OWN_TEST:
            continue
        argv = shrink(cmd, options)
        if tuple(argv) in seen:
            continue
        seen.add(tuple(argv))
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
    assert len(ran) == len(seen) and len(set(ran)) == sum(
        not isinstance(v, str) and k not in OWN_TEST for k, v in TINY.items())


def _run_subprocess(cmd: str, key: str, cwd: Path) -> None:
    argv = shrink(cmd, TINY[key])
    if argv[0] == "umiable":
        argv = [sys.executable, "-m", "umiable_bench.cli", *argv[1:]]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    r = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, env=env, timeout=600, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, f"{cmd}\n  run as: {' '.join(argv)}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"


@pytest.mark.slow
def test_the_card_command_runs_on_a_tiny_budget(tmp_path):
    """The README's ``card`` command (and any other showing of it), as the loop above runs a
    ``--plugin`` command: it writes the card where it says."""
    (tmp_path / "examples").symlink_to(ROOT / "examples")
    cmds = [c for c in readme_commands() if entry(c)[0] == "umiable --plugin examples/plugin.py card"]
    assert cmds
    for cmd in dict.fromkeys(cmds):
        _run_subprocess(cmd, entry(cmd)[0], tmp_path)
    assert (tmp_path / "cards" / "SlowGantry" / "CARD.md").is_file()


def test_the_readme_python_api_block_runs():
    code = readme_python()
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr[-3000:]
