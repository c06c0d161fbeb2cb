"""The ``umiable`` command line: argument checking."""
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
    for argv, msg in ((["--agent", "dp", "--guidance-scale", "1"], "EADP's lambda, but the agents are dp"),
                      (["--agent", "replay", "--gradient", "exact"], "--gradient is EADP's"),
                      (["--agent", "replay", "--checkpoint", str(ck)], "--checkpoint is for dp/eadp"),
                      (["--checkpoint", str(tmp_path / "none.pt")], "is not a file"),
                      (["--agent-param", "a=1"], "--agent-param is for agents other than dp/eadp")):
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
