"""Scene composition and the shared gripper."""
import gymnasium as gym
import mujoco
import numpy as np

from umiable_bench.embodiments.gripper import MAX_WIDTH, TCP_OFFSET, Gripper
from umiable_bench.scene import PHYSICS_TIMESTEP, Arena


def test_physics_options():
    m = Arena().compile()
    assert m.opt.timestep == PHYSICS_TIMESTEP == 0.002
    np.testing.assert_allclose(m.opt.gravity, [0, 0, -9.81])


def test_gripper_asset_matches_constants():
    g = Gripper()
    np.testing.assert_allclose(g.mjcf_model.find("site", "tcp").pos, TCP_OFFSET)
    ranges = [g.mjcf_model.find("joint", n).dclass.joint.range for n in ("finger_left", "finger_right")]
    assert sum(r[1] for r in ranges) == MAX_WIDTH


def test_gripper_opens_closes_and_holds_a_grasp():
    env = gym.make("umiable/PickAndPlace-Oracle-v0")
    env.reset(seed=0)
    u = env.unwrapped
    m, d = u.model, u.data
    for w in (0.0, 0.05, 0.08):
        for _ in range(50):
            u.gripper.command(d, w)
            u.embodiment.physics_step(m, d, 10)
        assert abs(u.gripper.width(d) - w) < 1e-3


def test_each_body_attached_once():
    env = gym.make("umiable/OpenAndRetrieve-Oracle-v0")
    m = env.unwrapped.model
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(m.nbody)]
    assert len(names) == len(set(names))
    assert any(n and n.startswith("umi_gripper/") for n in names)


def test_in_contact_decides_as_the_pairwise_isin_does():
    """The set lookups of ``in_contact`` against the numpy expression it replaced, on random
    contact lists (either geom order, repeats, none) and geom groups as lists and arrays."""
    from types import SimpleNamespace

    from umiable_bench.scene import in_contact

    rng = np.random.default_rng(0)
    for trial in range(300):
        n = int(rng.integers(0, 12))
        g1, g2 = rng.integers(0, 15, 20), rng.integers(0, 15, 20)
        data = SimpleNamespace(ncon=n, contact=SimpleNamespace(geom1=g1, geom2=g2))
        A = rng.choice(15, int(rng.integers(1, 6)), replace=False)
        B = [int(rng.integers(0, 15))]
        a = np.isin(g1[:n], A) & np.isin(g2[:n], B)
        b = np.isin(g2[:n], A) & np.isin(g1[:n], B)
        expected = bool(np.any(a | b))
        assert in_contact(None, data, A if trial % 2 else A.tolist(), B) is expected
