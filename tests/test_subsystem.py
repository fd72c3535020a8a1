"""Tests of lpvds.subsystem: the Gram factor identity, features, the Lyapunov initialisation, and
the subsystem SDPs checked with numpy eigenvalues (never the solver's word)."""

from __future__ import annotations

import numpy as np
import pytest

from lpvds.composition import BudgetProjection, small_gain_budgets
from lpvds.layout import groups, per_joint
from lpvds.learner import subsystem_slices
from lpvds.preprocessing import training_set
from lpvds.mixture import Mixture
from lpvds.subsystem import (SolverSettings, SubsystemSolver, dissipativity_lmi,
                             features, gram_factor, lmi_max_eig, lyapunov_init, split_theta)

SETTINGS = SolverSettings(n_components=2)


def _lmi_max(sol, xi: float) -> float:
    p = sol.D.shape[0] - sol.P.shape[0]
    return max(float(np.linalg.eigvalsh(dissipativity_lmi(sol.A[k], sol.B[k], sol.P, sol.D, xi, p)).max())
               for k in range(len(sol.A)))


def _assert_lmis(sol, settings=SETTINGS):
    """Every L_k ≺ −eps I up to solver tolerance, by numpy eigenvalues."""
    assert _lmi_max(sol, settings.xi) <= -settings.eps * (1 - 1e-6)


def _assert_below(D, cap):
    assert np.linalg.eigvalsh((cap - D + (cap - D).T) / 2).min() >= -1e-7


# -- pure functions -----------------------------------------------------------------------------


@pytest.mark.parametrize("K, n, p, ridge", [(1, 1, 0, 0.0), (2, 1, 2, 1e-7), (3, 2, 3, 1e-2), (4, 3, 0, 1e-4)])
def test_gram_factor_identity(K, n, p, ridge):
    rng = np.random.default_rng(K * 10 + n)
    M = 200
    x, w, y = rng.standard_normal((M, n)), rng.standard_normal((M, p)), rng.standard_normal((M, n))
    U = np.array([np.eye(n) * (1 + k) for k in range(K)])
    mixture = Mixture(np.full(K, 1 / K), rng.standard_normal((K, n)), U)
    phi = features(mixture.gamma(x), x, w)
    R, C, c0 = gram_factor(mixture, x, w, y, ridge, chunk=37)  # Φ in chunks that do not divide M
    assert R.shape == (K * (n + p),) * 2 and C.shape == (K * (n + p), n)
    np.testing.assert_allclose(R, np.tril(R))  # a Cholesky factor
    for _ in range(5):
        theta = rng.standard_normal((K * (n + p), n))
        lhs = np.sum((R.T @ theta - C) ** 2) + c0
        rhs = np.sum((y - phi @ theta) ** 2) / M + ridge * np.sum(theta ** 2)
        assert abs(lhs - rhs) <= 1e-10 * (1 + abs(rhs))


def test_features_shape_and_blocks():
    rng = np.random.default_rng(0)
    M, K, n, p = 30, 3, 2, 4
    gamma = rng.dirichlet(np.ones(K), M)
    x, w = rng.standard_normal((M, n)), rng.standard_normal((M, p))
    phi = features(gamma, x, w)
    assert phi.shape == (M, K * (n + p))
    for k in range(K):
        np.testing.assert_allclose(phi[:, k * (n + p):(k + 1) * (n + p)], gamma[:, [k]] * np.hstack([x, w]))


def test_features_split_theta_agree_with_the_model():
    """Φ Θ equals Σ_k γ_k (A_k x + B_k w) with (A, B) = split_theta(Θ)."""
    rng = np.random.default_rng(1)
    M, K, n, p = 20, 2, 3, 2
    gamma = rng.dirichlet(np.ones(K), M)
    x, w = rng.standard_normal((M, n)), rng.standard_normal((M, p))
    theta = rng.standard_normal((K * (n + p), n))
    A, B = split_theta(theta, K, n)
    assert A.shape == (K, n, n) and B.shape == (K, n, p)
    f = sum(gamma[:, [k]] * (x @ A[k].T + w @ B[k].T) for k in range(K))
    np.testing.assert_allclose(features(gamma, x, w) @ theta, f, atol=1e-12)


def test_dissipativity_lmi_is_the_supply_inequality():
    """[w; x]ᵀ L [w; x] = 2 xᵀP(Ax + Bw) + ξ xᵀPx − [w; x]ᵀ D [w; x]."""
    rng = np.random.default_rng(2)
    n, p, xi = 2, 3, 0.1
    A, B = rng.standard_normal((n, n)), rng.standard_normal((n, p))
    Q = rng.standard_normal((n, n))
    P = Q @ Q.T + np.eye(n)
    S = rng.standard_normal((n + p, n + p))
    D = S + S.T
    L = dissipativity_lmi(A, B, P, D, xi, p)
    np.testing.assert_allclose(L, L.T)
    for _ in range(5):
        w, x = rng.standard_normal(p), rng.standard_normal(n)
        z = np.r_[w, x]
        rhs = 2 * x @ P @ (A @ x + B @ w) + xi * x @ P @ x - z @ D @ z
        assert abs(z @ L @ z - rhs) <= 1e-10 * (1 + abs(rhs))


def test_lyapunov_init_hurwitz():
    rng = np.random.default_rng(3)
    n, p, kappa = 3, 2, 100.0
    A = np.array([[-1.0, 2.0, 0.0], [-0.5, -1.5, 0.3], [0.2, 0.0, -0.8]])
    assert np.linalg.eigvals(A).real.max() < 0
    B = rng.standard_normal((n, p))
    x, w = rng.standard_normal((300, n)), rng.standard_normal((300, p))
    P = lyapunov_init(x, w, x @ A.T + w @ B.T, kappa)
    lam = np.linalg.eigvalsh(P)
    np.testing.assert_allclose(P, P.T)
    assert abs(lam.min() - 1) <= 1e-9
    assert lam.max() / lam.min() <= kappa * (1 + 1e-12)
    assert np.linalg.eigvalsh(A.T @ P + P @ A).max() < 0


def test_lyapunov_init_condition_clipped():
    """A strongly non-normal Hurwitz A needs a badly conditioned P: the result obeys kappa."""
    rng = np.random.default_rng(4)
    A = np.array([[-1.0, 50.0], [0.0, -1.0]])
    x = rng.standard_normal((100, 2))
    kappa = 5.0
    lam = np.linalg.eigvalsh(lyapunov_init(x, np.zeros((100, 0)), x @ A.T, kappa))
    assert abs(lam.min() - 1) <= 1e-9 and lam.max() <= kappa * (1 + 1e-12)


def test_lyapunov_init_fallbacks():
    rng = np.random.default_rng(5)
    x = rng.standard_normal((50, 2))
    unstable = np.array([[0.5, 0.0], [0.0, -1.0]])
    np.testing.assert_array_equal(lyapunov_init(x, np.zeros((50, 0)), x @ unstable.T, 100.0), np.eye(2))
    np.testing.assert_array_equal(lyapunov_init(x[:, :1], x[:, 1:], -x[:, :1], 100.0), np.ones((1, 1)))


# -- solves on a slice of the small demos -------------------------------------------------------


LAYOUTS = (per_joint(3), groups(3, [[0, 1], [2]]))


@pytest.fixture(scope="module")
def slices(small_demos):
    """Each layout's scaled data slices (SubsystemData), by layout name."""
    ts = training_set(small_demos)
    return {lay.name: subsystem_slices(lay, ts) for lay in LAYOUTS}


@pytest.fixture(scope="module")
def problems(small_demos, slices):
    """For per-joint and a grouped layout: (layout, solvers, composing budgets), by layout name."""
    ts = training_set(small_demos)
    rate = float(np.sqrt(np.mean(ts.x_dot ** 2)))
    out = {}
    for lay in LAYOUTS:
        solvers = [SubsystemSolver(d, SETTINGS) for d in slices[lay.name]]
        budgets = BudgetProjection(lay)(small_gain_budgets(lay, 0.1 * rate))
        out[lay.name] = (lay, solvers, budgets)
    return out


@pytest.fixture(scope="module", params=["per-joint", "groups=[[0,1],[2]]"])
def problem(request, problems):
    return problems[request.param]


def test_solver_setup(problem):
    lay, solvers, _ = problem
    for s, sv in zip(lay.subsystems, solvers):
        assert (sv.n, sv.p, sv.K) == (s.n, s.p, 2)
        d = sv.K * (s.n + s.p)
        assert sv.R.shape == (d, d) and sv.C.shape == (d, s.n)
        lam = np.linalg.eigvalsh(sv.P_init)
        assert abs(lam.min() - 1) <= 1e-9 and lam.max() <= SETTINGS.kappa * (1 + 1e-12)


def test_capped_solve_is_dissipative_within_budget(problem):
    lay, solvers, budgets = problem
    for sv, cap in zip(solvers, budgets):
        sol = sv.solve(cap, P=None, cap=cap)
        assert sol.A.shape == (sv.K, sv.n, sv.n) and sol.B.shape == (sv.K, sv.n, sv.p)
        np.testing.assert_array_equal(sol.P, sv.P_init)
        _assert_lmis(sol)
        _assert_below(sol.D, cap)
        assert abs(sol.lmi_max - _lmi_max(sol, SETTINGS.xi)) <= 1e-12
        assert sol.mixture is sv.mixture


def test_least_squares_is_the_floor(problem):
    lay, solvers, budgets = problem
    for sv, cap in zip(solvers, budgets):
        floor = sv.least_squares()
        assert np.all(floor.D == 0)
        for sol in (sv.solve(cap, None, cap), sv.solve(cap, None, None)):
            assert floor.fit <= sol.fit + 1e-12 * (1 + abs(sol.fit))
        # and the floor is the minimiser of the quadratic: the residual is orthogonal to R
        theta = np.concatenate([np.concatenate([floor.A[k].T, floor.B[k].T]) for k in range(sv.K)])
        grad = sv.R @ (sv._residual(theta) * sv.sqrt_w)
        assert np.abs(grad).max() <= 1e-8 * (1 + np.abs(sv.C).max())


def test_free_proposal_objective_below_capped(problem):
    """cap None (D ⪯ d_max I) contains the budget, so the free objective cannot be worse."""
    lay, solvers, budgets = problem
    rho = SETTINGS.rho
    for sv, cap in zip(solvers, budgets):
        assert np.linalg.eigvalsh(SETTINGS.d_max * np.eye(len(cap)) - cap).min() >= 0
        center = cap - 0.01 * np.eye(len(cap))
        free, capped = sv.solve(center, None, None), sv.solve(center, None, cap)
        _assert_lmis(free)
        _assert_below(free.D, SETTINGS.d_max * np.eye(len(cap)))
        obj = lambda s: s.fit + rho / 2 * np.sum((s.D - center) ** 2)
        assert obj(free) <= obj(capped) + 1e-6 * (1 + obj(capped))


def test_free_fit_below_capped_without_proximal_term(problem, slices):
    """With ρ = 0 the objective is the fit alone: the free proposal fits at least as well."""
    lay, solvers, budgets = problem
    settings = SolverSettings(n_components=2, rho=0.0)
    for data, sv0, cap in zip(slices[lay.name], solvers, budgets):
        sv = SubsystemSolver(data, settings, mixture=sv0.mixture)
        free, capped = sv.solve(cap, None, None), sv.solve(cap, None, cap)
        _assert_lmis(free, settings)
        _assert_lmis(capped, settings)
        _assert_below(capped.D, cap)
        assert free.fit <= capped.fit + 1e-6 * (1 + capped.fit)
        assert sv.least_squares().fit <= free.fit + 1e-12 * (1 + free.fit)


def test_refine_p_keeps_lmis_feasible(problems):
    lay, solvers, budgets = problems["groups=[[0,1],[2]]"]
    sv, cap = solvers[0], budgets[0]
    assert sv.n == 2
    sol = sv.solve(cap, None, cap)
    P2 = sv.refine_p(sol.A, sol.B, sol.D, sol.P)
    np.testing.assert_allclose(P2, P2.T)
    lam = np.linalg.eigvalsh(P2)
    assert lam.min() >= 1 - 1e-7 and lam.max() <= SETTINGS.kappa * (1 + 1e-7)
    # the same (A, B, D) stay dissipative with the new P ...
    assert lmi_max_eig(sol.A, sol.B, P2, sol.D, SETTINGS.xi) <= -SETTINGS.eps * (1 - 1e-6)
    # ... and a re-fit with it is feasible and within the budget
    again = sv.solve(cap, P2, cap)
    np.testing.assert_array_equal(again.P, P2)
    _assert_lmis(again)
    _assert_below(again.D, cap)


def test_refine_p_falls_back_when_infeasible(problems):
    lay, solvers, budgets = problems["groups=[[0,1],[2]]"]
    sv = solvers[0]
    m = sv.n + sv.p
    A = np.stack([np.eye(sv.n)] * sv.K)
    B = np.zeros((sv.K, sv.n, sv.p))   # with D11 = −I the w-block of L_k is +I: no P satisfies it
    fallback = 3 * np.eye(sv.n)
    assert sv.refine_p(A, B, -np.eye(m), fallback) is fallback


def test_solve_refined_is_monotone(problems):
    lay, solvers, budgets = problems["groups=[[0,1],[2]]"]
    sv, cap = solvers[0], budgets[0]
    plain = sv.solve(cap, None, cap)
    refined = sv.solve_refined(cap, None, cap, alternations=2)
    assert refined.fit <= plain.fit + 1e-9 * (1 + plain.fit)
    _assert_lmis(refined)
    _assert_below(refined.D, cap)


def test_terminal_decay_rate_holds_on_the_terminal_components(problems, slices):
    """With xi_terminal, the component nearest the target (and any within terminal_radius) meets
    L_k(ξ_terminal) ≺ 0 by numpy eigenvalues; the others still meet L_k(ξ) ≺ 0."""
    lay, _, budgets = problems["groups=[[0,1],[2]]"]
    settings = SolverSettings(n_components=2, xi_terminal=3.0, terminal_radius=0.0)
    for data, cap in zip(slices[lay.name], budgets):
        sv = SubsystemSolver(data, settings)
        xis = sv.decay_rates()
        nearest = int(np.argmin(np.linalg.norm(sv.mixture.means, axis=1)))
        assert xis[nearest] == 3.0 and np.all(np.delete(xis, nearest) == settings.xi)
        sol = sv.solve(cap, P=None, cap=cap)
        p = sol.D.shape[0] - sol.P.shape[0]
        for k, xi_k in enumerate(xis):
            L = dissipativity_lmi(sol.A[k], sol.B[k], sol.P, sol.D, xi_k, p)
            assert np.linalg.eigvalsh(L).max() <= -settings.eps * (1 - 1e-6)
        _assert_lmis(sol, settings)  # ξ_k ≥ ξ: the certified rate holds everywhere
        assert abs(sol.lmi_max - lmi_max_eig(sol.A, sol.B, sol.P, sol.D, xis)) <= 1e-12
    everywhere = SubsystemSolver(slices[lay.name][0], SolverSettings(n_components=2, xi_terminal=3.0,
                                                                     terminal_radius=1e9))
    assert np.all(everywhere.decay_rates() == 3.0)


@pytest.mark.parametrize("K, n, p", [(1, 1, 0), (3, 2, 3), (4, 3, 1)])
def test_lmi_stack_is_every_dissipativity_lmi(K, n, p):
    from lpvds.subsystem import lmi_stack
    rng = np.random.default_rng(K + 10 * n + 100 * p)
    A, B = rng.standard_normal((K, n, n)), rng.standard_normal((K, n, p))
    Q = rng.standard_normal((n, n))
    P = Q @ Q.T + np.eye(n)
    D = rng.standard_normal((n + p, n + p))
    D = D + D.T
    xis = rng.uniform(0.05, 2.0, K)
    L = lmi_stack(A, B, P, D, xis)
    for k in range(K):
        np.testing.assert_allclose(L[k], dissipativity_lmi(A[k], B[k], P, D, xis[k], p), rtol=0, atol=1e-12)
