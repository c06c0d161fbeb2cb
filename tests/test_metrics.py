import math

import pytest

from umiable_bench.metrics import gap_closed, umi_ability, wilson_interval


def test_wilson_known_values():
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(30, 30)
    assert hi == 1.0 and lo == pytest.approx(0.8865, abs=1e-4)
    with pytest.raises(ValueError, match="successes=11, n=10"):
        wilson_interval(11, 10)


def test_umi_ability_and_gap_closed():
    oracle = {"a": 1.0, "b": 0.9}
    emb = {"a": 0.5, "b": 0.9}
    assert umi_ability(emb, oracle) == pytest.approx(0.75)
    assert gap_closed(0.9, 0.6, 1.0) == pytest.approx(0.75)
    assert math.isnan(gap_closed(1.0, 1.0, 1.0))
