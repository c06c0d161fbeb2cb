"""``LaggyOracle``: a generic imprecise robot, for choosing recipes on, never for scoring.

The policy is embodiment-agnostic, so its recipe (demonstration style, steps, data) is chosen
without the test embodiments: on the Oracle, which saturates near 100%, and on this one, which
is none of them. It is the Oracle's flying gripper whose target is the reference seen through
a first-order lag (time constant :data:`LAG_TAU`) plus a smooth random position offset (per
axis three sinusoids between :data:`OFFSET_FREQ` Hz, scaled to :data:`OFFSET_SCALE`: about a
centimetre), drawn per episode from the env's generator. A policy scores well on it only if it
recovers from tracking errors it did not cause, which is what the UAMs demand, without a
choice being fitted to a UAM.

It is **not** one of the suite's 16 envs: importing this module registers it (so every task
pairs with it), and nothing imports it but a caller who asks, e.g.
``umiable --plugin umiable_bench.embodiments.validation evaluate --embodiment LaggyOracle
--seed 2000 ...`` or :mod:`umiable_bench.leaderboard.validate`. Its ``tracking_cost`` is the
Oracle's (zero): guidance is tuned on the embodiment it guides.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from umiable_bench import geometry as geo
from umiable_bench import registry
from umiable_bench.embodiments.oracle import Oracle
from umiable_bench.reference import CONTROL_DT, Reference

NAME = "LaggyOracle"
LAG_TAU = 0.2  # s
OFFSET_SCALE = 0.01  # m, per axis
OFFSET_FREQ = (0.15, 0.5)  # Hz


class LaggyOracle(Oracle):
    name = NAME

    def reset(self, model, data, T_ee, rng) -> None:
        super().reset(model, data, T_ee, rng)
        self._p, self._R = T_ee[:3, 3].copy(), T_ee[:3, :3].copy()
        n = 3
        self._freq = rng.uniform(*OFFSET_FREQ, (3, n))
        self._phase = rng.uniform(0, 2 * np.pi, (3, n))
        self._amp = rng.uniform(0.5, 1.0, (3, n)) / np.sqrt(n)

    def offset(self, t: float) -> np.ndarray:
        """The position offset (m, world frame) at ``t``: zero at the start, ramped in over 1 s."""
        ramp = min(1.0, t / 1.0)
        return ramp * OFFSET_SCALE * np.sum(self._amp * np.sin(2 * np.pi * self._freq * t + self._phase)
                                            - self._amp * np.sin(self._phase), axis=1)

    def control(self, model, data, ref: Reference, t: float) -> dict[str, Any]:
        p_ref, R_ref = ref.pose_at(t + CONTROL_DT)
        a = CONTROL_DT / LAG_TAU  # exact discretisation is 1 - exp(-a); Euler is enough at 0.1
        self._p = self._p + a * (p_ref - self._p)
        self._R = self._R @ geo.so3_exp(a * geo.so3_log(self._R.T @ R_ref))
        self._set_target(data, self._p + self.offset(t + CONTROL_DT), self._R)
        return {"status": "ok"}


registry.register_embodiment(NAME, LaggyOracle)
