"""Arm kinematics from Pinocchio, loaded from the robot's own MJCF (the file MuJoCo simulates).

:class:`PinocchioArm` evaluates the tcp pose and its LOCAL_WORLD_ALIGNED Jacobian for a batch
of configurations: ``fk_jacobian`` by one Pinocchio call per sample (about 1.5 us of C++ each,
about 17 us with the Python around it), ``fk_jacobian_compiled`` by the same chain read from
Pinocchio's model once and evaluated in compiled code (``kinematics_kernels.chain_fk_jacobian``,
Pinocchio's values to 1e-12), which the UR10e's compiled loops call without leaving numba.
The second-order kinematics the exact
tracking-cost gradient needs, ``d(J(q) y)/dq``, follows in closed form from the Jacobian's
own columns (``cost_kernels._jacobian_derivative``).

Conventions: ``J[:, i] = [z_i x (x - o_i); z_i]`` for revolute joint i with world axis ``z_i``
through ``o_i``, rows = tcp linear velocity then angular velocity, both in the model's root
frame.
"""
from __future__ import annotations

import os
import tempfile
import warnings

import numpy as np
import pinocchio as pin

_REVOLUTE = ("JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned")


def model_from_mjcf_string(xml: str, free_flyer: bool = False) -> pin.Model:
    """``pin.buildModelFromMJCF`` on an MJCF document held in memory; ``free_flyer`` roots
    the model on a free-flyer joint (named ``root_joint``)."""
    fd, path = tempfile.mkstemp(suffix=".xml")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(xml)
        if not free_flyer:
            return pin.buildModelFromMJCF(path)
        with warnings.catch_warnings():  # the 3-argument form is deprecated for a longer name
            warnings.simplefilter("ignore", DeprecationWarning)
            out = pin.buildModelFromMJCF(path, pin.JointModelFreeFlyer(), "root_joint")
        return out[0] if isinstance(out, tuple) else out
    finally:
        os.unlink(path)


class PinocchioArm:
    """The serial revolute chain from the model root to a tool frame; other joints (fingers)
    are held at zero, which is exact as long as they are not ancestors of the tool.

    The tool frame is ``frame`` (a body) displaced by ``tool_offset`` in that body's frame.
    Why not the tcp *site* directly: Pinocchio 4.1's MJCF parser places a site relative to
    its parent joint, dropping the placements of fixed bodies in between (the gripper's mount
    body sits 11.655 cm past the UR10e's last joint, so its tcp site came out 11.7 cm off);
    body frames are placed correctly, so the tool frame is added on the mount body here and
    a test holds it to MuJoCo's tcp site.
    """

    def __init__(self, model: pin.Model, frame: str, tool_offset: np.ndarray | None = None) -> None:
        self.model = model
        body = model.getFrameId(frame)
        if body >= model.nframes:
            raise ValueError(f"frame {frame!r} is not in the Pinocchio model")
        parent = model.frames[body]
        offset = pin.SE3(np.eye(3), np.zeros(3) if tool_offset is None else np.asarray(tool_offset, float))
        self.frame_id = model.addFrame(pin.Frame(f"{frame}_tool", parent.parentJoint, body,
                                                 parent.placement * offset, pin.FrameType.OP_FRAME))
        self.data = model.createData()
        chain = []
        j = model.frames[self.frame_id].parentJoint
        while j > 0:
            chain.append(j)
            j = model.parents[j]
        chain.reverse()
        for j in chain:
            if model.joints[j].shortname() not in _REVOLUTE:
                raise ValueError(f"joint {model.names[j]} is {model.joints[j].shortname()}; "
                                 "PinocchioArm supports revolute chains")
        self.joint_names = [model.names[j] for j in chain]
        self.idx_q = np.array([model.joints[j].idx_q for j in chain])
        self.idx_v = np.array([model.joints[j].idx_v for j in chain])
        self.n = len(chain)
        # slices where the chain's coordinates are contiguous (the usual case): cheaper than
        # fancy indexing in the per-sample loop
        self._idx_q = _as_slice(self.idx_q)
        self._cols = _as_slice(self.idx_v)
        self._q = pin.neutral(model)
        self.lower = model.lowerPositionLimit[self.idx_q].copy()
        self.upper = model.upperPositionLimit[self.idx_q].copy()
        self.chain = _chain_parameters(model, chain, model.frames[self.frame_id].placement)

    def _full(self, q: np.ndarray) -> np.ndarray:
        self._q[self.idx_q] = q
        return self._q

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """tcp position (3,) and rotation (3, 3) at one configuration."""
        m, d = self.model, self.data
        pin.forwardKinematics(m, d, self._full(q))
        M = pin.updateFramePlacement(m, d, self.frame_id)
        return M.translation.copy(), M.rotation.copy()

    def fk_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batched: ``q (B, n)`` -> ``x (B, 3)``, ``R (B, 3, 3)``, ``J (B, 6, n)``."""
        q = np.atleast_2d(q)
        B = q.shape[0]
        m, d, fid, full = self.model, self.data, self.frame_id, self._q
        oMf, frame_jacobian, lwa = d.oMf, pin.computeFrameJacobian, pin.LOCAL_WORLD_ALIGNED
        T, J = np.empty((B, 4, 4)), np.empty((B, 6, self.n))
        cols, idx_q = self._cols, self._idx_q
        for b in range(B):
            full[idx_q] = q[b]
            # computeFrameJacobian runs the forward kinematics and updates oMf[fid] too
            J[b] = frame_jacobian(m, d, full, fid, lwa)[:, cols]
            T[b] = oMf[fid].homogeneous  # one conversion: cheaper than .translation + .rotation
        return T[:, :3, 3].copy(), T[:, :3, :3].copy(), J


    def fk_jacobian_compiled(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`fk_jacobian` compiled (``kinematics_kernels.chain_fk_jacobian`` on the chain read from
        the model): the same kinematics to rounding, without a call into Pinocchio per sample."""
        from umiable_bench.embodiments.kinematics_kernels import chain_fk_jacobian_batch

        q = np.ascontiguousarray(np.atleast_2d(q), dtype=float)
        B = q.shape[0]
        x, R, J = np.empty((B, 3)), np.empty((B, 3, 3)), np.empty((B, 6, self.n))
        chain_fk_jacobian_batch(q, self.chain, x, R, J)
        return x, R, J


def _chain_parameters(model: pin.Model, chain: list[int], tool: pin.SE3):
    """The ``kinematics_kernels.Chain`` of ``kinematics_kernels.chain_fk_jacobian``:
    each chain joint's axis (``kind`` 0-2 an axis of its frame, 3 any) and placement in its
    parent's frame, and the tool frame in the last joint's. The chain runs from the root, each
    joint the parent of the next."""
    n = len(chain)
    kind, axis = np.empty(n, np.int64), np.zeros((n, 3))
    place_R, place_p = np.empty((n, 3, 3)), np.empty((n, 3))
    for i, j in enumerate(chain):
        if model.parents[j] != (chain[i - 1] if i else 0):
            raise ValueError(f"joint {model.names[j]}'s parent is not the chain's previous joint")
        name = model.joints[j].shortname()
        if name == "JointModelRevoluteUnaligned":
            kind[i], axis[i] = 3, np.asarray(model.joints[j].extract().axis, dtype=float)
        else:
            kind[i] = "XYZ".index(name[-1])
            axis[i, kind[i]] = 1.0
        M = model.jointPlacements[j]
        place_R[i], place_p[i] = M.rotation, M.translation
    from umiable_bench.embodiments.kinematics_kernels import Chain

    return Chain(kind, axis, place_R, place_p, np.array(tool.rotation), np.array(tool.translation))


def _as_slice(idx: np.ndarray):
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return slice(int(idx[0]), int(idx[0]) + len(idx))
    return idx
