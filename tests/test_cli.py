"""The ``umiable`` command line: argument checking, and what a new user met."""
import json
from pathlib import Path

import pytest

from umiable_bench import cli, registry


def _error(capsys, argv):
    with pytest.raises(SystemExit) as e:
        cli.build_parser().parse_args(argv)
    assert e.value.code == 2
    return capsys.readouterr().err


@pytest.mark.parametrize("command", ["replay", "leaderboard"])
@pytest.mark.parametrize("flag, value, kind, known", [("--task", ",", "task", "PegInHole"),
                                                      ("--task", "", "task", "PegInHole"),
                                                      ("--embodiment", "", "embodiment", "UR10e"),
                                                      ("--embodiment", " , ,", "embodiment", "UR10e")])
def test_empty_name_lists_are_argparse_errors(capsys, command, flag, value, kind, known):
    err = _error(capsys, [command, flag, value])
    assert f"no {kind} name in {value!r}" in err and known in err and "Traceback" not in err


def test_unknown_and_repeated_names(capsys):
    err = _error(capsys, ["replay", "--task", "PegInHole,Juggle"])
    assert "unknown task 'Juggle'" in err and "RotateValve" in err
    err = _error(capsys, ["leaderboard", "--embodiment", "UR10e,Oracle,UR10e"])
    assert "embodiment 'UR10e' given more than once" in err


def test_name_lists_parse():
    a = cli.build_parser().parse_args(["replay", "--task", "PegInHole, RotateValve", "--embodiment", "Oracle,"])
    assert a.task == ["PegInHole", "RotateValve"] and a.embodiment == ["Oracle"]
    a = cli.build_parser().parse_args(["leaderboard"])
    assert a.task == list(registry.TASKS) and a.embodiment == list(registry.EMBODIMENTS)
    assert not a.fresh and not a.allow_mixed


def test_fresh_and_allow_mixed_exclude_each_other(capsys):
    err = _error(capsys, ["leaderboard", "--fresh", "--allow-mixed"])
    assert "not allowed with argument" in err


def _specs(*argv):
    return cli.agent_specs(cli.build_parser().parse_args(["evaluate", "--task", "PegInHole", "--embodiment",
                                                          "Oracle", "--out", "x", *argv]))


def test_evaluate_agent_options_become_agent_parameters(tmp_path):
    assert _specs() == [("dp", {})]
    assert _specs("--agent", "dp,eadp", "--guidance-scale", "0,1.5", "--gradient", "frozen") == [
        ("dp", {}), ("eadp", {"guidance_scale": 0.0, "gradient": "frozen"}),
        ("eadp", {"guidance_scale": 1.5, "gradient": "frozen"})]
    ck = tmp_path / "w.pt"
    ck.write_bytes(b"")
    assert _specs("--agent", "eadp", "--checkpoint", str(ck)) == [
        ("eadp", {"guidance_scale": 1.5, "checkpoint": str(ck)})]
    assert _specs("--agent", "replay", "--agent-param", "speed=2", "--agent-param", "name=a") == [
        ("replay", {"speed": 2, "name": "a"})]
    assert _specs("--agent", "eadp,eadp_refine", "--guidance-mode", "x0", "--guided-steps", "2") == [
        ("eadp", {"guidance_scale": 1.5, "guided_steps": 2, "mode": "x0"}),
        ("eadp_refine", {"guidance_scale": 1.5, "guided_steps": 2})]
    for argv, msg in ((["--agent", "dp", "--guidance-scale", "1"], "--guidance-scale is EADP's, but the agents are dp"),
                      (["--agent", "replay", "--gradient", "exact"], "--gradient is EADP's"),
                      (["--agent", "dp", "--guided-steps", "2"], "--guided-steps is EADP's"),
                      (["--agent", "eadp_refine", "--guidance-mode", "x0"], "--guidance-mode is the eadp agent's"),
                      (["--agent", "replay", "--checkpoint", str(ck)], "--checkpoint is for dp/eadp/eadp_refine"),
                      (["--checkpoint", str(tmp_path / "none.pt")], "is not a file"),
                      (["--agent-param", "a=1"], "--agent-param is for agents other than dp/eadp/eadp_refine")):
        with pytest.raises(ValueError, match=msg):
            _specs(*argv)


@pytest.mark.parametrize("argv,msg", [
    (["--agent", "nope"], "unknown agent 'nope'; known: replay, dp, eadp"),
    (["--guidance-scale", "1,x"], "expected comma-separated numbers >= 0, got 'x'"),
    (["--guidance-scale", "-1"], "finite number >= 0, got '-1'"),
    (["--agent-param", "novalue"], "expected KEY=VALUE"),
])
def test_evaluate_bad_options_are_argparse_errors(capsys, argv, msg):
    with pytest.raises(SystemExit) as e:
        cli.main(["evaluate", "--task", "PegInHole", "--embodiment", "Oracle", "--out", "x", *argv])
    assert e.value.code == 2 and msg in capsys.readouterr().err


def test_evaluate_runs_resumes_and_reports(tmp_path, capsys):
    import json

    argv = ["evaluate", "--task", "PegInHole", "--embodiment", "Oracle", "--agent", "replay", "--episodes", "2",
            "--seed", "5", "--out", str(tmp_path), "--workers", "1"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "### replay" in out and "| PegInHole | 100 [" in out
    recs = [json.loads(x) for x in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in recs] == [5, 6] and all(r["success"] for r in recs)
    assert (tmp_path / "leaderboard.csv").is_file() and (tmp_path / "success_rates.png").is_file()
    before = (tmp_path / "episodes.jsonl").read_bytes()
    assert cli.main(argv) == 0 and (tmp_path / "episodes.jsonl").read_bytes() == before  # nothing repeated
    assert cli.main([*argv[:-4], "--episodes", "3", "--out", str(tmp_path), "--workers", "1"]) == 0
    assert [json.loads(x)["seed"] for x in (tmp_path / "episodes.jsonl").read_text().splitlines()] == [5, 6, 7]
    # an agent option that fits no agent named is a one-line error, exit 2
    assert cli.main([*argv, "--guidance-scale", "1"]) == 2
    assert "umiable evaluate: error: --guidance-scale" in capsys.readouterr().err


def test_a_torn_last_line_is_one_warning_line(tmp_path, capsys):
    """A results file whose last line a kill cut: one line on stderr, not Python's warning and its source line."""
    argv = ["evaluate", "--task", "PegInHole", "--embodiment", "Oracle", "--agent", "replay", "--episodes", "1",
            "--out", str(tmp_path), "--workers", "1"]
    assert cli.main(argv) == 0
    path = tmp_path / "episodes.jsonl"
    with open(path, "a") as f:
        f.write('{"agent": "replay", "task": "PegIn')  # killed mid-write
    capsys.readouterr()
    assert cli.main([*argv[:argv.index("--episodes")], "--episodes", "2", *argv[argv.index("--episodes") + 2:]]) == 0
    err = capsys.readouterr().err.replace("\r", "\n").splitlines()
    warned = [x for x in err if "dropped a torn" in x]
    assert warned == [f"umiable evaluate: warning: {path}, line 2: dropped a torn last line (34 bytes, no newline: "
                      "a run killed mid-write); it was cut off and its episode will be run again"], err
    assert not any("TornLineWarning" in x or "warnings.warn" in x for x in err), err
    assert [json.loads(x)["seed"] for x in path.read_text().splitlines()] == [1000, 1001]


# ------------------------------------------------------------- what a new user met (issue 16)
PEG = ["--task", "PegInHole", "--embodiment", "Oracle", "--episodes", "1", "--workers", "1"]


def _one_line_error(capsys, rc, expect):
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "Traceback" not in err and len(err.splitlines()) == 1 and expect in err, (rc, err)
    return err


@pytest.mark.parametrize("command", ["evaluate", "ablate", "leaderboard"])
@pytest.mark.parametrize("where", ["file", "under a file", "read-only"])
def test_an_out_that_cannot_be_written_is_one_line(tmp_path, capsys, monkeypatch, command, where):
    (tmp_path / "f").write_text("x")
    out = {"file": tmp_path / "f", "under a file": tmp_path / "f" / "res", "read-only": tmp_path / "ro"}[where]
    if where == "read-only":
        out.mkdir()
        out.chmod(0o555)
        import os

        if os.geteuid() == 0:  # root writes anyway: make the write fail as it would for a user
            def refuse(folder):
                raise PermissionError(13, "Permission denied", str(folder / ".write-test-x"))
            monkeypatch.setattr(cli, "_probe_write", refuse)
    argv = {"evaluate": ["evaluate", *PEG, "--agent", "replay"],
            "ablate": ["ablate", "--task", "PegInHole", "--embodiment", "Oracle", "--episodes", "1"],
            "leaderboard": ["leaderboard", "--task", "PegInHole", "--embodiment", "Oracle", "--episodes", "1"]}[command]
    err = _one_line_error(capsys, cli.main([*argv, "--out", str(out)]), f"umiable {command}: error: ")
    file_is = "Not a directory" if command == "leaderboard" else "is a file, not a folder"  # it writes OUT/PROFILE
    assert {"file": file_is, "under a file": "Not a directory", "read-only": "Permission denied"}[where] in err


@pytest.fixture
def peg_checkpoint(tmp_path):
    import shutil

    from umiable_bench.baselines.policy import checkpoint_path

    return Path(shutil.copy(checkpoint_path("PegInHole"), tmp_path / "mine.pt"))


def test_what_fails_before_an_episode_is_one_line_and_writes_no_row(tmp_path, capsys, peg_checkpoint):
    from umiable_bench.baselines.policy import checkpoint_path

    (tmp_path / "trunc.pt").write_bytes(peg_checkpoint.read_bytes()[:2000])
    (tmp_path / "text.pt").write_text("not a checkpoint")
    cases = [(["--agent", "dp", "--checkpoint", str(tmp_path / "trunc.pt")], "cannot be read"),
             (["--agent", "eadp", "--checkpoint", str(tmp_path / "text.pt")], "cannot be read"),
             (["--agent", "dp", "--checkpoint", str(checkpoint_path("PickAndPlace"))], "trained for task 'PickAndPlace'"),
             (["--agent", "replay", "--agent-param", "speed=2"], "unexpected keyword argument 'speed'")]
    for extra, expect in cases:
        out = tmp_path / "out"
        err = _one_line_error(capsys, cli.main(["evaluate", *PEG, *extra, "--out", str(out)]), expect)
        assert "cannot run PegInHole" in err
        assert not (out / "episodes.jsonl").exists() or not (out / "episodes.jsonl").read_text()
    # fixed, the same command runs (nothing stuck from the failed tries)
    assert cli.main(["evaluate", *PEG, "--agent", "dp", "--checkpoint", str(peg_checkpoint), "--out", str(out)]) == 0


def test_episodes_of_other_weights_are_not_mixed_in(tmp_path, capsys, peg_checkpoint):
    """Retrained into the same file: the next run is refused like another code version."""
    import json

    import torch

    out = tmp_path / "out"
    argv = ["evaluate", *PEG, "--agent", "dp", "--checkpoint", str(peg_checkpoint), "--out", str(out)]
    assert cli.main(argv) == 0
    capsys.readouterr()
    ck = torch.load(peg_checkpoint, weights_only=True)
    name = next(iter(ck["ema"]))
    ck["ema"][name] = ck["ema"][name] + 1e-3  # other weights, the same file
    torch.save(ck, peg_checkpoint)
    more = [*argv[:argv.index("--episodes")], "--episodes", "2", *argv[argv.index("--episodes") + 2:]]
    assert cli.main(more) == 2
    err = capsys.readouterr().err
    assert "made with other weights than this run" in err and "checkpoint_sha" in err and "--fresh" in err
    # also when DP is done and only EADP is left to run (a leaderboard killed during EADP, then retrained)
    both = [*argv[:argv.index("--agent")], "--agent", "dp,eadp", *argv[argv.index("--agent") + 2:]]
    assert cli.main(both) == 2 and "made with other weights" in capsys.readouterr().err
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 1
    assert cli.main([*more, "--allow-mixed"]) == 0
    shas = {json.loads(x)["checkpoint_sha"] for x in (out / "episodes.jsonl").read_text().splitlines()}
    assert len(shas) == 2
    assert cli.main([*more, "--fresh"]) == 0


def test_every_command_has_a_description_and_shows_its_defaults():
    import argparse

    parser = cli.build_parser()
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sub in subs.choices.items():
        assert sub.description, f"umiable {name} has no description"
        for a in sub._actions:
            if a.option_strings and a.default not in (None, False, [], argparse.SUPPRESS) and a.dest != "help":
                assert a.help and "default" in a.help, f"umiable {name} {a.option_strings[0]}: no default shown"


@pytest.mark.slow
def test_sigterm_stops_evaluate_as_sigint_does_and_a_rerun_says_what_was_done(tmp_path):
    import json
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    argv = [sys.executable, "-m", "umiable_bench.cli", "evaluate", "--task", "PegInHole", "--embodiment", "Oracle",
            "--agent", "replay", "--episodes", "40", "--workers", "2", "--out", str(out)]
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and not ((out / "episodes.jsonl").exists()
                                               and (out / "episodes.jsonl").read_text().count("\n") >= 2):
        time.sleep(0.2)
    assert p.poll() is None, "finished before the signal"
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    last = err.replace("\r", "\n").strip().splitlines()[-1]
    assert p.returncode == 143 and "Traceback" not in err, err
    assert last == f"terminated: the finished episodes are in {out}; rerun the same command to go on"
    done = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert 2 <= len(done) < 40 and len({r["seed"] for r in done}) == len(done)
    # two workers may finish out of order: the rerun of the first n seeds has those of them done
    n = len(done)
    have = sum(r["seed"] < 1000 + n for r in done)  # evaluate's seeds start at 1000
    r = subprocess.run([*argv[:argv.index("--episodes")], "--episodes", str(n), "--workers", "1",
                        "--out", str(out)], capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert r.returncode == 0
    assert f"{have} of {n} episodes already done, {n - have} to run" in r.stderr


def test_collect_names_an_unregistered_embodiment_and_where_the_hand_is(capsys, tmp_path):
    from umiable_bench import cli

    err = _one_line_error(capsys, cli.main(["collect", "--task", "PegInHole", "--embodiment", "Handy", "--episodes",
                                            "1", "--out", str(tmp_path / "x.zarr")]), "umiable collect: error: ")
    assert "'Handy' is not registered" in err and "Oracle" in err and "--plugin umiable_bench.embodiments.hand" in err
    assert not (tmp_path / "x.zarr").exists() and not (tmp_path / "x.zarr.partial").exists()
