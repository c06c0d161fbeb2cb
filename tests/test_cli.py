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
