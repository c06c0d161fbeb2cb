"""ProxSuite as the box-QP solver a user may choose (``UAM(tick_qp="proxsuite")``, the
UR10e's ``rollout(solver="proxsuite")`` and its IK step's fallback): the dense backend with
native box constraints, one persistent warm-started solver per slot, solving to its tolerance;
its active set, polished by ``box_qp``'s exact solver, gives the exact solution. The tests hold
it to the default solver within ProxSuite's tolerance.

(ProxSuite's ``BatchQP``/``solve_in_parallel`` was measured too: it handles boxes only as
general inequalities, was slower per QP here, and its in-place references crash the
interpreter when warm-started; we do not use it.)
"""
from __future__ import annotations

import numpy as np
from proxsuite import proxqp

from umiable_bench.embodiments.box_qp import BoxQPSolution, _c, guess_from_solution, solve_box_qp


class ProxsuiteBoxQP:
    """ProxSuite dense box QPs, one persistent solver per slot, warm-started across calls.

    ``solve_raw`` runs ProxSuite on every QP of the batch (``slots`` picks the persistent
    solver of each row, so that a rollout step reuses its own previous solution as the warm
    start); ``solve`` polishes its active set to the exact solution (:func:`solve_box_qp`).
    """

    def __init__(self, n: int, eps_abs: float = 1e-9, active_tol: float = 1e-7,
                 update_preconditioner: bool = True) -> None:
        self.n = n
        self.eps_abs = eps_abs
        self.active_tol = active_tol
        # False keeps the first problem's equilibration (fine when H drifts slowly, as the
        # MPC's does from tick to tick): the solution is the same, the update cheaper
        self.update_preconditioner = update_preconditioner
        self._qps: dict[int, proxqp.dense.QP] = {}

    def _qp(self, slot: int, H, g, lo, hi) -> tuple[proxqp.dense.QP, bool]:
        qp = self._qps.get(slot)
        if qp is not None:
            return qp, False
        qp = proxqp.dense.QP(self.n, 0, 0, True)
        qp.settings.eps_abs = self.eps_abs
        qp.settings.eps_rel = 0.0
        qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        qp.init(H, g, None, None, None, None, None, lo, hi, compute_preconditioner=True)
        self._qps[slot] = qp
        return qp, True

    def solve_raw(self, H, g, lo, hi, slots=None) -> tuple[np.ndarray, np.ndarray]:
        """ProxSuite's own solutions ``(B, n)`` and a solved flag per QP (no polishing)."""
        B = H.shape[0]
        slots = range(B) if slots is None else slots
        x = np.empty((B, self.n))
        ok = np.empty(B, dtype=bool)
        for b, slot in enumerate(slots):
            qp, fresh = self._qp(int(slot), H[b], g[b], lo[b], hi[b])
            if not fresh:
                qp.update(H=H[b], g=g[b], l_box=lo[b], u_box=hi[b], update_preconditioner=self.update_preconditioner)
            qp.solve()
            x[b] = qp.results.x
            ok[b] = qp.results.info.status == proxqp.QPSolverOutput.PROXQP_SOLVED
        return x, ok

    def active_set(self, raw: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """The active set of ProxSuite's solutions ``raw`` (within ``active_tol`` of a bound
        counts as at it; a non-finite value as free)."""
        guess = np.empty(raw.shape, dtype=np.int64)
        guess_from_solution(np.where(np.isfinite(raw), raw, 0.0), _c(lo), _c(hi), self.active_tol, guess)
        return guess

    def solve(self, H, g, lo, hi, slots=None) -> BoxQPSolution:
        raw, ok = self.solve_raw(H, g, lo, hi, slots)
        sol = solve_box_qp(H, g, lo, hi, self.active_set(raw, lo, hi))
        sol.status_ok &= ok
        return sol
