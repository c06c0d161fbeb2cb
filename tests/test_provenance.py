"""provenance: package version, git commit and dirty flag, the configuration hash."""
import ast
import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import pytest

import umiable_bench
from umiable_bench import provenance, registry, scene
from umiable_bench.embodiments.ur10e.ik import IKConfig
from umiable_bench.embodiments.uam import UAM, UAMDisturbed
from umiable_bench.embodiments.ur10e import UR10e
from umiable_bench.tasks import rotate_valve
from umiable_bench.tasks.peg_in_hole import PegInHole

REPO = Path(__file__).resolve().parent.parent
HAS_GIT = shutil.which("git") is not None


def _hash(task="PegInHole", emb="Oracle"):
    return provenance.config_hash(registry.make_task(task), registry.make_embodiment(emb))


# ---------------------------------------------------------------- code version
def test_code_version_fields():
    v = provenance.code_version()
    assert set(v) == {"package_version", "git_commit", "git_dirty"}
    assert v["package_version"] == umiable_bench.__version__
    if HAS_GIT and (REPO / ".git").exists():
        assert len(v["git_commit"]) == 40 and isinstance(v["git_dirty"], bool)
    s = provenance.stamp("abc")
    assert set(s) == set(provenance.FIELDS) and s["config_hash"] == "abc"


def test_a_record_made_with_the_compiled_field_still_resumes():
    """Records made while the package had a second, reference code path carry ``compiled``;
    the field is read as history, not compared."""
    current = provenance.stamp("abc")
    assert provenance.same_version({**current, "compiled": True}, current)
    assert "compiled" not in current


@pytest.mark.skipif(not HAS_GIT, reason="needs git")
def test_git_state_of_a_checkout_clean_and_dirty(tmp_path):
    def git(*a):
        subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True)

    assert provenance.git_state(tmp_path) == (None, None)  # not a repository
    git("init", "-q")
    assert provenance.git_state(tmp_path) == (None, None)  # no commit yet
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
    head = subprocess.run(["git", "-C", str(tmp_path), "rev-parse", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    assert provenance.git_state(tmp_path) == (head, False)
    (tmp_path / "untracked.txt").write_text("not code")
    assert provenance.git_state(tmp_path) == (head, False)  # untracked files do not count
    (tmp_path / "a.py").write_text("x = 2\n")
    assert provenance.git_state(tmp_path) == (head, True)
    # a folder inside a repository (a wheel in a venv inside a checkout) is not a checkout
    (tmp_path / "venv" / "site-packages").mkdir(parents=True)
    assert provenance.git_state(tmp_path / "venv" / "site-packages") == (None, None)


def test_git_state_without_git(tmp_path, monkeypatch):
    def no_git(*a, **k):
        raise FileNotFoundError("git")

    with monkeypatch.context() as m:
        m.setattr(provenance.subprocess, "run", no_git)
        assert provenance.git_state(REPO) == (None, None)
    monkeypatch.setenv("PATH", str(tmp_path))  # and for real: no git on the PATH
    assert provenance.git_state(REPO) == (None, None)


def test_describe_and_same_version():
    cur = {"package_version": "0.1.0", "git_commit": "a" * 40, "git_dirty": False, "config_hash": "c1"}
    assert provenance.describe(cur) == f"umiable-bench 0.1.0, commit {'a' * 12}, config c1"
    assert "(dirty)" in provenance.describe({**cur, "git_dirty": True})
    assert "not a git checkout" in provenance.describe({**cur, "git_commit": None})
    assert "no version recorded" in provenance.describe({"task": "PegInHole"})
    assert provenance.same_version(dict(cur), cur)
    assert provenance.same_version({**cur, "git_dirty": True}, cur)  # dirty alone is not compared
    for k, v in [("package_version", "0.0.9"), ("git_commit", None), ("config_hash", "c2")]:
        assert not provenance.same_version({**cur, k: v}, cur)
    assert not provenance.same_version({"package_version": "0.1.0"}, cur)


# ---------------------------------------------------------------- configuration hash
def test_config_hash_is_short_stable_and_canonical():
    h = _hash()
    assert len(h) == provenance.CONFIG_HASH_LENGTH and int(h, 16) >= 0
    assert _hash() == h
    blob = provenance.canonical_json(provenance.embodiment_config(registry.make_embodiment("UR10e")))
    assert "0x" not in blob and str(REPO) not in blob  # no memory address, no location
    cfg = json.loads(blob)
    assert cfg["class"] == "umiable_bench.embodiments.ur10e.robot.UR10e"
    c = cfg["config"]
    assert c["instance"]["ik_config"]["__class__"] == "IKConfig" and "base_placement" in c["instance"]
    assert c["asset"]["file"] == "ur10e.xml" and len(c["asset"]["sha256"]) == 64
    assert c["gripper"]["asset"]["file"] == "umi_gripper.xml" and "QD_MAX" in c["constants"]
    t = provenance.task_config(registry.make_task("RotateValve"))["config"]
    assert t["class_attributes"]["time_limit"] == registry.make_task("RotateValve").time_limit
    assert "HEIGHT_RANGE" in t["constants"]


def test_config_hash_is_the_same_in_another_process():
    code = ("from umiable_bench import provenance, registry; "
            "print(provenance.config_hash(registry.make_task('RotateValve'), registry.make_embodiment('UR10e')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == _hash("RotateValve", "UR10e")


def test_config_hash_tells_configurations_apart(monkeypatch):
    hashes = {_hash(t, e) for t in registry.TASKS for e in registry.EMBODIMENTS}
    assert len(hashes) == len(registry.TASKS) * len(registry.EMBODIMENTS)
    task = PegInHole()
    base = provenance.config_hash(task, UR10e())
    assert provenance.config_hash(task, UR10e(ik_config=replace(IKConfig(), damping=1e-3))) != base
    assert provenance.config_hash(task, UR10e(base_placement={"PegInHole": (-0.7, 0.0, 0.3)})) != base
    dist = provenance.config_hash(task, UAMDisturbed())
    assert provenance.config_hash(task, UAMDisturbed(force_range={"PegInHole": 10.0})) != dist
    assert provenance.config_hash(task, UAM(tick_qp="proxsuite")) != provenance.config_hash(task, UAM())
    # a randomisation range, as a class attribute or as a module constant the task declares
    monkeypatch.setattr(PegInHole, "hole_range", PegInHole.hole_range * 1.5)
    assert provenance.config_hash(task, UR10e()) != base
    valve = _hash("RotateValve", "Oracle")
    monkeypatch.setattr(rotate_valve, "HEIGHT_RANGE", (0.05, 0.25))
    assert _hash("RotateValve", "Oracle") != valve
    # the shared rates
    oracle = _hash("RotateValve", "Oracle")
    monkeypatch.setattr(scene, "PHYSICS_TIMESTEP", 0.001)
    assert _hash("RotateValve", "Oracle") != oracle


def test_the_hash_reads_the_declared_configuration_not_the_imports(monkeypatch):
    """A module constant no class declares, or a module a class happens to import, is not
    configuration: changing it leaves the hash as it is (the hash once read every constant of
    every module imported where the classes are defined)."""
    from umiable_bench.embodiments.ur10e import robot as ur10e

    base = _hash("PegInHole", "UR10e")
    monkeypatch.setattr(ur10e, "JOINTS", ur10e.JOINTS + ("extra",))  # names, not configuration
    monkeypatch.setattr(ur10e, "UNRELATED_CONSTANT", 1.0, raising=False)
    assert _hash("PegInHole", "UR10e") == base


def test_config_hash_is_the_same_after_build_and_reset():
    for emb in ("Oracle", "UR10e"):
        before = _hash("PegInHole", emb)
        env = gym.make(registry.env_id("PegInHole", emb))
        env.reset(seed=3)
        u = env.unwrapped
        assert provenance.config_hash(u.task, u.embodiment) == before, emb
        env.close()


def test_own_provenance_config_wins():
    class Custom:
        scale = 2.0

        def provenance_config(self):
            return {"scale": self.scale}

    c = provenance.object_config(Custom())
    assert c["config"] == {"scale": 2.0} and c["class"].endswith("Custom")


def test_provenance_imports_only_the_standard_library():
    tree = ast.parse(Path(provenance.__file__).read_text())
    top = {a.name.split(".")[0] for n in tree.body if isinstance(n, ast.Import) for a in n.names}
    top |= {n.module.split(".")[0] for n in tree.body if isinstance(n, ast.ImportFrom) and n.module}
    assert top <= set(sys.stdlib_module_names) | {"__future__"}, top
