"""SO(3): every rotation helper of the suite, in one module.

Two forms of the maths, for two kinds of caller, each held to the other by the tests
(``tests/test_so3.py``):

* **numpy**, batched (any leading dimensions, broadcasting where it makes sense; a floating
  input dtype is kept, integers become float64): quaternions, rot6d, skew / vee, exp / log,
  slerp, the attitude error and random rotations. The env, the tasks, the reference and the
  anchor call these.
* **compiled** (numba, float64 without fast-math), one rotation at a time, writing into
  ``out`` arrays: the helpers the controllers' and the costs' compiled loops call
  (``ur10e.ik_kernels``, ``ur10e.cost_kernels``, ``uam.model_kernels``, ``uam.cost_kernels``,
  the guidance step), where a numpy call per rotation would cost more than the arithmetic:
  exp / log, skew, the left Jacobian and its inverse, and rot6d's Gram-Schmidt with its
  vector-Jacobian product (the one copy of it every compiled caller shares).

The torch twins the tests' autograd oracles use are ``tests/oracles/geometry_t.py``; poses
(SE(3)) are :mod:`umiable_bench.geometry`.

Conventions (every function here):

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
  ``[0, pi]``; ``skew(w) @ v = w x v``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "quat_to_mat", "mat_to_quat", "quat_mul", "quat_conj",
    "mat_to_rot6d", "rot6d_to_mat",
    "skew", "vee", "so3_log", "so3_exp", "rot_z",
    "slerp_quat", "slerp", "rotation_error", "random_rotation",
]

# Below this squared angle the closed forms of exp/log are replaced by Taylor
# series: the closed forms divide by the angle (and in the torch twins the unused
# branch of a `where` still needs finite gradients).
_SMALL_ANGLE_SQ = 1e-8
# Floor for norms used as denominators; only hit by degenerate input.
_TINY = 1e-12
NORM_FLOOR = _TINY  # the same floor, for the compiled callers of rot6d_columns

# --------------------------------------------------------------------------
# numpy, batched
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
    rather than NaN; call ``actions.validate_rot6d`` first when input is untrusted.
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


# --------------------------------------------------------------------------
# compiled, one rotation at a time
# --------------------------------------------------------------------------

_OPT = dict(cache=True, nogil=True)


@njit(**_OPT)
def log_into(M, out):
    """``out = log(M)`` of one rotation ``M (3, 3)``, robust up to an angle of pi."""
    v0 = 0.5 * (M[2, 1] - M[1, 2])
    v1 = 0.5 * (M[0, 2] - M[2, 0])
    v2 = 0.5 * (M[1, 0] - M[0, 1])
    c = 0.5 * (M[0, 0] + M[1, 1] + M[2, 2] - 1.0)
    c = min(1.0, max(-1.0, c))
    s = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if c > -0.7:  # angle below ~134 degrees: the skew part determines the axis well
        if s < 1e-6:
            r = 1.0 + s * s / 6.0
        else:
            r = np.arctan2(s, c) / s
        out[0], out[1], out[2] = v0 * r, v1 * r, v2 * r
        return
    # near pi: the axis from the symmetric part, (M + M^T) / 2 - c I = (1 - c) n n^T
    best, k = -1.0, 0
    for i in range(3):
        d = M[i, i] - c
        if d > best:
            best, k = d, i
    n = np.empty(3)
    for i in range(3):
        n[i] = 0.5 * (M[i, k] + M[k, i]) - (c if i == k else 0.0)
    nn = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    if n[0] * v0 + n[1] * v1 + n[2] * v2 < 0.0:
        nn = -nn
    th = np.arctan2(s, c)
    for i in range(3):
        out[i] = th * n[i] / nn


@njit(**_OPT)
def exp_into(w0, w1, w2, out):
    """``out = exp([w]x)`` of the rotation vector ``(w0, w1, w2)`` (Rodrigues' formula, a
    series near zero)."""
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    if th2 < 1e-12:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = np.sqrt(th2)
        a, b = np.sin(th) / th, (1.0 - np.cos(th)) / th2
    out[0, 0] = 1.0 - b * (w1 * w1 + w2 * w2)
    out[1, 1] = 1.0 - b * (w0 * w0 + w2 * w2)
    out[2, 2] = 1.0 - b * (w0 * w0 + w1 * w1)
    out[0, 1] = -a * w2 + b * w0 * w1
    out[1, 0] = a * w2 + b * w0 * w1
    out[0, 2] = a * w1 + b * w0 * w2
    out[2, 0] = -a * w1 + b * w0 * w2
    out[1, 2] = -a * w0 + b * w1 * w2
    out[2, 1] = a * w0 + b * w1 * w2


@njit(**_OPT)
def skew_into(w, out):
    """``out = [w]x``."""
    out[0, 0] = out[1, 1] = out[2, 2] = 0.0
    out[0, 1], out[0, 2], out[1, 2] = -w[2], w[1], -w[0]
    out[1, 0], out[2, 0], out[2, 1] = w[2], -w[1], w[0]


@njit(**_OPT)
def _eye_plus(phi, a, b, out):
    """``out = I + a [phi]x + b [phi]x^2``, the form of both SO(3) Jacobians."""
    S = np.empty((3, 3))
    skew_into(phi, S)
    for i in range(3):
        for j in range(3):
            ss = 0.0
            for k in range(3):
                ss += S[i, k] * S[k, j]
            out[i, j] = (1.0 if i == j else 0.0) + a * S[i, j] + b * ss


@njit(**_OPT)
def left_jacobian_inverse(phi, out):
    """``J_l^-1(phi)``: ``exp([eta]) exp([phi]) = exp([phi + J_l^-1 eta])`` to first order."""
    th2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    if th2 < 1e-8:
        coef = 1.0 / 12.0 + th2 / 720.0
    else:
        th = np.sqrt(th2)
        coef = 1.0 / th2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th))
    _eye_plus(phi, -0.5, coef, out)


@njit(**_OPT)
def left_jacobian(phi, out):
    """``J_l(phi)``: ``exp([phi + d]) = exp([J_l d]) exp([phi])`` to first order (the inverse of
    :func:`left_jacobian_inverse`); ``J_l(phi)^T`` is the right Jacobian."""
    th2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    if th2 < 1e-8:
        b, c = 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = np.sqrt(th2)
        b, c = (1.0 - np.cos(th)) / th2, (th - np.sin(th)) / (th2 * th)
    _eye_plus(phi, b, c, out)


@njit(**_OPT)
def div_norm_vjp(v, n_eff, passes, u_bar, out):
    """The vector-Jacobian product of ``u = v / n_eff`` with ``n_eff = max(|v|, floor)`` (or
    ``sqrt(max(|v|^2, floor^2))``): ``(u_bar - v (v . u_bar) / n_eff^2) / n_eff`` where the
    norm passes its gradient (``passes``: ``|v| >= floor``, as torch's ``clamp_min``), else
    ``u_bar / n_eff`` (the floor is a constant)."""
    if passes:
        d = (v[0] * u_bar[0] + v[1] * u_bar[1] + v[2] * u_bar[2]) / (n_eff * n_eff)
        for i in range(3):
            out[i] = (u_bar[i] - v[i] * d) / n_eff
    else:
        for i in range(3):
            out[i] = u_bar[i] / n_eff


@njit(**_OPT)
def rot6d_columns(r, floor, c0, c1, c2, d, ns):
    """:func:`rot6d_to_mat` of one rot6d ``r (6,)``, each norm floored at ``floor``: the
    columns ``c0, c1, c2``, the projected second column ``d`` and the raw norms
    ``ns = (|r[:3]|, |d|)``."""
    n0 = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    m0 = max(n0, floor)
    for i in range(3):
        c0[i] = r[i] / m0
    dot = c0[0] * r[3] + c0[1] * r[4] + c0[2] * r[5]
    for i in range(3):
        d[i] = r[3 + i] - dot * c0[i]
    n1 = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    m1 = max(n1, floor)
    for i in range(3):
        c1[i] = d[i] / m1
    c2[0] = c0[1] * c1[2] - c0[2] * c1[1]
    c2[1] = c0[2] * c1[0] - c0[0] * c1[2]
    c2[2] = c0[0] * c1[1] - c0[1] * c1[0]
    ns[0], ns[1] = n0, n1


@njit(**_OPT)
def rot6d_columns_vjp(r, floor, c0, c1, c2, d, ns, Rb, r_bar, c0b, c1b, c2b, db, tmp):
    """Pull the rotation's cotangent ``Rb (3, 3)`` back through :func:`rot6d_columns` (whose
    outputs ``c0, c1, c2, d, ns`` for ``r`` are given), adding to ``r_bar (6,)``: the chain rule
    of torch's autograd through ``rot6d_to_mat_t``, each norm ``max(|v|, floor)`` passing its
    gradient where ``|v| >= floor``. ``c0b ... tmp``: scratch (3,)."""
    for i in range(3):
        c0b[i], c1b[i], c2b[i] = Rb[i, 0], Rb[i, 1], Rb[i, 2]
    # c2 = c0 x c1
    c0b[0] += c1[1] * c2b[2] - c1[2] * c2b[1]
    c0b[1] += c1[2] * c2b[0] - c1[0] * c2b[2]
    c0b[2] += c1[0] * c2b[1] - c1[1] * c2b[0]
    c1b[0] += c2b[1] * c0[2] - c2b[2] * c0[1]
    c1b[1] += c2b[2] * c0[0] - c2b[0] * c0[2]
    c1b[2] += c2b[0] * c0[1] - c2b[1] * c0[0]
    div_norm_vjp(d, max(ns[1], floor), ns[1] >= floor, c1b, db)
    dot = c0[0] * r[3] + c0[1] * r[4] + c0[2] * r[5]
    cdb = c0[0] * db[0] + c0[1] * db[1] + c0[2] * db[2]
    for i in range(3):  # d = r[3:] - (c0 . r[3:]) c0
        r_bar[3 + i] += db[i] - c0[i] * cdb
        c0b[i] -= dot * db[i] + r[3 + i] * cdb
    div_norm_vjp(r[:3], max(ns[0], floor), ns[0] >= floor, c0b, tmp)
    for i in range(3):
        r_bar[i] += tmp[i]
