"""The registry: cheap registration (entry points), the 16 ids, factories, time limits."""
import json
import subprocess
import sys

import gymnasium as gym
import pytest

import umiable_bench
from umiable_bench import registry

TASKS = ("OpenAndRetrieve", "PegInHole", "RotateValve", "PickAndPlace")
EMBODIMENTS = ("Oracle", "UR10e", "UAM", "UAMDisturbed")
HEAVY = ("torch", "pinocchio", "numba", "proxsuite", "mujoco", "dm_control", "umiable_bench.env",
         "umiable_bench.embodiments.uam", "umiable_bench.tasks.peg_in_hole")


def _fresh(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_loads_no_heavy_module_and_registers_the_16_ids():
    r = _fresh(
        "import json, sys, gymnasium as gym, umiable_bench\n"
        "from umiable_bench import registry\n"
        "ids = registry.env_ids()\n"
        f"heavy = [m for m in {HEAVY!r} if m in sys.modules]\n"
        "print(json.dumps({'heavy': heavy, 'ids': ids, 'in_gym': all(i in gym.registry for i in ids),\n"
        "                  'tasks': list(registry.TASKS), 'embs': list(registry.EMBODIMENTS)}))")
    assert r["heavy"] == []
    assert len(r["ids"]) == 16 and len(set(r["ids"])) == 16 and r["in_gym"]
    assert r["tasks"] == list(TASKS) and r["embs"] == list(EMBODIMENTS)
    assert r["ids"][:4] == [f"umiable/OpenAndRetrieve-{e}-v0" for e in EMBODIMENTS]


def test_cli_parser_loads_no_heavy_module():
    r = _fresh(
        "import json, sys\n"
        "from umiable_bench.cli import build_parser\n"
        "p = build_parser(); p.parse_args(['list'])\n"
        f"print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))")
    assert r == []


def test_making_an_env_imports_only_what_it_needs():
    r = _fresh(
        "import json, sys, gymnasium as gym, umiable_bench\n"
        "env = gym.make('umiable/PegInHole-Oracle-v0')\n"
        "print(json.dumps([m for m in ('pinocchio', 'proxsuite', 'umiable_bench.embodiments.uam') if m in sys.modules]))")
    assert r == []  # the Oracle needs neither the IK nor the MPC


def test_max_episode_steps_follows_the_time_limit():
    from umiable_bench.env import ACTION_HORIZON
    from umiable_bench.reference import POLICY_DT
    from umiable_bench.tasks import TASK_CLASSES

    assert registry.STEP_DURATION == pytest.approx(ACTION_HORIZON * POLICY_DT, abs=1e-12)
    for cls in TASK_CLASSES:
        assert registry.TIME_LIMITS[cls.name] == cls.time_limit  # the cheap table agrees
        steps = registry.max_episode_steps(cls.time_limit)
        # the first step that ends at or past the limit
        assert steps * registry.STEP_DURATION >= cls.time_limit - 1e-9
        assert (steps - 1) * registry.STEP_DURATION < cls.time_limit - 1e-9
        for e in EMBODIMENTS:
            assert gym.spec(registry.env_id(cls.name, e)).max_episode_steps == steps
    assert [registry.max_episode_steps(t) for t in (50.0, 60.0, 70.0, 0.8, 0.81)] == [63, 75, 88, 1, 2]
    with pytest.raises(ValueError, match="time limit"):
        registry.max_episode_steps(0.0)


def test_gym_make_wraps_in_time_limit():
    env = gym.make("umiable/PegInHole-Oracle-v0")
    assert env.spec.max_episode_steps == 63
    assert any(isinstance(w, gym.wrappers.TimeLimit) for w in _wrappers(env))
    env.close()


def _wrappers(env):
    while isinstance(env, gym.Wrapper):
        yield env
        env = env.env


def test_load_entry_points():
    from umiable_bench.embodiments.oracle import Oracle

    assert registry.load("umiable_bench.embodiments.oracle:Oracle") is Oracle
    assert registry.load(Oracle) is Oracle
    assert registry.embodiment_class("Oracle") is Oracle
    assert registry.load("umiable_bench.registry:gym.make") is gym.make  # a dotted attribute
    with pytest.raises(TypeError, match="not a class or callable"):
        registry.load("umiable_bench.registry:STEP_DURATION")
    with pytest.raises(ValueError, match="module:Attr"):
        registry.load("umiable_bench.embodiments.oracle.Oracle")
    with pytest.raises(ImportError, match="has no 'Nope'"):
        registry.load("umiable_bench.embodiments.oracle:Nope")
    with pytest.raises(ModuleNotFoundError):
        registry.load("umiable_bench.no_such_module:X")


def test_register_embodiment_class_callable_and_string(monkeypatch):
    from umiable_bench.embodiments.oracle import Oracle

    monkeypatch.setattr(registry, "EMBODIMENTS", dict(registry.EMBODIMENTS))
    try:
        registry.register_embodiment("MyOracle", Oracle)
        registry.register_embodiment("LambdaOracle", lambda: Oracle())
        registry.register_embodiment("StrOracle", "umiable_bench.embodiments.oracle:Oracle")
        for name in ("MyOracle", "LambdaOracle", "StrOracle"):
            assert isinstance(registry.make_embodiment(name), Oracle)
            i = registry.env_id("PegInHole", name)
            assert i in registry.env_ids()
            assert gym.spec(i).max_episode_steps == 63
        env = gym.make("umiable/PegInHole-StrOracle-v0")
        obs, _ = env.reset(seed=0)
        assert obs["ee_pos"].shape == (2, 3)
        env.close()
    finally:
        for i in list(gym.registry):
            if i.startswith("umiable/") and i.endswith(("-MyOracle-v0", "-LambdaOracle-v0", "-StrOracle-v0")):
                del gym.registry[i]


def test_register_task_reads_or_takes_the_time_limit(monkeypatch):
    monkeypatch.setattr(registry, "TASKS", dict(registry.TASKS))
    monkeypatch.setattr(registry, "TIME_LIMITS", dict(registry.TIME_LIMITS))
    try:
        registry.register_task("Peg2", "umiable_bench.tasks.peg_in_hole:PegInHole")  # reads 50 s
        registry.register_task("Peg3", "umiable_bench.tasks.peg_in_hole:PegInHole", time_limit=8.0)
        assert gym.spec("umiable/Peg2-Oracle-v0").max_episode_steps == 63
        assert gym.spec("umiable/Peg3-Oracle-v0").max_episode_steps == 10
        with pytest.raises(ValueError, match="time_limit"):
            registry.register_task("NoLimit", lambda: None)
    finally:
        for i in list(gym.registry):
            if i.startswith(("umiable/Peg2-", "umiable/Peg3-")):
                del gym.registry[i]


def test_bad_registrations():
    with pytest.raises(TypeError, match="factory"):
        registry.register_embodiment("Bad", 42)
    with pytest.raises(ValueError, match="entry point"):
        registry.register_embodiment("Bad", "not an entry point")
    with pytest.raises(ValueError, match="name"):
        registry.register_embodiment("a,b", "x:y")
    assert "Bad" not in registry.EMBODIMENTS


def test_unknown_names():
    with pytest.raises(ValueError, match="unknown task 'Juggle'.*PegInHole"):
        registry.make_task("Juggle")
    with pytest.raises(ValueError, match="unknown embodiment 'Spot'.*Oracle"):
        registry.make_embodiment("Spot")
    with pytest.raises(ValueError, match="unknown embodiment 'Spot'"):
        registry.make("PegInHole", "Spot")


def test_package_exports():
    assert umiable_bench.env_ids is registry.env_ids
    assert umiable_bench.make is registry.make
    assert list(umiable_bench.BUILTIN_EMBODIMENTS) == list(EMBODIMENTS)
