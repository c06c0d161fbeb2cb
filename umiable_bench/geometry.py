"""SE(3) poses in numpy: 4x4 homogeneous matrices ``[[R, p], [0, 1]]``, with their
positions, quaternions and the actions' ``[p (3), rot6d (6)]`` (``pose_to_vec9``).

Every function accepts arbitrary leading batch dimensions, broadcasting between arguments
where it makes sense, and keeps a floating input dtype. The rotations under them are
:mod:`umiable_bench.so3` (its conventions hold here), whose numpy functions this module
exports too, so that ``geometry`` is the one import for poses and rotations.
"""

from __future__ import annotations

import numpy as np

from umiable_bench.so3 import (_SMALL_ANGLE_SQ, _TINY, _check_last, _f, _log_parts, _mT,  # noqa: F401
                               _normalize, mat_to_quat, mat_to_rot6d, quat_conj, quat_mul, quat_to_mat,
                               random_rotation, rot6d_to_mat, rot_z, rotation_error, skew, slerp, slerp_quat,
                               so3_exp, so3_log, vee)

__all__ = [
    # rotations (umiable_bench.so3)
    "quat_to_mat", "mat_to_quat", "quat_mul", "quat_conj",
    "mat_to_rot6d", "rot6d_to_mat",
    "skew", "vee", "so3_log", "so3_exp", "rot_z",
    "slerp_quat", "slerp", "rotation_error", "random_rotation",
    # poses
    "make_pose", "pose_inv", "pose_to_pq", "pq_to_pose", "relative_pose",
    "pose_to_vec9", "vec9_to_pose", "interpolate_pose",
]


def make_pose(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Position ``[..., 3]`` and rotation ``[..., 3, 3]`` -> pose ``[..., 4, 4]`` (broadcasting)."""
    p, R = _f(p), _f(R)
    _check_last(p, (3,), "make_pose p")
    _check_last(R, (3, 3), "make_pose R")
    batch = np.broadcast_shapes(p.shape[:-1], R.shape[:-2])
    T = np.zeros(batch + (4, 4), dtype=np.result_type(p, R))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1
    return T


def pose_inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform ``[..., 4, 4]`` (uses R^T, not a general inverse)."""
    T = _f(T)
    _check_last(T, (4, 4), "pose_inv")
    Rt = _mT(T[..., :3, :3])
    return make_pose(-(Rt @ T[..., :3, 3:4])[..., 0], Rt)


def pose_to_pq(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose ``[..., 4, 4]`` -> (position ``[..., 3]``, quaternion wxyz ``[..., 4]``)."""
    T = _f(T)
    _check_last(T, (4, 4), "pose_to_pq")
    return T[..., :3, 3].copy(), mat_to_quat(T[..., :3, :3])


def pq_to_pose(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(position ``[..., 3]``, quaternion wxyz ``[..., 4]``) -> pose ``[..., 4, 4]``."""
    return make_pose(p, quat_to_mat(q))


def relative_pose(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``inv(T_a) @ T_b``: pose of frame b expressed in frame a."""
    return pose_inv(T_a) @ _f(T_b)


def pose_to_vec9(T: np.ndarray) -> np.ndarray:
    """Pose ``[..., 4, 4]`` -> ``[p (3), rot6d (6)]`` ``[..., 9]``."""
    T = _f(T)
    _check_last(T, (4, 4), "pose_to_vec9")
    return np.concatenate([T[..., :3, 3], mat_to_rot6d(T[..., :3, :3])], axis=-1)


def vec9_to_pose(v: np.ndarray) -> np.ndarray:
    """``[p (3), rot6d (6)]`` ``[..., 9]`` -> pose ``[..., 4, 4]`` (rot6d orthonormalised)."""
    v = _f(v)
    _check_last(v, (9,), "vec9_to_pose")
    return make_pose(v[..., :3], rot6d_to_mat(v[..., 3:]))


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, s: float | np.ndarray) -> np.ndarray:
    """Linear position interpolation plus :func:`slerp` of the rotations."""
    T0, T1 = _f(T0), _f(T1)
    s = np.asarray(s, dtype=np.result_type(T0, T1))
    p = (1 - s[..., None]) * T0[..., :3, 3] + s[..., None] * T1[..., :3, 3]
    return make_pose(p, slerp(T0[..., :3, :3], T1[..., :3, :3], s))
