"""Small dense box-constrained QPs: one exact active-set solver, its sensitivity, ProxSuite
and the torch wrapper, shared by the UR10e's IK and the UAM's MPC.

    minimise 0.5 x^T H x + g^T x   subject to   lo <= x <= hi        (H symmetric positive definite)

* The solver (:func:`solve_one`, batched as :func:`solve_batch` and :func:`solve_box_qp`;
  compiled with numba): from an active-set guess, solve the KKT system on the free set
  exactly (Cholesky) and correct the active set until the KKT conditions hold (a free
  variable outside its box joins the active set, an active one whose multiplier has the
  wrong sign leaves it). The first ``pdas_iter`` iterations change every violated
  coordinate at once (the primal-dual active-set step, which usually finishes in one or
  two); after that one change per iteration, the most violated, which cannot cycle on a
  strictly convex QP. The IK starts each rollout step from the previous step's active set,
  the MPC's tracking cost from the clipped unconstrained minimiser.
* Its derivative is the classic active-set sensitivity, a linear solve on the free set
  (:func:`vjp_one`; :meth:`BoxQPSolution.vjp`). The IK's compiled reverse pass calls
  :func:`vjp_one` at every step; :class:`BoxQP` gives it to torch.
* :class:`ProxsuiteBoxQP`: ProxSuite (dense backend, native box constraints, one persistent
  warm-started solver per slot) solves to its tolerance, which is what the UR10e's 50 Hz
  controller runs; its active set, polished by the solver above, gives the exact solution.
* :class:`ExactBoxQP`: the exact solution without ProxSuite (LAPACK's unconstrained solve,
  the solver above where a bound is hit), what the UAM's 50 Hz MPC runs.

Exactness matters: a finite-difference check of a cost built on the solution needs the
solution to machine precision. Everything is float64 without fast-math.

(ProxSuite's ``BatchQP``/``solve_in_parallel`` was measured too: it handles boxes only as
general inequalities, was slower per QP here, and its in-place references crash the
interpreter when warm-started; we do not use it.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numba import njit
from proxsuite import proxqp

LOWER, FREE, UPPER = -1, 0, 1
SOLVERS = ("active_set", "proxsuite")
_OPT = dict(cache=True, nogil=True)


# ---------------------------------------------------------------------- compiled solver
@njit(**_OPT)
def _solve_free(H, rhs, free, out):
    """``out_F = H_FF^-1 rhs_F`` and ``out = 0`` elsewhere, by Cholesky; False if ``H_FF`` is
    not positive definite."""
    n = H.shape[0]
    idx = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        out[i] = 0.0
        if free[i]:
            idx[m] = i
            m += 1
    L = np.zeros((m, m))
    for i in range(m):
        for j in range(i + 1):
            s = H[idx[i], idx[j]]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if s <= 0.0:
                    return False
                L[i, i] = np.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    y = np.empty(m)
    for i in range(m):
        s = rhs[idx[i]]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(m - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, m):
            s -= L[k, i] * y[k]
        y[i] = s / L[i, i]
        out[idx[i]] = y[i]
    return True


@njit(**_OPT)
def solve_one(H, g, lo, hi, active, x, tol=1e-12, pdas_iter=3):
    """Exact minimiser of one QP from the active-set guess ``active`` (updated in place; the
    solution goes to ``x``). Returns True when the KKT conditions hold (to ``tol``)."""
    n = H.shape[0]
    free = np.empty(n, np.bool_)
    rhs = np.empty(n)
    xf = np.empty(n)
    for it in range(4 * n + pdas_iter + 1):
        for i in range(n):
            free[i] = active[i] == FREE
            x[i] = lo[i] if active[i] == LOWER else (hi[i] if active[i] == UPPER else 0.0)
        for i in range(n):
            s = -g[i]
            for j in range(n):
                s -= H[i, j] * x[j]
            rhs[i] = s
        if not _solve_free(H, rhs, free, xf):
            return False
        for i in range(n):
            if free[i]:
                x[i] = xf[i]
        # violations: a free variable out of its box, an active one with a wrong-sign multiplier
        worst, worst_i, worst_to = 0.0, -1, FREE
        changed = False
        last = it == 4 * n + pdas_iter
        for i in range(n):
            r = g[i]
            for j in range(n):
                r += H[i, j] * x[j]
            viol, to = 0.0, FREE
            if free[i]:
                if x[i] < lo[i] - tol:
                    viol, to = lo[i] - x[i], LOWER
                elif x[i] > hi[i] + tol:
                    viol, to = x[i] - hi[i], UPPER
            elif active[i] == LOWER and r < -tol:
                viol, to = -r, FREE
            elif active[i] == UPPER and r > tol:
                viol, to = r, FREE
            if viol > 0.0:
                if last:
                    return False
                if it < pdas_iter:
                    active[i] = to
                    changed = True
                elif viol > worst:
                    worst, worst_i, worst_to = viol, i, to
        if it >= pdas_iter and worst_i >= 0:
            active[worst_i] = worst_to
            changed = True
        if not changed:
            return True
    return False


@njit(**_OPT)
def vjp_one(H, active, x_bar, g_bar, b_bar):
    """Cotangents of ``g`` and of the active bounds from that of the solution, ``x_bar``.

    On the free set ``y = H_FF^-1 x_bar_F``: ``g_bar = -y``; an active coordinate passes
    ``x_bar - H y`` to its bound (``b_bar``; zero where the coordinate is free). The
    cotangent of ``H`` would be ``g_bar x^T``; no caller needs it as a matrix (the IK's
    reverse pass contracts it in place), so it is not formed."""
    n = H.shape[0]
    free = np.empty(n, np.bool_)
    for i in range(n):
        free[i] = active[i] == FREE
    y = np.empty(n)
    _solve_free(H, x_bar, free, y)
    for i in range(n):
        g_bar[i] = -y[i]
        if free[i]:
            b_bar[i] = 0.0
        else:
            s = x_bar[i]
            for j in range(n):
                s -= H[i, j] * y[j]
            b_bar[i] = s


@njit(**_OPT)
def solve_batch(H, g, lo, hi, active, use_guess, x, ok):
    """Exact solutions of a batch ``(B, n)``; ``active`` is the guess (when ``use_guess``;
    else it is made from the clipped unconstrained minimiser) and comes back as the
    solution's."""
    B, n = g.shape
    xu = np.empty(n)
    allfree = np.ones(n, np.bool_)
    for b in range(B):
        if not use_guess:
            rhs = -g[b]
            if _solve_free(H[b], rhs, allfree, xu):
                for i in range(n):
                    active[b, i] = LOWER if xu[i] < lo[b, i] else (UPPER if xu[i] > hi[b, i] else FREE)
            else:
                active[b, :] = FREE
        ok[b] = solve_one(H[b], g[b], lo[b], hi[b], active[b], x[b])
        for i in range(n):  # a failed polish still returns a feasible point
            x[b, i] = min(hi[b, i], max(lo[b, i], x[b, i]))


@njit(**_OPT)
def vjp_batch(H, active, x_bar, g_bar, b_bar):
    """:func:`vjp_one` over a batch ``(B, n)``."""
    for b in range(x_bar.shape[0]):
        vjp_one(H[b], active[b], x_bar[b], g_bar[b], b_bar[b])


@njit(**_OPT)
def guess_from_solution(x, lo, hi, tol, active):
    """Active-set guess from approximate solutions ``(B, n)`` (ProxSuite's): within ``tol``
    of a bound counts as at it."""
    B, n = x.shape
    for b in range(B):
        for i in range(n):
            active[b, i] = LOWER if x[b, i] <= lo[b, i] + tol else (UPPER if x[b, i] >= hi[b, i] - tol else FREE)


# ---------------------------------------------------------------------- numpy front end
def _c(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float)


@dataclass
class BoxQPSolution:
    x: np.ndarray  # (B, n)
    active: np.ndarray  # (B, n) in {LOWER, FREE, UPPER}
    H: np.ndarray  # (B, n, n)
    status_ok: np.ndarray  # (B,) the KKT conditions hold (and ProxSuite solved, where it ran)

    def vjp(self, x_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cotangents ``(g_bar (B, n), b_bar (B, n))`` of ``g`` and of each coordinate's active
        bound from the cotangent ``x_bar`` of the solution (:func:`vjp_one`)."""
        g_bar, b_bar = np.empty(self.x.shape), np.empty(self.x.shape)
        vjp_batch(self.H, self.active, _c(x_bar), g_bar, b_bar)
        return g_bar, b_bar


def solve_box_qp(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 guess: np.ndarray | None = None) -> BoxQPSolution:
    """Exact solutions of a batch: ``H (B, n, n)``, ``g, lo, hi (B, n)``, from the active-set
    ``guess (B, n)`` (e.g. the previous rollout step's) or, when None, from the clipped
    unconstrained minimiser. Where the KKT conditions do not hold (``status_ok`` false) ``x``
    is still feasible."""
    H, g, lo, hi = _c(H), _c(g), _c(lo), _c(hi)
    x = np.empty(g.shape)
    ok = np.empty(g.shape[0], dtype=bool)
    active = np.zeros(g.shape, dtype=np.int64) if guess is None else np.array(guess, dtype=np.int64)
    solve_batch(H, g, lo, hi, active, guess is not None, x, ok)
    return BoxQPSolution(x, active, H, ok)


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


class ExactBoxQP:
    """The exact solution of each QP of a batch, a function of the QP alone (no warm start):
    the unconstrained minimiser by LAPACK (``numpy.linalg.solve``), which is the solution when
    it lies in the box, else the active-set solver (:func:`solve_box_qp`) from the box that
    minimiser breaks. ``solve_raw`` has :class:`ProxsuiteBoxQP`'s signature, so a 50 Hz
    controller takes either.

    The UAM's MPC tick runs it (issue 18): its 160-variable QP rarely touches a bound, so a
    tick costs one dense solve (0.2 ms against ProxSuite's 0.4 ms warm-started, measured on
    recorded ticks: ``benchmarks/speed_profile.py``). ProxSuite stops at its tolerance (its
    solution was up to 1.5e-3 from this one on those ticks) and the last bits of its answer
    change from run to run for identical inputs and history; this one has no tolerance and
    gives the same bits for the same inputs.
    """

    def __init__(self, n: int) -> None:
        self.n = n

    def solve_raw(self, H, g, lo, hi, slots=None) -> tuple[np.ndarray, np.ndarray]:
        """Exact solutions ``(B, n)`` and a solved flag per QP (``slots`` is accepted and
        ignored: there is no state to keep per slot)."""
        B = H.shape[0]
        x = np.full((B, self.n), np.nan)
        ok = np.zeros(B, dtype=bool)
        for b in range(B):
            try:
                xu = np.linalg.solve(H[b], -np.asarray(g[b]))
            except np.linalg.LinAlgError:
                continue
            below, above = xu < lo[b], xu > hi[b]
            if not (below.any() or above.any()):
                x[b], ok[b] = xu, bool(np.all(np.isfinite(xu)))
                continue
            guess = np.where(below, LOWER, np.where(above, UPPER, FREE))[None]
            sol = solve_box_qp(H[b:b + 1], g[b:b + 1], lo[b:b + 1], hi[b:b + 1], guess)
            x[b], ok[b] = sol.x[0], bool(sol.status_ok[0])
        return x, ok


# ---------------------------------------------------------------------- torch
_PROXSUITE: dict[int, ProxsuiteBoxQP] = {}  # BoxQP's persistent solvers, one set per size


class BoxQP(torch.autograd.Function):
    """``x* = argmin 0.5 x^T H x + g^T x, lo <= x <= hi`` for a batch ``g [B, n]`` with fixed
    numpy ``H (n, n)`` and bounds ``lo, hi (n,)`` (or batched ``(B, n, n)``, ``(B, n)``);
    differentiable in ``g``. ``solver``: ``active_set`` (:func:`solve_box_qp` from the clipped
    unconstrained minimiser) or ``proxsuite`` (:meth:`ProxsuiteBoxQP.solve`, warm-started from
    the last call of the same size); both give the same exact solution."""

    @staticmethod
    def forward(ctx, g, H, lo, hi, solver="active_set"):
        g_np = g.detach().cpu().double().numpy()
        B, n = g_np.shape
        H = np.broadcast_to(H, (B, n, n))
        lo, hi = np.broadcast_to(lo, (B, n)), np.broadcast_to(hi, (B, n))
        if solver == "proxsuite":
            sol = _PROXSUITE.setdefault(n, ProxsuiteBoxQP(n)).solve(_c(H), g_np, _c(lo), _c(hi))
        elif solver == "active_set":
            sol = solve_box_qp(H, g_np, lo, hi)
        else:
            raise ValueError(f"solver {solver!r} is not one of {SOLVERS}")
        ctx.sol = sol
        return torch.from_numpy(sol.x).to(g)

    @staticmethod
    def backward(ctx, x_bar):
        g_bar, _ = ctx.sol.vjp(x_bar.detach().cpu().double().numpy())
        return torch.from_numpy(g_bar).to(x_bar), None, None, None, None
