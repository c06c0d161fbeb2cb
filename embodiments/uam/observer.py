"""The UAM's estimate of the external wrench on its base, from its own state history (what
``UAM.wrench_estimate`` returns and its tracking cost uses; the controller does not).

Each 50 Hz tick the model (``model_kernels.rk4``) predicts the state just read from the last
tick's state and command, with the current estimate acting as a constant body wrench at the
base origin; the estimate then moves by :data:`OBSERVER_GAIN` of the wrench the missed
momentum implies, ``Y (nu_l - nu_l_predicted) / dt``. A first-order observer (time constant
about 0.1 s): it sees whatever the model lacks, a carried payload's weight, contact, wind, and
never the simulator's applied force.
"""
from __future__ import annotations

import numpy as np

from umiable_bench.embodiments.uam import model_kernels

OBSERVER_GAIN = 0.2  # the share of a tick's missed wrench the estimate takes


class WrenchObserver:
    """The estimate ``(6,)`` (force N, torque N m, body frame, at the base origin) and the last
    tick it predicts from."""

    def __init__(self, dt: float, n_sub: int) -> None:
        self.dt, self.n_sub = float(dt), int(n_sub)
        # the last tick's state and command, and the prediction's scratch: kept, not allocated
        # per tick (the command's length is the robot's, known at the first remember)
        self._s0, self._x, self._pred = (np.empty(model_kernels.NS) for _ in range(3))
        self._u0 = self._u = np.empty(0)
        self.reset()

    def reset(self) -> None:
        self.estimate = np.zeros(6)
        self._dyn: model_kernels.Dynamics | None = None  # the model locked at the last tick

    def observe(self, s: np.ndarray) -> None:
        """One step at the flat state just read, ``s (28)``."""
        if self._dyn is None:
            return
        x0, u = self._x, self._u
        x0[:] = self._s0
        u[:] = self._u0
        x0[22:28] += self.estimate  # a constant wrench: the rotors' state and command together
        u[:6] += self.estimate
        model_kernels.rk4(x0, u, self.dt, self.n_sub, self._dyn, self._pred)
        innovation = self._dyn.Y @ (s[12:18] - self._pred[12:18]) / self.dt
        if np.all(np.isfinite(innovation)):
            self.estimate += OBSERVER_GAIN * innovation

    def remember(self, s: np.ndarray, u: np.ndarray, dyn: model_kernels.Dynamics) -> None:
        """What the next step predicts from: this tick's state, the command sent and the model
        locked here."""
        if self._u0.shape != np.shape(u):
            self._u0, self._u = np.empty(np.shape(u)), np.empty(np.shape(u))
        self._s0[:] = s
        self._u0[:] = u
        self._dyn = dyn
