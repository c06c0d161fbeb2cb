"""Arm kinematics from Pinocchio on the MJCF MuJoCo simulates (embodiments/kinematics.py), on
a small arm of its own: a branch with a prismatic joint beside the chain, a tilted fixed
mount past the last joint (where Pinocchio's MJCF sites go wrong) and a finger on it."""
import mujoco
import numpy as np
import pytest

from umiable_bench import geometry as geo
from umiable_bench.embodiments.kinematics import PinocchioArm, model_from_mjcf_string

TOOL_OFFSET = np.array([0.0, 0.0, 0.09])
ARM = f"""
<mujoco model="arm">
  <worldbody>
    <body name="base" pos="0.1 -0.2 0.3" euler="0 0 20">
      <geom type="cylinder" size="0.05 0.05"/>
      <body name="link1" pos="0 0 0.1">
        <joint name="j1" type="hinge" axis="0 0 1" range="-170 170"/>
        <geom type="capsule" size="0.03" fromto="0 0 0 0.3 0 0"/>
        <body name="side" pos="0 0.1 0">
          <joint name="slide" type="slide" axis="0 1 0" range="0 0.1"/>
          <geom type="box" size="0.02 0.02 0.02"/>
        </body>
        <body name="link2" pos="0.3 0 0">
          <joint name="j2" type="hinge" axis="0 1 0" range="-115 140"/>
          <geom type="capsule" size="0.025" fromto="0 0 0 0.25 0 0"/>
          <body name="link3" pos="0.25 0 0" euler="0 0 30">
            <joint name="j3" type="hinge" axis="1 0 0" range="-60 60"/>
            <geom type="sphere" size="0.03"/>
            <body name="link4" pos="0.04 0 0">
              <joint name="j4" type="hinge" axis="0 0.6 0.8" range="-115 115"/>
              <geom type="sphere" size="0.02"/>
              <body name="mount" pos="0.06 0.02 -0.01" euler="40 -25 10">
                <geom type="box" size="0.03 0.03 0.02"/>
                <site name="tcp" pos="{TOOL_OFFSET[0]} {TOOL_OFFSET[1]} {TOOL_OFFSET[2]}"/>
                <body name="finger" pos="0 0.02 0.03">
                  <joint name="finger" type="slide" axis="0 1 0" range="0 0.04"/>
                  <geom type="box" size="0.005 0.005 0.02"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
CHAIN = ["j1", "j2", "j3", "j4"]


@pytest.fixture(scope="module")
def arm():
    return PinocchioArm(model_from_mjcf_string(ARM), "mount", TOOL_OFFSET)


@pytest.fixture(scope="module")
def sim():
    m = mujoco.MjModel.from_xml_string(ARM)
    return m, mujoco.MjData(m)


def _set(m, d, q, others=0.0):
    for name, v in zip(CHAIN, q):
        d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]] = v
    for name in ("slide", "finger"):
        d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]] = others
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)


def test_the_chain_and_its_limits(arm):
    assert arm.joint_names == CHAIN and arm.n == 4
    # the prismatic side branch sits between j1 and j2 in the coordinates: not a slice
    assert list(arm.idx_q) == [0, 2, 3, 4]
    # MJCF angles are in degrees unless the compiler says otherwise: both parsers agree
    np.testing.assert_allclose(arm.lower, np.deg2rad([-170, -115, -60, -115]))
    np.testing.assert_allclose(arm.upper, np.deg2rad([170, 140, 60, 115]))


def test_tool_pose_and_jacobian_equal_mujocos_site(arm, sim):
    """The tcp site's pose and its Jacobian in the model's root frame, the frame of the MJCF's
    root body (Pinocchio leaves out where that body sits in the world: here 0.3 m up and
    turned), the other joints (side branch, finger) having no effect; the mount is a fixed
    body past the last joint, tilted and offset, so a tool frame placed wrongly shows."""
    m, d = sim
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
    dofs = [m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in CHAIN]
    rng = np.random.default_rng(0)
    q = rng.uniform(arm.lower, arm.upper, (16, 4))
    x, R, J = arm.fk_jacobian(q)
    for b in range(16):
        _set(m, d, q[b], others=0.03)
        T_base = geo.make_pose(d.xpos[base], d.xmat[base].reshape(3, 3))
        T_site = geo.pose_inv(T_base) @ geo.make_pose(d.site_xpos[site], d.site_xmat[site].reshape(3, 3))
        np.testing.assert_allclose(x[b], T_site[:3, 3], atol=1e-12)
        np.testing.assert_allclose(R[b], T_site[:3, :3], atol=1e-12)
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jacp, jacr, site)
        Rt = T_base[:3, :3].T
        np.testing.assert_allclose(J[b, :3], Rt @ jacp[:, dofs], atol=1e-12)
        np.testing.assert_allclose(J[b, 3:], Rt @ jacr[:, dofs], atol=1e-12)
        xb, Rb = arm.fk(q[b])  # one configuration: the same pose
        np.testing.assert_allclose(xb, x[b], atol=1e-15)
        np.testing.assert_allclose(Rb, R[b], atol=1e-15)


def test_jacobian_is_the_derivative_of_the_pose(arm):
    rng = np.random.default_rng(1)
    q = rng.uniform(arm.lower, arm.upper, 4)
    _, R0, J = arm.fk_jacobian(q[None])
    h = 1e-6
    for j in range(4):
        dq = np.zeros(4)
        dq[j] = h
        (xp, Rp), (xm, Rm) = arm.fk(q + dq), arm.fk(q - dq)
        np.testing.assert_allclose((xp - xm) / (2 * h), J[0, :3, j], atol=1e-8)
        # angular velocity in the root frame: R(q + dq) = exp([w dq]) R(q)
        np.testing.assert_allclose(geo.so3_log(Rp @ Rm.T) / (2 * h), J[0, 3:, j], atol=1e-8)


def test_the_compiled_kinematics_are_pinocchios(arm):
    """``fk_jacobian_compiled`` (the chain read from the model, one compiled call) against
    Pinocchio's, on random configurations of this arm and of the UR10e and UAM arms."""
    import gymnasium as gym

    import umiable_bench  # noqa: F401  (registers the ids)

    arms = [arm] + [gym.make(f"umiable/PegInHole-{e}-v0").unwrapped.embodiment.arm for e in ("UR10e", "UAM")]
    rng = np.random.default_rng(5)
    for a in arms:
        lo, hi = np.maximum(a.lower, -np.pi), np.minimum(a.upper, np.pi)
        q = rng.uniform(lo, hi, (64, a.n))
        for ref, fast in zip(a.fk_jacobian(q), a.fk_jacobian_compiled(q)):
            np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-12)
        x, R, J = a.fk_jacobian_compiled(q[0])  # one configuration
        assert x.shape == (1, 3) and R.shape == (1, 3, 3) and J.shape == (1, 6, a.n)


def test_bad_frames_are_errors():
    model = model_from_mjcf_string(ARM)
    with pytest.raises(ValueError, match="'nowhere' is not in the Pinocchio model"):
        PinocchioArm(model, "nowhere")
    with pytest.raises(ValueError, match="joint slide is JointModelPY; PinocchioArm supports revolute chains"):
        PinocchioArm(model_from_mjcf_string(ARM), "side")


def test_free_flyer_root():
    fixed, free = model_from_mjcf_string(ARM), model_from_mjcf_string(ARM, free_flyer=True)
    assert free.joints[1].shortname() == "JointModelFreeFlyer" and free.names[1] == "root_joint"
    assert free.nq == fixed.nq + 7 and free.nv == fixed.nv + 6
