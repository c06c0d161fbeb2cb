"""The box-QP solver shared by the IK and the MPC (embodiments/box_qp.py): exact solutions
(KKT conditions, ProxSuite), warm starts, the sensitivity, and the torch wrapper."""

import numpy as np
import pytest
import torch

from umiable_bench.embodiments import box_qp, proxsuite_qp
from umiable_bench.embodiments.box_qp import FREE, LOWER, UPPER

from oracles.uam_cost import BoxQP


def _problems(seed, B, n, scale=2.0):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(B, n, n))
    H = A @ A.transpose(0, 2, 1) + 0.05 * np.eye(n)
    g = rng.normal(size=(B, n)) * scale
    lo, hi = -rng.uniform(0.05, 0.5, (B, n)), rng.uniform(0.05, 0.5, (B, n))
    return H, g, lo, hi


def _assert_kkt(H, g, lo, hi, sol, tol=1e-9):
    x, act = sol.x, sol.active
    r = np.einsum("bij,bj->bi", H, x) + g  # the bound multipliers: lower minus upper
    assert np.all(x >= lo - 1e-15) and np.all(x <= hi + 1e-15)
    np.testing.assert_array_equal(x[act == LOWER], lo[act == LOWER])
    np.testing.assert_array_equal(x[act == UPPER], hi[act == UPPER])
    assert np.all(np.abs(r[act == FREE]) < tol)
    assert np.all(r[act == LOWER] > -tol) and np.all(r[act == UPPER] < tol)


@pytest.mark.parametrize("n", [6, 40])
def test_solution_satisfies_the_kkt_conditions(n):
    H, g, lo, hi = _problems(n, 64, n)
    sol = box_qp.solve_box_qp(H, g, lo, hi)
    assert sol.status_ok.all()
    assert (sol.active != FREE).any() and (sol.active == FREE).any()  # both kinds occur
    _assert_kkt(H, g, lo, hi, sol)


def test_exact_solution_against_proxsuite():
    H, g, lo, hi = _problems(2, 64, 6)
    exact = box_qp.solve_box_qp(H, g, lo, hi)
    prox = proxsuite_qp.ProxsuiteBoxQP(6)
    raw, ok = prox.solve_raw(H, g, lo, hi)
    assert ok.all() and exact.status_ok.all()
    obj = lambda x: 0.5 * np.einsum("bi,bij,bj->b", x, H, x) + np.einsum("bi,bi->b", g, x)  # noqa: E731
    # ProxSuite to its tolerance (eps_abs bounds its residuals, not the distance to the
    # minimiser: on a few degenerate QPs it stops 1e-5 short, and where depends on its SIMD
    # reductions, so on the CPU), never better than the exact one; a wrong solution is off by O(1)
    gap = obj(np.clip(raw, lo, hi)) - obj(exact.x)
    assert np.all(gap >= -1e-12) and np.all(gap <= 1e-3 * np.abs(obj(exact.x)))
    assert np.median(np.abs(raw - exact.x)) < 1e-8
    polished = prox.solve(H, g, lo, hi)  # ProxSuite's active set, polished: exact
    assert polished.status_ok.all()
    np.testing.assert_allclose(polished.x, exact.x, atol=1e-12)
    np.testing.assert_array_equal(polished.active, exact.active)


def test_any_guess_reaches_the_same_solution():
    H, g, lo, hi = _problems(3, 32, 8)
    exact = box_qp.solve_box_qp(H, g, lo, hi)
    rng = np.random.default_rng(0)
    for _ in range(5):
        guess = rng.integers(-1, 2, size=g.shape)
        kept = guess.copy()
        sol = box_qp.solve_box_qp(H, g, lo, hi, guess)
        assert sol.status_ok.all()
        np.testing.assert_allclose(sol.x, exact.x, atol=1e-12)
        np.testing.assert_array_equal(sol.active, exact.active)
        np.testing.assert_array_equal(guess, kept)  # the caller's guess is not modified
    sol = box_qp.solve_box_qp(H, g, lo, hi, exact.active)  # the right guess: nothing to change
    np.testing.assert_array_equal(sol.x, exact.x)


def test_a_non_convex_qp_is_reported_and_the_point_stays_feasible():
    H, g, lo, hi = _problems(4, 2, 4)
    H[1] = -H[1]
    sol = box_qp.solve_box_qp(H, g, lo, hi)
    assert sol.status_ok[0] and not sol.status_ok[1]
    assert np.all(sol.x >= lo) and np.all(sol.x <= hi)


@pytest.mark.parametrize("n", [6, 40])
def test_the_kept_factors_give_the_sensitivity_bit_for_bit(n):
    """``solve_box_qp`` keeps the solver's factor of the solution's free set for ``vjp``: the
    same cotangents, bit for bit, as factoring again (``vjp_batch``); a row the solver could
    not solve (not convex here) factors anew."""
    H, g, lo, hi = _problems(10 + n, 8, n)
    H[3] = -H[3]
    sol = box_qp.solve_box_qp(H, g, lo, hi)
    assert sol.factors is not None and sol.factors[2][3] < 0 and sol.status_ok.sum() == 7
    x_bar = np.random.default_rng(n).normal(size=g.shape)
    kept = sol.vjp(x_bar)
    again = np.empty(g.shape), np.empty(g.shape)
    box_qp.vjp_batch(sol.H, sol.active, x_bar, *again)
    for a, b in zip(kept, again):
        np.testing.assert_array_equal(a, b)
    # and without kept factors (a solution made elsewhere) the same
    plain = box_qp.BoxQPSolution(sol.x, sol.active, sol.H, sol.status_ok).vjp(x_bar)
    for a, b in zip(kept, plain):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("B", [1, 5])
def test_a_shared_factor_gives_the_same_solutions_bit_for_bit(B):
    """``factor``: the Cholesky factor of the one Hessian a batch shares, kept by the caller
    (the UAM's guidance solves 16 QPs on each state's Hessian) and used for the unconstrained
    guess and wherever every variable is free: the same solutions, active sets and
    sensitivities, bit for bit, with loose boxes (all free) and tight ones (some held)."""
    rng = np.random.default_rng(B)
    n = 30
    A = rng.normal(size=(n, n))
    H0 = A @ A.T + 0.05 * np.eye(n)
    L = box_qp.cholesky_factor(H0)
    assert L is not None and L.shape == (n * n,)
    for width in (100.0, 0.3):
        g = rng.normal(size=(B, n)) * 2.0
        lo, hi = np.full((B, n), -width), np.full((B, n), width)
        H = np.broadcast_to(H0, (B, n, n))
        plain, shared = box_qp.solve_box_qp(H, g, lo, hi), box_qp.solve_box_qp(H, g, lo, hi, factor=L)
        assert shared.status_ok.all()
        assert (width > 1) == (shared.active == FREE).all()
        np.testing.assert_array_equal(shared.x, plain.x)
        np.testing.assert_array_equal(shared.active, plain.active)
        x_bar = rng.normal(size=(B, n))
        for a, b in zip(shared.vjp(x_bar), plain.vjp(x_bar)):
            np.testing.assert_array_equal(a, b)
    assert box_qp.cholesky_factor(-H0) is None  # not positive definite: no factor
    with pytest.raises(ValueError, match="one Hessian shared by the batch"):
        box_qp.solve_box_qp(np.stack([H0, H0]), g[:1].repeat(2, 0), lo[:1].repeat(2, 0), hi[:1].repeat(2, 0),
                            factor=L)
    with pytest.raises(ValueError, match="factor must be cholesky_factor"):
        box_qp.solve_box_qp(H0[None], g[:1], lo[:1], hi[:1], factor=L[:-1])


def test_sensitivity_against_finite_differences():
    """``vjp`` gives the cotangents of g and of the active bounds: the central differences of
    ``c . x*`` in g, lo and hi (where the active set does not change)."""
    H, g, lo, hi = _problems(5, 16, 6)
    sol = box_qp.solve_box_qp(H, g, lo, hi)
    c = np.random.default_rng(1).normal(size=g.shape)
    g_bar, b_bar = sol.vjp(c)
    h = 1e-6
    checked = {"g": 0, "bound": 0}
    for b in range(16):
        for i in range(6):
            for what in ("g", "lo", "hi"):
                if what != "g" and sol.active[b, i] != (LOWER if what == "lo" else UPPER):
                    continue
                ups = []
                for sign in (1, -1):
                    arr = {"g": g, "lo": lo, "hi": hi}
                    p = {k: v.copy() for k, v in arr.items()}
                    p[what][b, i] += sign * h
                    s = box_qp.solve_box_qp(H, p["g"], p["lo"], p["hi"])
                    ups.append(s)
                if not all(np.array_equal(s.active, sol.active) for s in ups):
                    continue  # a kink: the one-sided derivatives differ
                fd = (c[b] @ ups[0].x[b] - c[b] @ ups[1].x[b]) / (2 * h)
                want = g_bar[b, i] if what == "g" else b_bar[b, i]
                assert abs(fd - want) < 1e-6 * max(1.0, abs(fd)), (b, i, what, fd, want)
                checked["g" if what == "g" else "bound"] += 1
    assert checked["g"] > 80 and checked["bound"] > 10, checked
    np.testing.assert_allclose(b_bar[sol.active == FREE], 0.0, rtol=0, atol=1e-300)  # a free bound has none


@pytest.mark.parametrize("solver", box_qp.SOLVERS)
def test_torch_wrapper_is_differentiable_in_g(solver):
    H, _, lo, hi = _problems(6, 1, 5)
    H, lo, hi = H[0], lo[0], hi[0]  # one problem, a batch of linear terms
    g = torch.tensor(np.random.default_rng(2).normal(size=(4, 5)) * 2, requires_grad=True)
    x = BoxQP.apply(g, H, lo, hi, solver)
    ref = box_qp.solve_box_qp(np.broadcast_to(H, (4, 5, 5)), g.detach().numpy(), np.broadcast_to(lo, (4, 5)),
                              np.broadcast_to(hi, (4, 5)))
    np.testing.assert_allclose(x.detach().numpy(), ref.x, atol=1e-12)
    assert (ref.active != FREE).any()
    assert torch.autograd.gradcheck(lambda v: BoxQP.apply(v, H, lo, hi, solver), (g,), eps=1e-6, atol=1e-7)


def test_torch_wrapper_rejects_an_unknown_solver():
    H, g, lo, hi = _problems(7, 1, 3)
    with pytest.raises(ValueError, match="solver 'lapack' is not one of"):
        BoxQP.apply(torch.tensor(g), H[0], lo[0], hi[0], "lapack")


def test_proxsuite_active_set_reading():
    prox = proxsuite_qp.ProxsuiteBoxQP(4, active_tol=1e-7)
    lo, hi = np.full((1, 4), -1.0), np.full((1, 4), 1.0)
    raw = np.array([[-1.0 + 5e-8, 0.3, 1.0 - 5e-8, np.nan]])
    np.testing.assert_array_equal(prox.active_set(raw, lo, hi), [[LOWER, FREE, UPPER, FREE]])


@pytest.mark.parametrize("scale", [0.01, 2.0])  # 0.01: every minimiser inside its box
def test_exact_box_qp_is_the_active_set_solution_and_a_function_of_the_qp(scale):
    H, g, lo, hi = _problems(8, 48, 12, scale)
    qp = box_qp.ExactBoxQP(12)
    x, ok = qp.solve_raw(H, g, lo, hi)
    exact = box_qp.solve_box_qp(H, g, lo, hi)
    assert ok.all()
    np.testing.assert_allclose(x, exact.x, atol=1e-12)
    active = np.where(x <= lo, LOWER, np.where(x >= hi, UPPER, FREE))
    np.testing.assert_array_equal(active, exact.active)
    _assert_kkt(H, g, lo, hi, box_qp.BoxQPSolution(x, active, H, ok))
    assert ((active != FREE).any(axis=1).mean() > 0.5) == (scale > 1)  # both branches are taken
    # the final solve is on the final free set: the same QP gives the same bits from any
    # slot's previous active set (here another QP's), alone or in a batch
    order = np.random.default_rng(0).permutation(48)
    x2, _ = qp.solve_raw(H[order], g[order], lo[order], hi[order])
    np.testing.assert_array_equal(x2, x[order])
    x3, _ = box_qp.ExactBoxQP(12).solve_raw(H[5:6], g[5:6], lo[5:6], hi[5:6], slots=[3])
    np.testing.assert_array_equal(x3[0], x[5])


def test_exact_box_qp_flags_a_qp_it_cannot_solve():
    H, g, lo, hi = _problems(9, 3, 4)
    H[0] = 0.0  # singular
    g[1, 2] = np.nan
    x, ok = box_qp.ExactBoxQP(4).solve_raw(H, g, lo, hi)
    np.testing.assert_array_equal(ok, [False, False, True])
    assert np.all(np.isfinite(x[2]))


def test_numpy_s_openblas_is_set_to_one_thread():
    """The exact tick's LAPACK solves run on one BLAS thread (two processes with two threads
    each on two cores made them 200x slower), numpy's and scipy's alike."""
    from threadpoolctl import threadpool_info

    assert box_qp.single_thread_blas()
    box_qp.ExactBoxQP(3)  # calls it again: once per process, the answer kept
    assert box_qp._BLAS_PINNED == [True]
    blas = [i for i in threadpool_info() if i["user_api"] == "blas"]
    assert blas and all(i["num_threads"] == 1 for i in blas), blas
