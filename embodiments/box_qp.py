"""Batches of small dense box-constrained QPs: ProxSuite solves, exact solution and sensitivity.

    minimise 0.5 x^T H x + g^T x   subject to   lo <= x <= hi        (H symmetric positive definite)

Two solvers give the same exact solution:

* :class:`ProxsuiteBoxQP`: ProxSuite (dense backend, native box constraints, one persistent
  warm-started solver per slot) solves to its tolerance; the active set it identifies is then
  *polished*: the KKT system on that active set is solved exactly and the KKT conditions are
  checked (a free variable outside its bounds joins the active set, an active one whose
  multiplier has the wrong sign leaves it) until they hold. This is what the 50 Hz
  controllers run.
* :func:`solve_box_qp`: the same polishing iteration started from the clipped unconstrained
  solution, vectorised over the batch. For the 6-variable IK QP it needs one to three
  iterations and is about 10x faster than a Python loop over ProxSuite solves, which is
  what the batched tracking-cost rollout needs; tests check it against ProxSuite.

Exactness matters: a finite-difference check of a cost built on the solution needs the
solution to machine precision. Its derivative is the classic active-set sensitivity, a
linear solve on the free set (:meth:`BoxQPSolution.vjp`).

(ProxSuite's ``BatchQP``/``solve_in_parallel`` was measured too: it handles boxes only as
general inequalities, was slower per QP here, and its in-place references crash the
interpreter when warm-started; we do not use it.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from proxsuite import proxqp

LOWER, FREE, UPPER = -1, 0, 1


@dataclass
class BoxQPSolution:
    x: np.ndarray  # (B, n)
    active: np.ndarray  # (B, n) in {LOWER, FREE, UPPER}
    H: np.ndarray  # (B, n, n)
    status_ok: np.ndarray  # (B,) ProxSuite reported PROXQP_SOLVED

    def vjp(self, x_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cotangents of ``(g, bound)`` from the cotangent ``x_bar`` of the solution.

        Returns ``g_bar (B, n)`` and ``b_bar (B, n)``, the cotangent of the active bound of each
        coordinate (zero where the coordinate is free). On the free set
        ``y = H_FF^-1 x_bar_F``: ``g_bar = -y``; an active coordinate passes ``x_bar - H y`` to
        its bound. The cotangent of ``H`` would be ``g_bar x^T`` (as a general matrix); no
        caller needs it as a matrix (the IK backward contracts it in place), so it is not
        formed here: for the MPC's 160-variable QPs it would be the largest array of the pass.
        """
        free = self.active == FREE
        M = masked_identity(self.H, free)
        y = np.linalg.solve(M, (x_bar * free)[..., None])[..., 0]
        c = x_bar - np.einsum("bij,bj->bi", self.H, y)
        b_bar = np.where(free, 0.0, c)
        return -y, b_bar


def masked_identity(H: np.ndarray, free: np.ndarray) -> np.ndarray:
    """``H`` with the rows and columns of non-free coordinates replaced by the identity."""
    f = free.astype(H.dtype)
    M = H * f[:, :, None] * f[:, None, :]
    n = H.shape[-1]
    M[:, np.arange(n), np.arange(n)] += 1.0 - f
    return M


def solve_on_active_set(H, g, lo, hi, active):
    """The exact minimiser with ``active`` coordinates at their bounds."""
    free = active == FREE
    xb = np.where(active == LOWER, lo, np.where(active == UPPER, hi, 0.0))
    rhs = -g - np.einsum("bij,bj->bi", H, xb)
    M = masked_identity(H, free)
    x_free = np.linalg.solve(M, (rhs * free)[..., None])[..., 0]
    return np.where(free, x_free, xb)


def _violations(H, g, lo, hi, active, x, tol):
    r = np.einsum("bij,bj->bi", H, x) + g  # = lower-bound multiplier minus upper-bound multiplier
    free = active == FREE
    return np.stack([np.where(free & (x < lo - tol), lo - x, 0.0),
                     np.where(free & (x > hi + tol), x - hi, 0.0),
                     np.where((active == LOWER) & (r < -tol), -r, 0.0),
                     np.where((active == UPPER) & (r > tol), r, 0.0)], axis=1)  # (B, 4, n)


def polish(H, g, lo, hi, active, max_iter: int | None = None, tol: float = 1e-12, pdas_iter: int = 3):
    """Refine an active-set guess until the KKT conditions hold.

    The first ``pdas_iter`` iterations change every violated coordinate at once (the
    primal-dual active-set step, which usually finishes in one or two); after that one change
    per QP per iteration, the most violated, which cannot cycle on a strictly convex QP.
    Returns ``(x, active, ok)`` with ``ok (B,)`` true where the KKT conditions hold.
    """
    active = active.copy()
    B, n = g.shape
    for it in range(max_iter or 4 * n + pdas_iter):
        x = solve_on_active_set(H, g, lo, hi, active)
        viol = _violations(H, g, lo, hi, active, x, tol)
        flat = viol.reshape(B, -1)
        k = np.argmax(flat, axis=1)
        rows = np.nonzero(flat[np.arange(B), k] > 0)[0]
        if rows.size == 0:
            return x, active, np.ones(B, dtype=bool)
        if it < pdas_iter:
            v = viol[rows] > 0
            a = active[rows]
            a = np.where(v[:, 0], LOWER, np.where(v[:, 1], UPPER, np.where(v[:, 2] | v[:, 3], FREE, a)))
            active[rows] = a
            continue
        kind, idx = k[rows] // n, k[rows] % n
        active[rows, idx] = np.choose(kind, [LOWER, UPPER, FREE, FREE])
    x = solve_on_active_set(H, g, lo, hi, active)
    ok = ~(_violations(H, g, lo, hi, active, x, tol) > 0).any(axis=(1, 2))
    return np.clip(x, lo, hi), active, ok


def solve_box_qp(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 guess: np.ndarray | None = None) -> BoxQPSolution:
    """Exact batched solution by primal-dual active-set iteration (numpy).

    The first guess is the active set of the clipped unconstrained minimiser (or ``guess``,
    e.g. the previous rollout step's active set); each iteration solves the KKT system on
    the current active set and makes the single most violated correction per QP.
    """
    if guess is None:
        x_u = np.linalg.solve(H, -g[..., None])[..., 0]
        guess = np.where(x_u < lo, LOWER, np.where(x_u > hi, UPPER, FREE))
    x, active, ok = polish(H, g, lo, hi, guess)
    return BoxQPSolution(x, active, H, ok)


class ProxsuiteBoxQP:
    """ProxSuite dense box QPs, one persistent solver per slot, warm-started across calls.

    ``solve`` runs ProxSuite on every QP of the batch (``slots`` picks the persistent solver
    of each row, so that a rollout step reuses its own previous solution as the warm start),
    then polishes ProxSuite's active set to the exact solution (:func:`polish`).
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

    def solve(self, H, g, lo, hi, slots=None) -> BoxQPSolution:
        x0, ok = self.solve_raw(H, g, lo, hi, slots)
        tol = self.active_tol
        guess = np.where(x0 <= lo + tol, LOWER, np.where(x0 >= hi - tol, UPPER, FREE))
        x, active, kkt = polish(H, g, lo, hi, guess)
        return BoxQPSolution(x, active, H, ok & kkt)
