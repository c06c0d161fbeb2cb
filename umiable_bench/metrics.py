"""Success rates with Wilson intervals, UMI-ability and gap closed (the design's definitions)."""
from __future__ import annotations

import math
from typing import Mapping

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (0, 1) for n = 0."""
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def umi_ability(sr_embodiment: Mapping[str, float], sr_oracle: Mapping[str, float]) -> float:
    """Mean over tasks of SR(embodiment) / SR(Oracle), over tasks where the Oracle succeeds."""
    ratios = [sr_embodiment[t] / sr_oracle[t] for t in sr_embodiment if sr_oracle.get(t, 0.0) > 0]
    return float(sum(ratios) / len(ratios)) if ratios else float("nan")


def gap_closed(sr_eadp: float, sr_dp: float, sr_oracle: float) -> float:
    """(SR_EADP - SR_DP) / (SR_Oracle - SR_DP); NaN when there is no gap to close."""
    gap = sr_oracle - sr_dp
    return float((sr_eadp - sr_dp) / gap) if gap > 0 else float("nan")
