"""Small dense box-constrained QPs: one exact active-set solver and its sensitivity, shared by
the UR10e's IK and the UAM's MPC (ProxSuite, the library's solver, is the user's choice:
``proxsuite_qp.py``).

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
  :func:`vjp_one` at every step.
* :class:`ExactBoxQP`: the same solver for a persistent controller's QPs, each slot starting
  from its last active set (the UAM's ``tick_qp="exact"`` and the stage-wise tick's fallback).

Exactness matters: a finite-difference check of a cost built on the solution needs the
solution to machine precision. Everything is float64 without fast-math.

"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

LOWER, FREE, UPPER = -1, 0, 1
SOLVERS = ("active_set", "proxsuite")


def check_solver(solver: str, what: str = "solver") -> str:
    """``solver`` if it names one of :data:`SOLVERS`, else a ValueError naming it."""
    if solver not in SOLVERS:
        raise ValueError(f"{what} must be one of {SOLVERS}, got {solver!r}")
    return solver
_OPT = dict(cache=True, nogil=True)


# ---------------------------------------------------------------------- compiled solver
@njit(**_OPT)
def _cholesky(H, free, idx, L):
    """The free set's indices into ``idx`` and the Cholesky factor of ``H_FF`` into ``L`` (flat,
    at least ``n * n``; row ``i`` of the ``m x m`` factor at ``L[i * m:]``): returns ``m``, or -1
    if ``H_FF`` is not positive definite."""
    n = H.shape[0]
    m = 0
    for i in range(n):
        if free[i]:
            idx[m] = i
            m += 1
    for i in range(m):
        for j in range(i + 1):
            s = H[idx[i], idx[j]]
            for k in range(j):
                s -= L[i * m + k] * L[j * m + k]
            if i == j:
                if s <= 0.0:
                    return -1
                L[i * m + i] = np.sqrt(s)
            else:
                L[i * m + j] = s / L[j * m + j]
    return m


@njit(**_OPT)
def _solve_factored(L, idx, m, rhs, out):
    """``out_F = H_FF^-1 rhs_F`` from :func:`_cholesky`'s factor, ``out = 0`` elsewhere."""
    for i in range(out.shape[0]):
        out[i] = 0.0
    y = np.empty(m)
    for i in range(m):
        s = rhs[idx[i]]
        for k in range(i):
            s -= L[i * m + k] * y[k]
        y[i] = s / L[i * m + i]
    for i in range(m - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, m):
            s -= L[k * m + i] * y[k]
        y[i] = s / L[i * m + i]
        out[idx[i]] = y[i]


@njit(**_OPT)
def _solve_free(H, rhs, free, out):
    """``out_F = H_FF^-1 rhs_F`` and ``out = 0`` elsewhere, by Cholesky; False if ``H_FF`` is
    not positive definite."""
    n = H.shape[0]
    idx = np.empty(n, np.int64)
    L = np.empty(n * n)
    m = _cholesky(H, free, idx, L)
    if m < 0:
        for i in range(n):
            out[i] = 0.0
        return False
    _solve_factored(L, idx, m, rhs, out)
    return True


@njit(**_OPT)
def solve_one(H, g, lo, hi, active, x, tol=1e-12, pdas_iter=3):
    """Exact minimiser of one QP from the active-set guess ``active`` (updated in place; the
    solution goes to ``x``). Returns True when the KKT conditions hold (to ``tol``)."""
    n = H.shape[0]
    return _solve_kept(H, g, lo, hi, active, x, np.empty(n * n), np.empty(n, np.int64), tol, pdas_iter,
                       _NO_FACTOR) >= 0


_NO_FACTOR = np.empty(0)


@njit(**_OPT)
def _solve_kept(H, g, lo, hi, active, x, L, idx, tol, pdas_iter, L_full):
    """:func:`solve_one`, leaving the factor of the solution's free set in ``L, idx``: returns
    its size ``m`` when the KKT conditions hold, else -1 (``L`` then is of no use). ``L_full``
    (empty: none) is :func:`cholesky_factor` of ``H``, used where every variable is free: the
    factor :func:`_cholesky` would compute there, so the same bits."""
    n = H.shape[0]
    free = np.empty(n, np.bool_)
    rhs = np.empty(n)
    xf = np.empty(n)
    for it in range(4 * n + pdas_iter + 1):
        n_free = 0
        for i in range(n):
            free[i] = active[i] == FREE
            n_free += free[i]
            x[i] = lo[i] if active[i] == LOWER else (hi[i] if active[i] == UPPER else 0.0)
        for i in range(n):
            s = -g[i]
            for j in range(n):
                s -= H[i, j] * x[j]
            rhs[i] = s
        if n_free == n and L_full.shape[0] > 0:
            m = n
            for i in range(n):
                idx[i] = i
            L[:n * n] = L_full[:n * n]
        else:
            m = _cholesky(H, free, idx, L)
        if m < 0:
            return -1
        _solve_factored(L, idx, m, rhs, xf)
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
                    return -1
                if it < pdas_iter:
                    active[i] = to
                    changed = True
                elif viol > worst:
                    worst, worst_i, worst_to = viol, i, to
        if it >= pdas_iter and worst_i >= 0:
            active[worst_i] = worst_to
            changed = True
        if not changed:
            return m
    return -1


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
    _vjp_bounds(H, free, x_bar, y, g_bar, b_bar)


@njit(**_OPT)
def _vjp_bounds(H, free, x_bar, y, g_bar, b_bar):
    n = H.shape[0]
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
    xu, allfree = np.empty(n), np.ones(n, np.bool_)
    for b in range(B):
        if not use_guess:
            _clipped_guess(H[b], g[b], lo[b], hi[b], active[b], xu, allfree)
        ok[b] = solve_one(H[b], g[b], lo[b], hi[b], active[b], x[b])
        _clip(x[b], lo[b], hi[b])


@njit(**_OPT)
def solve_batch_kept(H, g, lo, hi, active, use_guess, x, ok, L, idx, m, L_full):
    """:func:`solve_batch`, keeping each row's factor of its solution's free set (``L (B, n * n)``,
    ``idx (B, n)``, ``m (B,)``, -1 where it failed) for :func:`vjp_batch_kept`. ``L_full``
    (empty: none) is :func:`cholesky_factor` of the Hessian every row shares, used for the
    unconstrained minimiser and wherever every variable is free (the same bits)."""
    B, n = g.shape
    xu, allfree = np.empty(n), np.ones(n, np.bool_)
    all_idx = np.arange(n)
    for b in range(B):
        if not use_guess:
            if L_full.shape[0] > 0:  # _clipped_guess on the shared factor
                _solve_factored(L_full, all_idx, n, -g[b], xu)
                for i in range(n):
                    active[b, i] = LOWER if xu[i] < lo[b, i] else (UPPER if xu[i] > hi[b, i] else FREE)
            else:
                _clipped_guess(H[b], g[b], lo[b], hi[b], active[b], xu, allfree)
        m[b] = _solve_kept(H[b], g[b], lo[b], hi[b], active[b], x[b], L[b], idx[b], 1e-12, 3, L_full)
        ok[b] = m[b] >= 0
        _clip(x[b], lo[b], hi[b])


@njit(**_OPT)
def _cholesky_full(H, L):
    n = H.shape[0]
    return _cholesky(H, np.ones(n, np.bool_), np.empty(n, np.int64), L) == n


def cholesky_factor(H: np.ndarray) -> np.ndarray | None:
    """The Cholesky factor of a whole Hessian ``H (n, n)`` as the solver keeps it (flat), for
    :func:`solve_box_qp`'s ``factor``; None if ``H`` is not positive definite."""
    H = _c(H)
    L = np.empty(H.shape[0] ** 2)
    return L if _cholesky_full(H, L) else None


@njit(**_OPT)
def _clipped_guess(H, g, lo, hi, active, xu, allfree):
    """The active set of the clipped unconstrained minimiser (all free if ``H`` is not
    positive definite)."""
    n = g.shape[0]
    if _solve_free(H, -g, allfree, xu):
        for i in range(n):
            active[i] = LOWER if xu[i] < lo[i] else (UPPER if xu[i] > hi[i] else FREE)
    else:
        active[:] = FREE


@njit(**_OPT)
def _clip(x, lo, hi):
    for i in range(x.shape[0]):  # a failed polish still returns a feasible point
        x[i] = min(hi[i], max(lo[i], x[i]))


@njit(**_OPT)
def vjp_batch(H, active, x_bar, g_bar, b_bar):
    """:func:`vjp_one` over a batch ``(B, n)``."""
    for b in range(x_bar.shape[0]):
        vjp_one(H[b], active[b], x_bar[b], g_bar[b], b_bar[b])


@njit(**_OPT)
def vjp_batch_kept(H, active, L, idx, m, x_bar, g_bar, b_bar):
    """:func:`vjp_batch` with the factors :func:`solve_batch_kept` kept (the same ones
    :func:`vjp_one` would compute again, so the same bits); a row without one (``m < 0``)
    factors anew."""
    n = H.shape[1]
    free = np.empty(n, np.bool_)
    y = np.empty(n)
    for b in range(x_bar.shape[0]):
        if m[b] < 0:
            vjp_one(H[b], active[b], x_bar[b], g_bar[b], b_bar[b])
            continue
        for i in range(n):
            free[i] = active[b, i] == FREE
        _solve_factored(L[b], idx[b], m[b], x_bar[b], y)
        _vjp_bounds(H[b], free, x_bar[b], y, g_bar[b], b_bar[b])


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
    # the solver's factors of the solution's free sets (solve_batch_kept), when it kept them
    factors: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def vjp(self, x_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cotangents ``(g_bar (B, n), b_bar (B, n))`` of ``g`` and of each coordinate's active
        bound from the cotangent ``x_bar`` of the solution (:func:`vjp_one`, on the solver's
        own factors where it kept them)."""
        g_bar, b_bar = np.empty(self.x.shape), np.empty(self.x.shape)
        if self.factors is not None:
            vjp_batch_kept(self.H, self.active, *self.factors, _c(x_bar), g_bar, b_bar)
        else:
            vjp_batch(self.H, self.active, _c(x_bar), g_bar, b_bar)
        return g_bar, b_bar


def solve_box_qp(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 guess: np.ndarray | None = None, factor: np.ndarray | None = None) -> BoxQPSolution:
    """Exact solutions of a batch: ``H (B, n, n)``, ``g, lo, hi (B, n)``, from the active-set
    ``guess (B, n)`` (e.g. the previous rollout step's) or, when None, from the clipped
    unconstrained minimiser. Where the KKT conditions do not hold (``status_ok`` false) ``x``
    is still feasible. ``factor``: :func:`cholesky_factor` of the one Hessian all rows share
    (``H`` of batch 1, or one matrix broadcast to the batch), kept by a caller that solves
    many QPs on it (the guidance's 16 denoising steps on one state's cost): the same
    solutions, bit for bit, without factoring ``H`` again where every variable is free."""
    if factor is not None:
        if not (H.shape[0] == 1 or H.strides[0] == 0):
            raise ValueError("factor is for one Hessian shared by the batch: H must have batch 1 or be "
                             f"broadcast (strides[0] == 0), got shape {H.shape} strides {H.strides}")
        if factor.shape != (H.shape[-1] ** 2,):
            raise ValueError(f"factor must be cholesky_factor(H[0]), shape ({H.shape[-1] ** 2},), "
                             f"got {factor.shape}")
    H, g, lo, hi = _c(H), _c(g), _c(lo), _c(hi)
    x = np.empty(g.shape)
    ok = np.empty(g.shape[0], dtype=bool)
    active = np.zeros(g.shape, dtype=np.int64) if guess is None else np.array(guess, dtype=np.int64)
    B, n = g.shape
    factors = (np.empty((B, n * n)), np.empty((B, n), np.int64), np.empty(B, np.int64))
    solve_batch_kept(H, g, lo, hi, active, guess is not None, x, ok, *factors,
                     _NO_FACTOR if factor is None else factor)
    return BoxQPSolution(x, active, H, ok, factors)


_BLAS_PINNED: list[bool] = []


def single_thread_blas() -> bool:
    """Set every BLAS loaded in this process (numpy's OpenBLAS, scipy's) to one thread, once
    per process, by threadpoolctl; True where one was found. A 160-variable solve gains
    nothing from threads, and two processes with two OpenBLAS threads each on two cores made
    the MPC's solve 200x slower (95 ms against 0.48 ms a tick: the threads spin waiting on each
    other). ``$OPENBLAS_NUM_THREADS`` does the same only if set before numpy is imported."""
    if _BLAS_PINNED:
        return _BLAS_PINNED[0]
    try:  # scipy's own OpenBLAS (numba's np.dot, the UAM tick's Riccati solve) must be loaded to be found
        import scipy.linalg.cython_blas  # noqa: F401
    except ImportError:
        pass
    from threadpoolctl import threadpool_info, threadpool_limits

    threadpool_limits(limits=1, user_api="blas")  # kept: not used as a context
    found = [i for i in threadpool_info() if i.get("user_api") == "blas"]
    _BLAS_PINNED.append(bool(found) and all(i.get("num_threads") == 1 for i in found))
    return _BLAS_PINNED[0]


class ExactBoxQP:
    """Exact solutions of box QPs for a 50 Hz controller, one slot per persistent problem,
    with ``proxsuite_qp.ProxsuiteBoxQP``'s ``solve_raw`` signature (the UAM's tick, where
    ``tick_qp="exact"``, and the stage-wise tick's fallback).

    Each solve is :func:`solve_box_qp`'s, from the slot's previous active set: the MPC's active
    set moves little from tick to tick, so one or two free-set solves finish it; without one
    (the first call, or a failed solve) from the clipped unconstrained minimiser.

    Why not ProxSuite at the tick: ProxSuite stops at its tolerance (1.5e-3 from the minimiser
    on recorded ticks at ``eps_abs`` 1e-6) and the last bits of its answer change from run to
    run for identical inputs and history (7e-12 to 2e-7 measured), which a long episode can
    turn into another outcome. This solution meets the KKT conditions to rounding and is the
    same bits for the same inputs and history; the final solve is on the final free set, so
    any path to the same active set gives the same bits.
    """

    def __init__(self, n: int) -> None:
        single_thread_blas()  # (the stage-wise tick's BLAS products run beside it)
        self.n = n
        self._active: dict[int, np.ndarray] = {}

    def solve_raw(self, H, g, lo, hi, slots=None) -> tuple[np.ndarray, np.ndarray]:
        """Exact solutions ``(B, n)`` and a solved flag per QP (NaN where not solved);
        ``slots`` picks the previous active set each row starts from (row ``b``'s own by
        default)."""
        B = H.shape[0]
        slots = range(B) if slots is None else slots
        x = np.full((B, self.n), np.nan)
        ok = np.zeros(B, dtype=bool)
        for b, slot in enumerate(slots):
            slot = int(slot)
            guess = self._active.pop(slot, None)
            if not (np.isfinite(g[b]).all() and np.isfinite(H[b]).all()):
                continue  # (a NaN passes every comparison the KKT check makes)
            sol = solve_box_qp(_c(H[b:b + 1]), _c(np.asarray(g[b])[None]), _c(lo[b:b + 1]), _c(hi[b:b + 1]),
                               None if guess is None else guess[None])
            if sol.status_ok[0] and np.all(np.isfinite(sol.x[0])):
                x[b], ok[b] = sol.x[0], True
                self._active[slot] = sol.active[0]
        return x, ok
