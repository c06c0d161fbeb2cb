"""The env action's bounds and value checks (``umiable_bench.env``'s module doc says what
they are): :func:`check_action_values`, shared by ``step``, ``tracking_cost`` and the
guidance, and :func:`clearly_valid`, its compiled screen (``action_kernels.clearly_valid``)."""
from __future__ import annotations

import numpy as np

from umiable_bench import geometry as geo

MAX_WIDTH = 0.08
WIDTH_CLIP_MARGIN = 0.01
POSITION_BOUND = 1.0  # metres, per relative waypoint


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
    geo.validate_rot6d(a[..., 3:9])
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
                         geo._PARALLEL_SIN)
