"""The env action's bounds and value checks (``umiable_bench.env``'s module doc says what
they are): :func:`check_action_values`, shared by ``step``, ``tracking_cost`` and the
guidance, with its rot6d check :func:`validate_rot6d`, and :func:`clearly_valid`, its compiled
screen (``action_kernels.clearly_valid``)."""
from __future__ import annotations

import numpy as np

from umiable_bench.so3 import _check_last

MAX_WIDTH = 0.08
WIDTH_CLIP_MARGIN = 0.01
POSITION_BOUND = 1.0  # metres, per relative waypoint
# validate_rot6d: columns closer to parallel than this |sin(angle)| are rejected.
PARALLEL_SIN = 1e-3


def check_action_values(a: np.ndarray, name: str = "action") -> None:
    """Check the values of float64 actions ``[..., 16, 10]`` as ``step`` and ``tracking_cost``
    both do (module doc): finite; positions within ``POSITION_BOUND`` per coordinate (the
    action space); a rot6d that defines a rotation; widths within ``WIDTH_CLIP_MARGIN`` of
    ``[0, MAX_WIDTH]``. Raises ``ValueError`` naming the waypoint (and batch index) and value."""
    def where(idx) -> str:
        *b, i = (int(x) for x in idx)
        return f"{name}[{', '.join(map(str, b))}] waypoint {i}" if b else f"waypoint {i}"

    bad = ~np.isfinite(a)
    if bad.any():
        *idx, j = np.argwhere(bad)[0]
        raise ValueError(f"{name}: non-finite value {a[tuple(idx) + (j,)]} (NaN and inf are not allowed) "
                         f"at {where(idx)}, column {j}")
    p = a[..., :3]
    out = np.abs(p) > POSITION_BOUND
    if out.any():
        *idx, j = np.argwhere(out)[0]
        raise ValueError(f"{where(idx)}: position {p[tuple(idx)].tolist()} m has {'xyz'[j]} = "
                         f"{p[tuple(idx) + (j,)]:.4g} m, outside the action space's "
                         f"[-{POSITION_BOUND}, {POSITION_BOUND}] m (relative to the tcp now)")
    validate_rot6d(a[..., 3:9])
    w = a[..., 9]
    out = (w < -WIDTH_CLIP_MARGIN) | (w > MAX_WIDTH + WIDTH_CLIP_MARGIN)
    if out.any():
        idx = np.argwhere(out)[0]
        raise ValueError(f"gripper width {w[tuple(idx)]:.4f} m at {where(idx)} is outside [0, {MAX_WIDTH}] m "
                         f"(widths within {WIDTH_CLIP_MARGIN} m of the range are clipped)")


def clearly_valid(a: np.ndarray) -> bool:
    """The compiled screen of :func:`check_action_values` on float64 ``a (B, 16, 10)``: True
    where every value passes with a margin (so the full check would pass)."""
    from umiable_bench.action_kernels import clearly_valid

    return clearly_valid(np.ascontiguousarray(a), POSITION_BOUND, MAX_WIDTH, WIDTH_CLIP_MARGIN, 1e-6,
                         PARALLEL_SIN)


def validate_rot6d(d6: np.ndarray, eps: float = 1e-6) -> None:
    """Raise ``ValueError`` if any rot6d ``[..., 6]`` does not define a rotation.

    Rejected: non-finite entries, a column with norm < ``eps``, or two columns
    with |sin(angle)| < 1e-3.  Non-orthonormal but well-conditioned input passes
    (``so3.rot6d_to_mat`` orthonormalises it).  The message names the first
    offending batch index and its values.
    """
    a = np.asarray(d6, dtype=np.float64)
    _check_last(a, (6,), "validate_rot6d")
    flat = a.reshape(-1, 6)
    batch_shape = a.shape[:-1]

    def reject(mask: np.ndarray, why) -> None:
        """A ValueError for the first hit of ``mask``: ``why(label, flat index)``, the label
        naming its batch index (``rot6d[2, 0]``)."""
        hits = np.flatnonzero(mask)
        if hits.size:
            i = int(hits[0])
            idx = np.unravel_index(i, batch_shape)
            raise ValueError(why("rot6d" + (f"[{', '.join(str(int(k)) for k in idx)}]" if idx else ""), i))

    reject(~np.all(np.isfinite(flat), axis=-1), lambda at, i: f"{at} has non-finite values {flat[i].tolist()}")
    n0 = np.linalg.norm(flat[:, :3], axis=-1)
    n1 = np.linalg.norm(flat[:, 3:], axis=-1)
    for col, n in (("c0", n0), ("c1", n1)):
        reject(n < eps, lambda at, i: f"{at}: column {col} has norm {n[i]:.3g} < eps={eps:g}; "
                                      f"values {flat[i].tolist()} do not define a rotation")
    # Both norms are >= eps here, so the division is safe.
    sin = np.linalg.norm(np.cross(flat[:, :3], flat[:, 3:]), axis=-1) / (n0 * n1)
    reject(sin < PARALLEL_SIN, lambda at, i: f"{at}: columns are (near) parallel, |sin angle| = {sin[i]:.3g} "
                                             f"< {PARALLEL_SIN:g}; values {flat[i].tolist()} do not define a rotation")
