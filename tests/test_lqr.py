"""The stage-wise (Riccati) box-bounded LQ solver of the UAM's tick (``lqr_kernels.box_lqr``)
against the condensed QP it stands for, solved by the dense exact solver (``box_qp``)."""
import numpy as np
import pytest

from umiable_bench.embodiments import box_qp
from umiable_bench.embodiments.uam import lqr_kernels as lqr

NX, NU, NR, N = 8, 3, 7, 6


def _problem(seed, bound):
    """A random LQ problem (a lightly unstable A, a drift c) and the condensed QP it is:
    ``H, g`` over the stacked inputs ``u (N * nu)``, from building the prediction by hand."""
    rng = np.random.default_rng(seed)
    A = np.eye(NX) + 0.1 * rng.standard_normal((NX, NX))
    B = 0.3 * rng.standard_normal((NX, NU))
    c = 0.2 * rng.standard_normal(NX)
    C = rng.standard_normal((NR, NX))
    w = rng.uniform(0.1, 10.0, NR)
    D = rng.uniform(1e-3, 1e-1, NU)
    rho = rng.standard_normal((N + 1, NR))  # row k: knot k's residual at x = 0 (row 0 unused)
    # condensed: x_k = sum_(i<k) A^(k-1-i) B u_i + s_k, residual C x_k + rho_k
    Sx = np.zeros((N + 1, NX, N * NU))
    s = np.zeros((N + 1, NX))
    for k in range(1, N + 1):
        Sx[k] = A @ Sx[k - 1]
        Sx[k][:, (k - 1) * NU:k * NU] += B
        s[k] = A @ s[k - 1] + c
    H = np.diag(np.tile(D, N))
    g = np.zeros(N * NU)
    for k in range(1, N + 1):
        M = C @ Sx[k]
        H += M.T @ (w[:, None] * M)
        g += M.T @ (w * (C @ s[k] + rho[k]))
    H = 0.5 * (H + H.T)
    lo = np.full((N, NU), -bound) + 0.1 * rng.standard_normal((N, NU))
    hi = lo + 2 * bound
    Q = C.T @ (w[:, None] * C)
    q = rho @ (w[:, None] * C)
    return (A, B, c, Q, q, D, lo, hi), (H, g, lo.reshape(-1), hi.reshape(-1))


def _dense(H, g, lo, hi):
    sol = box_qp.solve_box_qp(H[None], g[None], lo[None], hi[None])
    assert sol.status_ok[0]
    return sol.x[0], sol.active[0]


@pytest.mark.parametrize("bound", [1e3, 1.0, 0.3, 0.05])
@pytest.mark.parametrize("seed", range(4))
def test_the_stage_wise_solve_is_the_condensed_qp_s_minimiser(seed, bound):
    """From no active bound: the same active set as the dense exact solver's and its solution
    to rounding (measured 1e-14 relative; bound 1e-9), so the KKT conditions of the condensed
    QP hold. The loose box is the unconstrained minimiser, the tight ones hold most inputs."""
    lq, (H, g, lo, hi) = _problem(seed, bound)
    x, active = _dense(H, g, lo, hi)
    got = np.zeros((N, NU), np.int64)
    u = np.empty((N, NU))
    assert lqr.box_lqr(*lq, got, u) == lqr.OK
    np.testing.assert_array_equal(got.reshape(-1), active)
    scale = max(np.abs(x).max(), 1.0)
    assert np.abs(u.reshape(-1) - x).max() < 1e-9 * scale
    r = H @ u.reshape(-1) + g  # the condensed gradient: zero where free, the right sign where held
    tol = 1e-8 * np.abs(g).max()
    assert np.all(np.abs(r[active == box_qp.FREE]) < tol)
    assert np.all(r[active == box_qp.LOWER] > -tol) and np.all(r[active == box_qp.UPPER] < tol)
    if bound == 1e3:
        assert not active.any()


def test_any_path_to_the_active_set_gives_the_same_bits():
    """The last pass is on the final active set alone: from no bound, from the answer's own
    set, from a wrong guess, and twice from the same one, the same bits."""
    lq, _ = _problem(7, 0.3)
    runs = []
    final = None
    for guess in ("free", "answer", "wrong", "answer"):
        if guess == "free":
            act = np.zeros((N, NU), np.int64)
        elif guess == "answer":
            act = final.copy()
        else:
            act = np.where(final == box_qp.FREE, box_qp.UPPER, box_qp.FREE).astype(np.int64)
        u = np.empty((N, NU))
        assert lqr.box_lqr(*lq, act, u) == lqr.OK
        final = act.copy() if final is None else final
        np.testing.assert_array_equal(act, final)
        runs.append(u.copy())
    assert final.any()
    for u in runs[1:]:
        np.testing.assert_array_equal(u, runs[0])


def test_a_stage_that_is_not_positive_definite_or_finite_is_reported():
    (A, B, c, Q, q, D, lo, hi), _ = _problem(1, 1.0)
    u = np.empty((N, NU))
    assert lqr.box_lqr(A, B, c, Q, q, -np.ones(NU) * 1e3, lo, hi, np.zeros((N, NU), np.int64), u) == lqr.NOT_POSITIVE
    A_nan = A.copy()
    A_nan[0, 0] = np.nan
    assert lqr.box_lqr(A_nan, B, c, Q, q, D, lo, hi, np.zeros((N, NU), np.int64), u) == lqr.NOT_POSITIVE
    c_nan = c.copy()
    c_nan[1] = np.nan
    assert lqr.box_lqr(A, B, c_nan, Q, q, D, lo, hi, np.zeros((N, NU), np.int64), u) == lqr.NOT_POSITIVE
