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
    """Mean over tasks of SR(embodiment) / SR(Oracle), over tasks where the Oracle succeeds.

    UMI-ability is the paper's measure of an embodiment: one policy's success on it over the
    same policy's on the Oracle, the perfect tracker (the paper's is DP's). Both rates are always
    the same agent's, so an agent's UMI-ability on the Oracle is 1 by definition; how much of
    DP's gap EADP wins back is :func:`gap_closed`, never a UMI-ability over another agent's
    Oracle rate."""
    ratios = [sr_embodiment[t] / sr_oracle[t] for t in sr_embodiment if sr_oracle.get(t, 0.0) > 0]
    return float(sum(ratios) / len(ratios)) if ratios else float("nan")


def difference_se(p1: float, n1: int, p2: float, n2: int) -> float:
    """Standard error of the difference of two independent proportions (``n`` at least 1)."""
    return (p1 * (1 - p1) / max(n1, 1) + p2 * (1 - p2) / max(n2, 1)) ** 0.5


def beyond_noise(p1: float, n1: int, p2: float, n2: int, z: float = Z95) -> bool:
    """Whether ``p1 - p2`` exceeds ``z`` standard errors of a difference of two proportions
    (where both are 0 or 1 the error is 0: then any difference counts)."""
    se = difference_se(p1, n1, p2, n2)
    return abs(p1 - p2) > z * se if se > 0 else p1 != p2


def gap_closed(sr_eadp: float, sr_dp: float, sr_oracle: float, n_dp: int | None = None,
               n_oracle: int | None = None) -> float:
    """(SR_EADP - SR_DP) / (SR_Oracle - SR_DP); NaN when there is no gap to close, and, given
    the episode counts behind DP's and the Oracle's rates, when that gap is within noise
    (:func:`beyond_noise`): a share of a gap that may be zero is not a figure."""
    gap = sr_oracle - sr_dp
    if gap <= 0:
        return float("nan")
    if n_dp is not None and n_oracle is not None and not beyond_noise(sr_oracle, n_oracle, sr_dp, n_dp):
        return float("nan")
    return float((sr_eadp - sr_dp) / gap)


def umi_ability_interval(robot: Mapping[str, list[bool]], oracle: Mapping[str, list[bool]],
                         draws: int = 4000, seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """An interval of :func:`umi_ability` from the episodes' outcomes per task (``robot[t]``,
    ``oracle[t]``: one bool an episode): the central ``level`` of the UMI-ability of success
    rates drawn from each task's Jeffreys posterior, Beta(k + 1/2, n - k + 1/2), the robot's and
    the Oracle's apart (independent episodes). Unlike a bootstrap, it does not collapse to a
    point where every episode succeeded. Seeded, so a card reads the same every time. A draw
    with an Oracle rate of 0 leaves that task out, as :func:`umi_ability` does; (NaN, NaN)
    without a task that both ran."""
    import numpy as np

    tasks = [t for t in robot if t in oracle and len(robot[t]) and len(oracle[t])]
    if not tasks:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    total = np.zeros(draws)
    for t in tasks:
        (k_r, n_r), (k_o, n_o) = ((sum(map(bool, v)), len(v)) for v in (robot[t], oracle[t]))
        sr_r = rng.beta(k_r + 0.5, n_r - k_r + 0.5, draws)
        sr_o = rng.beta(k_o + 0.5, n_o - k_o + 0.5, draws)  # never exactly 0
        total += sr_r / sr_o
    tail = 100 * (1 - level) / 2
    lo, hi = np.percentile(total / len(tasks), [tail, 100 - tail])
    return float(lo), float(hi)
