"""SO(3) / SE(3) helpers in numpy.

Conventions (shared by every function in this module):

* Quaternions are in MuJoCo order ``wxyz`` (scalar first), Hamilton product.
  Functions returning quaternions normalise them and pick the ``w >= 0``
  representative.
* Rotation matrices act on column vectors: ``v_world = R @ v_body``.
* ``rot6d`` is the first two *columns* of the rotation matrix concatenated as
  ``[c0 (3), c1 (3)]``, so ``rot6d[..., :3]`` is the image of the x axis and
  ``rot6d[..., 3:]`` the image of the y axis.  Decoding is Gram-Schmidt:
  normalise ``c0``; remove its component from ``c1`` and normalise;
  ``c2 = c0 x c1``.
* Rotation vectors (``so3_log`` / ``so3_exp``) are axis * angle, angle in
  ``[0, pi]``.
* Poses are 4x4 homogeneous matrices ``[[R, p], [0, 1]]``.
* ``pose_to_vec9`` gives ``[p (3), rot6d (6)]``.

Every function accepts arbitrary leading batch dimensions (``[..., 3, 3]``,
``[..., 4]``, ...), broadcasting between arguments where it makes sense.
numpy functions keep a floating input dtype (integers become float64). The
controllers' compiled loops have their own one-rotation helpers
(``embodiments/so3_kernels.py``), held to these by tests; the torch twins the tests'
autograd oracles use are ``tests/oracles/geometry_t.py``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    # numpy
    "quat_to_mat", "mat_to_quat", "quat_mul", "quat_conj",
    "mat_to_rot6d", "rot6d_to_mat", "validate_rot6d",
    "skew", "vee", "so3_log", "so3_exp", "rot_z",
    "make_pose", "pose_inv", "pose_to_pq", "pq_to_pose", "relative_pose",
    "pose_to_vec9", "vec9_to_pose", "slerp_quat", "slerp", "interpolate_pose",
    "rotation_error", "random_rotation",
]

# Below this squared angle the closed forms of exp/log are replaced by Taylor
# series: the closed forms divide by the angle (and in the torch twins the unused
# branch of a `where` still needs finite gradients).
_SMALL_ANGLE_SQ = 1e-8
# Floor for norms used as denominators; only hit by degenerate input.
_TINY = 1e-12
# validate_rot6d: columns closer to parallel than this |sin(angle)| are rejected.
_PARALLEL_SIN = 1e-3


# --------------------------------------------------------------------------
# numpy
# --------------------------------------------------------------------------

def _f(x: np.ndarray | list | float) -> np.ndarray:
    """Return x as a floating numpy array, keeping float32 if given."""
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    return a


def _check_last(a, shape: tuple[int, ...], name: str) -> None:
    if tuple(a.shape[a.ndim - len(shape):]) != shape or a.ndim < len(shape):
        raise ValueError(f"{name}: expected trailing shape {shape}, got {tuple(a.shape)}")


def _normalize(v: np.ndarray) -> np.ndarray:
    # np.linalg.norm(v, axis=-1, keepdims=True) as it computes it, without its wrapper
    n = np.sqrt(np.add.reduce(v * v, axis=-1, keepdims=True))
    return v / np.maximum(n, _TINY)


def _mT(a: np.ndarray) -> np.ndarray:
    return np.swapaxes(a, -1, -2)


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Quaternion(s) ``[..., 4]`` (wxyz, normalised internally) -> rotation ``[..., 3, 3]``."""
    q = _f(q)
    _check_last(q, (4,), "quat_to_mat")
    q = _normalize(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3), dtype=q.dtype)
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def _quat_candidates(R):
    """Shepperd's four candidate vectors; candidate i equals 4*q_i*q for unit q.

    Returns (denominators [..., 4], candidates [..., 4, 4]).  The candidate with
    the largest denominator has norm >= 2, so normalising it is well conditioned.
    """
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    dens = np.empty(R.shape[:-2] + (4,), dtype=R.dtype)
    dens[..., 0] = 1 + r00 + r11 + r22
    dens[..., 1] = 1 + r00 - r11 - r22
    dens[..., 2] = 1 - r00 + r11 - r22
    dens[..., 3] = 1 - r00 - r11 + r22
    # the symmetric candidate matrix: its diagonal the denominators, off it the sums and
    # differences (each entry is computed once and placed twice)
    c = np.empty(R.shape[:-2] + (4, 4), dtype=R.dtype)
    for i in range(4):
        c[..., i, i] = dens[..., i]
    for (i, j), v in (((0, 1), r21 - r12), ((0, 2), r02 - r20), ((0, 3), r10 - r01),
                      ((1, 2), r01 + r10), ((1, 3), r02 + r20), ((2, 3), r12 + r21)):
        c[..., i, j] = c[..., j, i] = v
    return dens, c


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation ``[..., 3, 3]`` -> unit quaternion ``[..., 4]`` (wxyz, w >= 0), Shepperd's method."""
    R = _f(R)
    _check_last(R, (3, 3), "mat_to_quat")
    dens, cands = _quat_candidates(R)
    idx = np.argmax(dens, axis=-1)[..., None, None]
    q = np.take_along_axis(cands, idx, axis=-2)[..., 0, :]
    q = _normalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def quat_mul(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product ``q1 * q2`` of wxyz quaternions (rotation q2 then q1)."""
    q1, q2 = _f(q1), _f(q2)
    w1, x1, y1, z1 = np.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(q2, -1, 0)
    return np.stack([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Quaternion conjugate (the inverse for unit quaternions)."""
    q = _f(q)
    return q * np.array([1, -1, -1, -1], dtype=q.dtype)


def mat_to_rot6d(R: np.ndarray) -> np.ndarray:
    """Rotation ``[..., 3, 3]`` -> rot6d ``[..., 6]`` = ``[c0, c1]`` (first two columns)."""
    R = _f(R)
    _check_last(R, (3, 3), "mat_to_rot6d")
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def rot6d_to_mat(d6: np.ndarray) -> np.ndarray:
    """rot6d ``[..., 6]`` -> rotation ``[..., 3, 3]`` by Gram-Schmidt.

    Degenerate input (zero or parallel columns) yields a meaningless matrix
    rather than NaN; call :func:`validate_rot6d` first when input is untrusted.
    """
    d6 = _f(d6)
    _check_last(d6, (6,), "rot6d_to_mat")
    c0 = _normalize(d6[..., :3])
    b = d6[..., 3:]
    c1 = _normalize(b - np.sum(c0 * b, axis=-1, keepdims=True) * c0)
    R = np.empty(d6.shape[:-1] + (3, 3), dtype=np.result_type(c0, c1))
    R[..., 0] = c0
    R[..., 1] = c1
    # c0 x c1 as np.cross computes it (each product rounded, then the difference)
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        R[..., i, 2] = c0[..., j] * c1[..., k] - c0[..., k] * c1[..., j]
    return R


def validate_rot6d(d6: np.ndarray, eps: float = 1e-6) -> None:
    """Raise ``ValueError`` if any rot6d ``[..., 6]`` does not define a rotation.

    Rejected: non-finite entries, a column with norm < ``eps``, or two columns
    with |sin(angle)| < 1e-3.  Non-orthonormal but well-conditioned input passes
    (``rot6d_to_mat`` orthonormalises it).  The message names the first
    offending batch index and its values.
    """
    a = np.asarray(d6, dtype=np.float64)
    _check_last(a, (6,), "validate_rot6d")
    flat = a.reshape(-1, 6)
    batch_shape = a.shape[:-1]

    def first_bad(mask: np.ndarray) -> tuple[int, str] | None:
        """Flat index and a printable label (``rot6d[2, 0]``) of the first hit."""
        hits = np.flatnonzero(mask)
        if hits.size == 0:
            return None
        i = int(hits[0])
        idx = np.unravel_index(i, batch_shape)
        return i, "rot6d" + (f"[{', '.join(str(int(k)) for k in idx)}]" if idx else "")

    bad = first_bad(~np.all(np.isfinite(flat), axis=-1))
    if bad:
        i, idx = bad
        raise ValueError(f"{idx} has non-finite values {flat[i].tolist()}")
    n0 = np.linalg.norm(flat[:, :3], axis=-1)
    n1 = np.linalg.norm(flat[:, 3:], axis=-1)
    for col, n in (("c0", n0), ("c1", n1)):
        bad = first_bad(n < eps)
        if bad:
            i, idx = bad
            raise ValueError(
                f"{idx}: column {col} has norm {n[i]:.3g} < eps={eps:g}; "
                f"values {flat[i].tolist()} do not define a rotation")
    # Both norms are >= eps here, so the division is safe.
    sin = np.linalg.norm(np.cross(flat[:, :3], flat[:, 3:]), axis=-1) / (n0 * n1)
    bad = first_bad(sin < _PARALLEL_SIN)
    if bad:
        i, idx = bad
        raise ValueError(
            f"{idx}: columns are (near) parallel, |sin angle| = {sin[i]:.3g} "
            f"< {_PARALLEL_SIN:g}; values {flat[i].tolist()} do not define a rotation")


def skew(w: np.ndarray) -> np.ndarray:
    """Vector ``[..., 3]`` -> skew-symmetric matrix ``[..., 3, 3]`` with ``skew(w) @ v = w x v``."""
    w = _f(w)
    _check_last(w, (3,), "skew")
    S = np.zeros(w.shape + (3,))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return S


def vee(S: np.ndarray) -> np.ndarray:
    """Skew-symmetric ``[..., 3, 3]`` -> vector ``[..., 3]`` (inverse of :func:`skew`).

    Reads ``(S[2,1], S[0,2], S[1,0])``; the input is assumed skew-symmetric.
    """
    S = _f(S)
    _check_last(S, (3, 3), "vee")
    return np.stack([S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]], axis=-1)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation vector ``[..., 3]`` -> rotation ``[..., 3, 3]`` (Rodrigues)."""
    w = _f(w)
    _check_last(w, (3,), "so3_exp")
    th2 = np.sum(w * w, axis=-1)[..., None, None]
    small = th2 < _SMALL_ANGLE_SQ
    th = np.sqrt(np.where(small, 1.0, th2))
    # B uses the half-angle form to avoid cancellation in 1 - cos.
    a = np.where(small, 1 - th2 / 6 + th2 * th2 / 120, np.sin(th) / th)
    b = np.where(small, 0.5 - th2 / 24 + th2 * th2 / 720,
                 0.5 * (np.sin(th / 2) / (th / 2)) ** 2)
    K = skew(w)
    eye = np.eye(3, dtype=w.dtype)
    return (eye + a * K + b * (K @ K)).astype(w.dtype, copy=False)


def _log_parts(R, xp):
    """Shared pieces of so3_log: v = sin(th)*axis, s^2 = |v|^2, cos(th)."""
    v = 0.5 * xp.stack([R[..., 2, 1] - R[..., 1, 2],
                        R[..., 0, 2] - R[..., 2, 0],
                        R[..., 1, 0] - R[..., 0, 1]], -1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1)
    return v, c


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation ``[..., 3, 3]`` -> rotation vector ``[..., 3]`` with angle in [0, pi].

    The angle comes from ``atan2(sin, cos)`` (well conditioned everywhere).
    For angles above pi/2 the axis is read from the symmetric part
    ``(R + R^T)/2 - cos I = (1 - cos) a a^T`` because ``R - R^T`` vanishes at pi;
    the sign is then fixed from the antisymmetric part.
    """
    R = _f(R)
    _check_last(R, (3, 3), "so3_log")
    v, c = _log_parts(R, np)
    s2 = np.sum(v * v, axis=-1)
    s = np.sqrt(s2)
    th = np.arctan2(s, c)
    # Small/medium angles: w = v * th / sin(th).
    ratio = np.where(s2 < _SMALL_ANGLE_SQ, 1 + s2 / 6, th / np.maximum(s, _TINY))
    w_small = v * ratio[..., None]
    # Large angles: axis from the dominant column of the symmetric part.
    B = 0.5 * (R + _mT(R)) - c[..., None, None] * np.eye(3, dtype=R.dtype)
    j = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
    col = np.take_along_axis(B, j[..., None, None], axis=-1)[..., 0]
    axis = _normalize(col)
    sign = np.where(np.sum(axis * v, axis=-1) < 0, -1.0, 1.0).astype(R.dtype)
    w_large = axis * (sign * th)[..., None]
    return np.where((c < 0)[..., None], w_large, w_small)


def rot_z(angle: float | np.ndarray) -> np.ndarray:
    """Rotation(s) by ``angle`` ``[...]`` (rad) about z: ``[..., 3, 3]``."""
    a = _f(angle)
    c, s = np.cos(a), np.sin(a)
    o, one = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, o], axis=-1), np.stack([s, c, o], axis=-1),
                     np.stack([o, o, one], axis=-1)], axis=-2)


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


def slerp_quat(q0: np.ndarray, q1: np.ndarray, s: float | np.ndarray) -> np.ndarray:
    """Slerp of unit quaternions ``[..., 4]`` already in one hemisphere (``q0 . q1 >= 0``,
    so it takes the short way); ``s`` broadcasts against their batch dims. The result is
    normalised but keeps its sign (no ``w >= 0`` flip)."""
    dot = np.minimum(np.maximum(np.sum(q0 * q1, axis=-1), -1.0), 1.0)  # np.clip's values
    theta = np.arccos(dot)
    small = theta < 1e-6
    sin_t = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1 - s, np.sin((1 - s) * theta) / sin_t)
    w1 = np.where(small, s, np.sin(s * theta) / sin_t)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def slerp(R0: np.ndarray, R1: np.ndarray, s: float | np.ndarray) -> np.ndarray:
    """Geodesic interpolation ``R0 @ exp(s * log(R0^T R1))``, the short way; s=0 -> R0,
    s=1 -> R1 (:func:`slerp_quat` on the rotations' quaternions).

    ``s`` is a scalar or an array broadcasting against the batch dims of R0/R1
    (shape ``[...]``, no trailing 3x3).  For relative angles of exactly pi the
    direction of travel is arbitrary.
    """
    R0, R1 = _f(R0), _f(R1)
    s = np.asarray(s, dtype=np.result_type(R0, R1))
    q0, q1 = mat_to_quat(R0), mat_to_quat(R1)
    q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
    return quat_to_mat(slerp_quat(q0, q1, s))


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, s: float | np.ndarray) -> np.ndarray:
    """Linear position interpolation plus :func:`slerp` of the rotations."""
    T0, T1 = _f(T0), _f(T1)
    s = np.asarray(s, dtype=np.result_type(T0, T1))
    p = (1 - s[..., None]) * T0[..., :3, 3] + s[..., None] * T1[..., :3, 3]
    return make_pose(p, slerp(T0[..., :3, :3], T1[..., :3, :3], s))


def rotation_error(R: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """Attitude error ``e_R = 0.5 * vee(R_ref^T R - R^T R_ref)`` ``[..., 3]``.

    Equals ``sin(angle) * axis`` of ``R_ref^T R`` (body-frame error), so it is
    ~ the rotation vector for small errors and vanishes again at pi.
    """
    R, R_ref = _f(R), _f(R_ref)
    M = _mT(R_ref) @ R
    return 0.5 * vee(M - _mT(M))


def random_rotation(rng: np.random.Generator, size: int | tuple[int, ...] | None = None) -> np.ndarray:
    """Rotation(s) drawn uniformly (Haar measure) on SO(3): ``[3, 3]`` or ``[*size, 3, 3]``.

    A normalised 4D standard normal is uniform on S^3, and the double cover
    S^3 -> SO(3) pushes that forward to the Haar measure.
    """
    shape = () if size is None else ((size,) if isinstance(size, int) else tuple(size))
    q = rng.standard_normal(shape + (4,))
    # Resample the (probability ~0) near-zero draws so normalisation is stable.
    n = np.linalg.norm(q, axis=-1)
    while np.any(n < 1e-6):
        bad = n < 1e-6
        q[bad] = rng.standard_normal((int(bad.sum()), 4))
        n = np.linalg.norm(q, axis=-1)
    return quat_to_mat(q)
