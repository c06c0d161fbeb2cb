"""ProxSuite as the tracking cost's QP solver (``cost_qp="proxsuite"``): the same cost and
gradient as the default active-set solver, within a tolerance, for each robot whose cost
solves QPs; a solver name out of range is refused."""
import numpy as np
import pytest

from umiable_bench.embodiments.uam import UAM, UAMDisturbed
from umiable_bench.embodiments.ur10e import UR10e
from umiable_bench.env import UmiEnv
from conftest import SATURATING, line_actions, step_action


def _state_and_actions(cls, task, cost_qp):
    """An env of ``cls(cost_qp=...)`` a few steps into a saturating motion, and candidate
    actions: slow lines and fast steps (the latter bind the robot's limits, so the QPs' active
    sets are not empty)."""
    env = UmiEnv(task, cls(cost_qp=cost_qp))
    env.reset(seed=5)
    for dx, yaw, axis in SATURATING[:2]:
        env.step(step_action(0.3 * dx, 0.3 * yaw, axis, 0.08))
    slow = line_actions(np.random.default_rng(3), 3, 0.3).detach().numpy()
    fast = np.stack([step_action(dx, yaw, axis, 0.08) for dx, yaw, axis in SATURATING[2:]])
    return env, np.concatenate([slow, fast])


@pytest.mark.parametrize("cls,task", [(UR10e, "PegInHole"), (UAM, "RotateValve"), (UAMDisturbed, "PegInHole")])
@pytest.mark.parametrize("gradient", ["exact", "frozen"])
def test_proxsuite_gives_the_default_solvers_cost_and_gradient(cls, task, gradient):
    results = []
    for cost_qp in ("active_set", "proxsuite"):
        env, A = _state_and_actions(cls, task, cost_qp)
        assert env.embodiment.cost_qp == cost_qp
        results.append(env.embodiment.tracking_cost_grad(env.model, env.data, A, gradient=gradient))
    (c0, g0), (c1, g1) = results
    assert np.all(np.isfinite(c0)) and np.abs(g0).max() > 0
    np.testing.assert_allclose(c1, c0, rtol=1e-8, atol=1e-12)
    assert np.abs(g1 - g0).max() <= 1e-6 * np.abs(g0).max()


@pytest.mark.parametrize("cls", [UR10e, UAM])
def test_an_unknown_cost_solver_is_refused_by_name(cls):
    with pytest.raises(ValueError, match=r"cost_qp must be one of \('active_set', 'proxsuite'\), got 'osqp'"):
        cls(cost_qp="osqp")
