"""Properties that a weakened check must break (issue 13, item 2).

Each test states one property of the certificate, the subsystem problem or the negotiation, on
a model or a problem built to sit just on the wrong side of it, so that a mutation of the check
(a loosened threshold, a failure never recorded, samples that do not cover the box, a guard
removed, the latest round kept instead of the best, budgets frozen) makes the test fail.
Everything is decided by numpy eigenvalues and real solver calls; nothing is mocked.
"""

from __future__ import annotations

import copy
import itertools
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from lpvds.certificate import TOLERANCE, check
from lpvds.composition import BudgetProjection, composition_matrix, small_gain_budgets
from lpvds.coupled import solve_coupled
from lpvds.data import from_arrays
from lpvds.layout import per_joint
from lpvds.learner import subsystem_slices
from lpvds.negotiation import NegotiationSettings, SolveRequest, negotiate
from lpvds.preprocessing import training_set
from lpvds.subsystem import SolverSettings, SubsystemSolver, lmi_max_eig, lmi_stack


@pytest.fixture(scope="module")
def model(learned):
    return learned.model_


@pytest.fixture(scope="module")
def data_q(small_demos):
    return np.concatenate(small_demos.x)


class _Wrapped:
    """The model with its field f replaced by ``f(model, q)`` (the LMIs still read the stored
    A, B, D, P: only the assembled check sees the change); ``seen`` collects every state f was
    evaluated at."""

    def __init__(self, m, f=None):
        self._m, self._f, self.seen = m, f, []

    def __getattr__(self, name):
        return getattr(self._m, name)

    def f(self, q):
        self.seen.append(np.array(q, copy=True))
        return self._m.f(q) if self._f is None else self._f(self._m, q)


def _lmi_scale(model, i) -> float:
    part = model.parts[i]
    xis = np.full(len(part.A), model.xi)
    return max(1.0, float(np.abs(lmi_stack(part.A, part.B, part.P, part.D, xis)).max()))


def _with_lmi_max(model, i: int, target: float):
    """A copy of ``model`` whose subsystem i has max_k λ_max(L_ki) = ``target`` exactly (up to
    eigenvalue round-off): D_i → D_i − s I moves every L_ki by +s I. Lowering D_i only makes the
    μ-LMI more negative, and f, V are unchanged, so this LMI is the only thing that moves."""
    part = model.parts[i]
    s = target - lmi_max_eig(part.A, part.B, part.P, part.D, model.xi)
    bad = copy.deepcopy(model)
    bad.parts[i] = replace(part, D=part.D - s * np.eye(len(part.D)))
    return bad


@pytest.mark.parametrize("rel", [1e-6, 1e-9])
def test_a_model_just_outside_a_theorem2_lmi_fails_and_just_inside_passes(model, data_q, rel):
    for i in range(len(model.parts)):
        delta = rel * _lmi_scale(model, i)
        outside = _with_lmi_max(model, i, +delta)
        cert = check(outside, data_q, n_samples=500)
        assert abs(cert.lmi_max[i] - delta) <= 1e-3 * delta       # the construction did what it says
        assert cert.composition_max <= 0 and cert.vdot_sample_max <= TOLERANCE  # nothing else moved
        assert not cert.certified and cert.margin < 0
        assert [s for s in cert.failures if "Theorem-2" in s] and all(
            s.startswith(f"subsystem {i}:") for s in cert.failures)
        inside = check(_with_lmi_max(model, i, -delta), data_q, n_samples=500)
        assert inside.certified and 0 < inside.margin <= delta * (1 + 1e-3)


def _with_composition_max(model, i: int, target: float):
    """A copy whose μ-LMI has λ_max = ``target``: D_i → D_i + s I (which only tightens subsystem
    i's own LMIs), s found by bisection (λ_max is continuous and non-decreasing in s)."""
    Ds = [p.D for p in model.parts]

    def lam(s):
        shifted = list(Ds)
        shifted[i] = Ds[i] + s * np.eye(len(Ds[i]))
        return float(np.linalg.eigvalsh(composition_matrix(model.layout, shifted, model.mu)).max()) - target

    hi = 1.0
    while lam(hi) < 0:
        hi *= 2
    s = brentq(lam, 0.0, hi, xtol=1e-300, rtol=4 * np.finfo(float).eps, maxiter=400)
    bad = copy.deepcopy(model)
    bad.parts[i] = replace(bad.parts[i], D=Ds[i] + s * np.eye(len(Ds[i])))
    return bad


@pytest.mark.parametrize("rel", [1e-6, 1e-8])
def test_a_model_just_outside_the_mu_lmi_fails_and_just_inside_passes(model, data_q, rel):
    scale = max(1.0, float(np.abs(composition_matrix(model.layout, [p.D for p in model.parts], model.mu)).max()))
    delta = rel * scale
    outside = _with_composition_max(model, 0, +delta)
    cert = check(outside, data_q, n_samples=500)
    assert abs(cert.composition_max - delta) <= 1e-3 * delta
    assert max(cert.lmi_max) < 0
    assert not cert.certified and cert.margin < 0
    assert cert.failures and all("composition" in s for s in cert.failures)
    assert check(_with_composition_max(model, 0, -delta), data_q, n_samples=500).certified


def _empty_corner(data_q, lo, hi, frac):
    """A corner of the box (lo, hi), `frac` of its width on each side, holding no data point."""
    for signs in itertools.product((0, 1), repeat=len(lo)):
        c_lo = np.where(signs, hi - frac * (hi - lo), lo)
        c_hi = np.where(signs, hi, lo + frac * (hi - lo))
        if not np.all((data_q >= c_lo) & (data_q <= c_hi), axis=1).any():
            return c_lo, c_hi
    raise AssertionError("every corner holds data")


def test_a_vdot_failure_only_at_sampled_states_is_reported(model, data_q):
    """f is reversed (V̇ > 0) in a corner of the bounding box that holds no data point: the data
    check passes, the LMIs pass, and only the sampled states can see it; they must."""
    lo, hi = data_q.min(axis=0), data_q.max(axis=0)
    c_lo, c_hi = _empty_corner(data_q, lo, hi, 0.3)

    def f(m, q):
        inside = np.all((q >= c_lo) & (q <= c_hi), axis=1)
        return np.where(inside[:, None], -m.f(q), m.f(q))

    bad = _Wrapped(model, f)
    cert = check(bad, data_q, n_samples=20_000)
    assert cert.vdot_data_max <= TOLERANCE and max(cert.lmi_max) < 0 and cert.composition_max <= 0
    assert cert.vdot_sample_max > 0
    assert not cert.certified and cert.margin < 0
    assert [s for s in cert.failures if "sampled" in s] == list(cert.failures)
    # the same field with the check given only the box (no data)
    cert = check(_Wrapped(model, f), None, n_samples=20_000, box=(lo, hi))
    assert not cert.certified and any("sampled" in s for s in cert.failures)


def test_samples_cover_the_box_uniformly(model, data_q):
    """Without data, every state f is evaluated at is a sample: n_samples of them (over more than
    one chunk), inside the box, with the quantiles of a uniform law on every side."""
    lo, hi = data_q.min(axis=0) - 0.1, data_q.max(axis=0) + 0.2
    rec = _Wrapped(model)
    n = 30_000
    cert = check(rec, None, n_samples=n, seed=5, box=(lo, hi))
    q = np.concatenate(rec.seen)
    assert cert.n_samples == n and q.shape == (n, model.n)
    assert np.all(q >= lo) and np.all(q <= hi)
    u = (q - lo) / (hi - lo)
    qs = np.quantile(u, [0.01, 0.25, 0.5, 0.75, 0.99], axis=0)
    np.testing.assert_allclose(qs, np.broadcast_to([[0.01], [0.25], [0.5], [0.75], [0.99]], qs.shape), atol=0.02)
    assert abs(np.corrcoef(u.T) - np.eye(model.n)).max() < 0.05       # coordinates drawn independently
    assert len(np.unique(q[:, 0])) == n
    again = _Wrapped(model)
    check(again, None, n_samples=n, seed=6, box=(lo, hi))
    assert not np.array_equal(np.concatenate(again.seen), q)          # the seed is used


def test_the_check_without_any_finite_ratio_or_box(model):
    """Data only at the target (V = 0: no ratio is defined) is no failure; without data nor box
    there is nothing to sample, and the check says so (n_samples = 0) instead of failing."""
    cert = check(model, model.target[None], n_samples=1000)
    assert cert.certified and cert.vdot_data_max == -np.inf and cert.n_samples == 1000
    cert = check(model, None, n_samples=1000)
    assert cert.certified and cert.n_samples == 0 and cert.vdot_sample_max == -np.inf
    assert cert.margin == pytest.approx(min(-max(cert.lmi_max), -cert.composition_max, min(cert.p_min),
                                            cert.mu_min), rel=1e-12)


@pytest.mark.parametrize("lay", [per_joint(2), per_joint(3), per_joint(5)], ids=lambda l: f"n={l.n}")
def test_the_small_gain_start_is_the_largest_that_composes(lay):
    """D_i = diag(α I_p, −s I_n) with α = s / (most readers of a coordinate): μ = 1 composes, and
    any larger α does not (the start is as generous as the small-gain rule allows)."""
    s = 0.7
    Ds = small_gain_budgets(lay, s)
    assert np.linalg.eigvalsh(composition_matrix(lay, Ds, np.ones(len(Ds)))).max() <= 1e-12
    bigger = [D.copy() for D in Ds]
    for sub, D in zip(lay.subsystems, bigger):
        D[:sub.p, :sub.p] *= 1 + 1e-6
    assert np.linalg.eigvalsh(composition_matrix(lay, bigger, np.ones(len(Ds)))).max() > 0


def _with_pace(model, pace):
    from lpvds.speed import SpeedFactor
    sped = copy.deepcopy(model)
    sped.speed = SpeedFactor(-6.0, 1.0, np.asarray(pace, dtype=float))
    return sped


def test_the_speed_factor_must_never_slow_the_field(model, data_q):
    """σ = 1 / (a combination of pace coefficients) ≥ 1 needs every coefficient in (0, 1]: one
    coefficient just above 1 fails, a non-positive or non-finite one fails, and a valid one passes
    with speed_min = 1 / max pace."""
    ok = check(_with_pace(model, [0.5, 0.25, 1.0, 0.8]), data_q, n_samples=500)
    assert ok.certified and ok.speed_min == pytest.approx(1.0, rel=1e-15)
    ok = check(_with_pace(model, [0.5, 0.25, 0.4, 0.8]), data_q, n_samples=500)
    assert ok.certified and ok.speed_min == pytest.approx(1 / 0.8, rel=1e-15)
    for pace in ([0.5, 0.25, 1.0 + 1e-9, 0.8], [0.5, -0.1, 1.0, 0.8], [0.5, 0.0, 1.0, 0.8], [0.5, np.nan, 1.0, 0.8]):
        cert = check(_with_pace(model, pace), data_q, n_samples=500)
        assert not cert.certified and any(f.startswith("speed factor: pace coefficient") for f in cert.failures)
        if min(pace) <= 0 or not np.isfinite(pace).all():
            assert cert.speed_min == 0.0
        else:
            assert cert.speed_min == pytest.approx(1 / max(pace), rel=1e-15) and cert.speed_min < 1


# -- the subsystem problem -------------------------------------------------------------------------

LAYOUT = per_joint(3)
RHO = NegotiationSettings().rho


@pytest.fixture(scope="module")
def setup(small_demos):
    """The small demos' per-joint slices, their solvers (K = 2, ρ of the negotiation) and rate."""
    ts = training_set(small_demos)
    slices = subsystem_slices(LAYOUT, ts)
    solvers = [SubsystemSolver(d, SolverSettings(n_components=2, rho=RHO)) for d in slices]
    return slices, solvers, float(np.sqrt(np.mean(ts.x_dot ** 2)))


def test_a_slower_terminal_rate_never_lowers_the_certified_decay(setup):
    """xi_terminal below ξ (on every component): each ξ_k must still be ≥ ξ, and the solution must
    meet every L_k(ξ) ≺ −eps I by numpy eigenvalues; ξ is set high enough that, with ξ_terminal in
    its place, the fit would be free to break it."""
    slices, _, rate = setup
    xi = 3.0
    settings = SolverSettings(n_components=2, rho=RHO, xi=xi, xi_terminal=0.01, terminal_radius=1e9)
    caps = BudgetProjection(LAYOUT)(small_gain_budgets(LAYOUT, 0.1 * rate))
    loose = SolverSettings(n_components=2, rho=RHO, xi=0.01)
    broke = 0
    for data, cap in zip(slices, caps):
        sv = SubsystemSolver(data, settings)
        assert np.all(sv.decay_rates() >= xi)
        sol = sv.solve(cap, None, cap)
        assert lmi_max_eig(sol.A, sol.B, sol.P, sol.D, xi) <= -settings.eps * (1 - 1e-6)
        # the premise: at the slower rate alone, the best fit does not decay at ξ
        slow = SubsystemSolver(data, loose, mixture=sv.mixture).solve(cap, None, cap)
        broke += lmi_max_eig(slow.A, slow.B, slow.P, slow.D, xi) > 0
    assert broke >= 1


def test_a_new_p_is_the_p_the_problem_is_solved_with(setup):
    """Solving with one P and then another: the second answer meets its own L_k(P) ≺ −eps I (by
    numpy eigenvalues), so the compiled problem was rebuilt for it, not reused with the old P."""
    _, solvers, rate = setup
    caps = BudgetProjection(LAYOUT)(small_gain_budgets(LAYOUT, 0.1 * rate))
    for sv, cap in zip(solvers, caps):
        first = sv.solve(cap, None, cap)
        P2 = 100.0 * sv.P_init
        second = sv.solve(cap, P2, cap)
        np.testing.assert_array_equal(second.P, P2)
        for sol in (first, second):
            assert lmi_max_eig(sol.A, sol.B, sol.P, sol.D, sv.settings.xi) <= -sv.settings.eps * (1 - 1e-6)


def _x_slack(sv, sol, P) -> float:
    """The largest t with L_k(P) ⪯ −eps I − t E for every k (E: the x-block), by bisection on
    numpy eigenvalues: the quantity refine_p maximises for fixed (A, B, D)."""
    E = np.diag(np.r_[np.zeros(sv.p), np.ones(sv.n)])
    L = lmi_stack(sol.A, sol.B, P, sol.D, np.full(sv.K, sv.settings.xi)) + sv.settings.eps * np.eye(len(E))
    ok = lambda t: np.linalg.eigvalsh(L + t * E).max() <= 0
    lo, hi = -1e3, 1e3
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def test_refine_p_returns_a_p_with_more_slack(small_demos):
    """For a 2-D subsystem whose LMIs are feasible, refine_p returns its own P (not the fallback),
    within 1 ⪯ P ⪯ kappa, with at least the slack of the P the fit was solved with."""
    from lpvds.layout import groups
    lay = groups(3, [[0, 1], [2]])
    ts = training_set(small_demos)
    data = subsystem_slices(lay, ts)[0]
    sv = SubsystemSolver(data, SolverSettings(n_components=2, rho=RHO))
    cap = BudgetProjection(lay)(small_gain_budgets(lay, 0.1 * float(np.sqrt(np.mean(ts.x_dot ** 2)))))[0]
    sol = sv.solve(cap, None, cap)
    fallback = sv.P_init.copy()
    P2 = sv.refine_p(sol.A, sol.B, sol.D, fallback)
    assert P2 is not fallback
    lam = np.linalg.eigvalsh(P2)
    assert lam.min() >= 1 - 1e-7 and lam.max() <= sv.settings.kappa * (1 + 1e-7)
    assert _x_slack(sv, sol, P2) >= _x_slack(sv, sol, sv.P_init) - 1e-6


# -- the negotiation -------------------------------------------------------------------------------


def _serve(solvers, degrade_round=None, tighten=0.0):
    """Serve requests with the real solvers; in round ``degrade_round`` the certified requests get
    the cap Z_i − tighten·E (E: the x-block): still D ⪯ Z_i, so the answers still compose, but
    they fit worse — a certified round worse than an earlier one."""
    def solve(requests):
        out = []
        for r in requests:
            sv, cap = solvers[r.subsystem], r.cap
            if cap is not None and r.round == degrade_round:
                cap = cap - tighten * np.diag(np.r_[np.zeros(sv.p), np.ones(sv.n)])
            out.append(sv.solve(r.center, r.P, cap))
        return out
    return solve


def _assert_composes(result):
    for s, z in zip(result.solutions, result.budgets):
        assert np.linalg.eigvalsh(z - s.D).min() >= -1e-7
    assert np.linalg.eigvalsh(composition_matrix(LAYOUT, result.budgets, np.ones(3))).max() < 0


#: joint 0 feeds itself back (a_00 = +0.2): A is Hurwitz, but no per-joint certificate holds the
#: true dynamics (the μ-LMI needs each joint's own D22 < 0), so the coupling binds and the
#: certified fits sit far above the unconstrained floor: budgets matter.
A_COUPLED = np.array([[0.2, 2.0, 0.0], [-2.0, -1.0, 0.3], [0.0, -0.3, -1.0]])


def _coupled_training_set():
    """Four demos of ẋ = A_COUPLED x + 0.1 sin x, as a training set."""
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 12.0 + 0.01, 0.02)
    xs, xds = [], []
    for _ in range(4):
        x0 = rng.uniform(-1.0, 1.0, 3)
        x = solve_ivp(lambda _, x: A_COUPLED @ x + 0.1 * np.sin(x), (0.0, t[-1]), x0 / np.linalg.norm(x0),
                      t_eval=t, rtol=1e-9, atol=1e-11).y.T
        xs.append(x)
        xds.append(x @ A_COUPLED.T + 0.1 * np.sin(x))
    return training_set(from_arrays(np.array(xs), np.array(xds), t=t, target=np.zeros(3)))


@pytest.fixture(scope="module")
def coupled_case():
    """Per-joint solvers (K = 2) of the four A_COUPLED demos, and the data's rate."""
    ts = _coupled_training_set()
    solvers = [SubsystemSolver(d, SolverSettings(n_components=2, rho=RHO)) for d in subsystem_slices(LAYOUT, ts)]
    return solvers, float(np.sqrt(np.mean(ts.x_dot ** 2)))


def test_a_request_with_a_cap_is_a_certification():
    Z = -np.eye(2)
    assert SolveRequest(0, 0, Z, Z).certify is True and SolveRequest(0, 0, Z, None).certify is False


def test_negotiation_keeps_the_best_certified_round_not_the_latest(coupled_case):
    solvers, rate = coupled_case
    settings = NegotiationSettings(max_rounds=3, certify_every=1, tol=-np.inf)
    result = negotiate(LAYOUT, _serve(solvers, degrade_round=3, tighten=2.0), rate=rate, settings=settings)
    certified = [r.certified_fit for r in result.rounds if r.certified_fit is not None]
    assert len(certified) == 3 and result.rounds[-1].round == 3
    assert certified[-1] > 1.05 * min(certified[:-1])                  # the last round is worse
    assert result.fit == pytest.approx(min(certified), rel=1e-12)
    assert result.fit < certified[-1]
    _assert_composes(result)


def _initial_budgets(rate, settings=NegotiationSettings()):
    project = BudgetProjection(LAYOUT, eps=settings.eps, s_min=settings.s_min)
    return project(small_gain_budgets(LAYOUT, settings.budget_scale * rate))


@pytest.fixture(scope="module")
def negotiated(coupled_case):
    solvers, rate = coupled_case
    return negotiate(LAYOUT, _serve(solvers), rate=rate)


@pytest.fixture(scope="module")
def coupled_fit(coupled_case):
    solvers, _ = coupled_case
    return float(sum(s.fit for s in solve_coupled(LAYOUT, solvers, eps=NegotiationSettings().eps)))


def test_the_coupling_binds_in_this_case(coupled_case, coupled_fit):
    """The premise of the next tests: the coupled optimum is far above the unconstrained floor."""
    solvers, _ = coupled_case
    assert coupled_fit > 100 * sum(sv.least_squares().fit for sv in solvers)


def test_budgets_move_between_rounds_and_close_most_of_the_gap(coupled_case, negotiated, coupled_fit):
    """From the small-gain start, the negotiated budgets move, and the certified fit closes at least
    99 % of the gap between the fit under the first budgets and the coupled optimum (measured: the
    first budgets fit 51× worse than the optimum; the negotiation closes over 99.99 % of the gap)."""
    solvers, rate = coupled_case
    Z0 = _initial_budgets(rate)
    frozen = float(sum(sv.solve(z, None, z).fit for sv, z in zip(solvers, Z0)))
    assert frozen > 10 * coupled_fit                                    # a case where budgets must move
    moved = np.sqrt(sum(np.sum((a - b) ** 2) for a, b in zip(negotiated.budgets, Z0)))
    assert moved > 0.1 * np.sqrt(sum(np.sum(z ** 2) for z in Z0))
    assert all(r.dual > 0 for r in negotiated.rounds[:-1])              # ρ‖Z − Z_prev‖ each round
    assert all(r.margin >= NegotiationSettings().eps * (1 - 1e-6) for r in negotiated.rounds)  # they compose
    assert negotiated.fit <= frozen - 0.99 * (frozen - coupled_fit)
    _assert_composes(negotiated)


#: the compositional fit is within this factor of the coupled optimum on the per-joint A_COUPLED
#: case (measured: 1.0024 after the default six rounds)
FACTOR = 1.02


def test_compositional_fit_is_within_a_factor_of_the_coupled_optimum(negotiated, coupled_fit):
    """The negotiation's feasible set (D_i ⪯ Z_i, Σ T_iᵀ Z_i T_i ⪯ −eps I, the same P_i and ξ_k)
    lies inside the coupled problem's, so coupled ≤ compositional; and the negotiation gets within
    FACTOR of it."""
    assert coupled_fit <= negotiated.fit * (1 + 1e-6)
    assert negotiated.fit <= FACTOR * coupled_fit


def test_negotiation_stops_once_a_certification_gains_less_than_tol(coupled_case):
    """certify_every = 1 and a huge tol: the second certification (round 2) gains less than tol,
    so the loop stops there instead of running to max_rounds."""
    solvers, rate = coupled_case
    settings = NegotiationSettings(max_rounds=6, certify_every=1, tol=1e9)
    result = negotiate(LAYOUT, _serve(solvers), rate=rate, settings=settings)
    assert [r.round for r in result.rounds] == [0, 1, 2]
    assert [r.certified_fit is not None for r in result.rounds] == [False, True, True]


# -- what the check reports, and where it samples --------------------------------------------------


def test_the_margin_is_the_smallest_slack_of_everything_checked(model, data_q):
    """margin = min(−λ_max of every LMI, −λ_max of the μ-LMI, λ_min(P_i), μ_min, −(V̇ + ξV)/V on
    the data and on the samples): no checked quantity may be left out of it."""
    cert = check(model, data_q, n_samples=500)
    slacks = [-max(cert.lmi_max), -cert.composition_max, min(cert.p_min), cert.mu_min,
              -cert.vdot_data_max, -cert.vdot_sample_max]
    assert np.isfinite(slacks).all()
    assert cert.margin == min(slacks)


def test_a_decrease_barely_held_on_the_data_sets_the_margin(model, data_q):
    """f slowed, state by state, until (V̇ + ξV)/V = −δ on every state (δ far below the LMIs'
    slack): with no sampled states, the margin is exactly the data's −ratio = δ."""
    from lpvds.certificate import vdot_ratio
    delta = 1e-5

    def barely(m, q):
        r = vdot_ratio(m, q)
        alpha = np.where(np.isfinite(r), (-delta - m.xi) / (np.nan_to_num(r) - m.xi), 1.0)
        return alpha[:, None] * m.f(q)

    cert = check(_Wrapped(model, barely), data_q, n_samples=0)
    assert cert.certified and -max(cert.lmi_max) > 10 * delta
    assert cert.vdot_data_max == pytest.approx(-delta, rel=1e-6)
    assert cert.margin == pytest.approx(delta, rel=1e-6)


def test_a_certificate_and_a_request_cannot_be_altered_after_the_fact(model, data_q):
    import dataclasses
    cert = check(model, data_q, n_samples=100)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cert.certified = not cert.certified
    with pytest.raises(dataclasses.FrozenInstanceError):
        SolveRequest(0, 0, -np.eye(2), None).cap = -np.eye(2)


def test_the_mixture_box_covers_every_component_and_the_attractor(model):
    """A model without a recorded box is sampled over every component's mean ± 3σ and the target:
    the box must contain them all and have width in every coordinate."""
    from lpvds.certificate import mixture_box
    lo, hi = mixture_box(model)
    assert (hi - lo > 0).all()
    target = model.scaling.from_scaled(np.zeros(model.n))
    assert (lo <= target).all() and (target <= hi).all()
    for sub, part in zip(model.layout.subsystems, model.parts):
        z = np.zeros((len(part.mixture.means), model.n))
        z[:, list(sub.owns)] = part.mixture.means[:, :len(sub.owns)]
        means = model.scaling.from_scaled(z)[:, list(sub.owns)]
        assert (lo[list(sub.owns)] <= means).all() and (means <= hi[list(sub.owns)]).all()


# -- the choice of the coordinator's form ----------------------------------------------------------


def test_the_clique_form_is_used_exactly_when_asked_or_when_there_are_several_cliques():
    from lpvds.composition import use_chordal
    from lpvds.layout import Layout, Subsystem, monolithic
    chain = Layout(4, tuple(Subsystem((i,), tuple(j for j in (i - 1, i + 1) if 0 <= j < 4)) for i in range(4)))
    dense = per_joint(3)                                       # everyone reads everyone: one clique
    assert use_chordal(monolithic(3), True) is None            # one subsystem: nothing to compose
    assert use_chordal(chain, False) is None
    assert use_chordal(dense, None) is None and use_chordal(dense, True) is not None
    dec = use_chordal(chain, None)
    assert dec is not None and not dec.dense and len(dec.cliques) > 1


# -- the subsystem's initial P ---------------------------------------------------------------------

#: stable but far from normal: A + Aᵀ is indefinite, so P = I is no Lyapunov matrix for it
A_SHEAR = np.array([[-1.0, 6.0], [0.0, -1.0]])


@pytest.fixture(scope="module")
def shear_data():
    t = np.linspace(0.0, 8.0, 400)
    x = np.concatenate([np.stack([sla_expm(A_SHEAR * s) @ x0 for s in t])
                        for x0 in ([1.0, 1.0], [-1.0, 0.5], [0.3, -1.0], [-0.5, -1.0])])
    return x, x @ A_SHEAR.T


def sla_expm(M):
    from scipy.linalg import expm
    return expm(M)


def test_the_lyapunov_start_is_a_lyapunov_matrix_of_the_fitted_dynamics(shear_data):
    from lpvds.subsystem import lyapunov_init
    x, x_dot = shear_data
    assert np.linalg.eigvalsh(A_SHEAR + A_SHEAR.T).max() > 0   # the premise: I is not one
    P = lyapunov_init(x, np.zeros((len(x), 0)), x_dot, kappa=1e3)
    assert np.linalg.eigvalsh(P).min() > 0
    assert np.linalg.eigvalsh(A_SHEAR.T @ P + P @ A_SHEAR).max() < 0


def test_the_data_start_makes_the_demonstrations_climb_v_less_than_the_identity(shear_data):
    from lpvds.subsystem import data_p_init
    x, x_dot = shear_data

    def climbs(P):    # fraction of samples where V = xᵀPx increases
        return float(np.mean(np.einsum("mi,ij,mj->m", x_dot, P, x) > 0))

    P = data_p_init(x, x_dot, kappa=1e3)
    assert climbs(np.eye(2)) > 0.1 and climbs(P) < 0.5 * climbs(np.eye(2))


#: joints 0 and 1 shear as A_SHEAR does, joint 2 turns with joint 1, and a mild nonlinearity: in
#: the layout {0, 1}, {2} the two initial P of subsystem 0 fit differently, and refining P helps
A_SHEAR3 = np.array([[-1.0, 6.0, 0.0], [0.0, -1.0, 0.5], [0.0, -0.5, -1.0]])
SHEAR3_LAYOUT = [[0, 1], [2]]


@pytest.fixture(scope="module")
def shear3():
    """Four demos of ẋ = A_SHEAR3 x + 0.3 sin 2x, as a training set."""
    def f(x):
        return x @ A_SHEAR3.T + 0.3 * np.sin(2 * x)
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 12.0 + 0.01, 0.02)
    xs = []
    for _ in range(4):
        x0 = rng.uniform(-1.0, 1.0, 3)
        xs.append(solve_ivp(lambda _, x: f(x), (0.0, t[-1]), x0 / np.linalg.norm(x0), t_eval=t,
                            rtol=1e-9, atol=1e-11).y.T)
    return training_set(from_arrays(np.array(xs), np.array([f(x) for x in xs]), t=t, target=np.zeros(3)))


@pytest.mark.parametrize("p_init", ["lyapunov", "data"])
def test_the_solver_starts_from_the_p_it_was_asked_for(shear3, p_init):
    from lpvds.layout import groups
    from lpvds.subsystem import data_p_init, lyapunov_init
    data = subsystem_slices(groups(3, SHEAR3_LAYOUT), shear3)[0]
    settings = SolverSettings(n_components=2, p_init=p_init)
    lyap = lyapunov_init(data.x, data.w, data.x_dot, settings.kappa)
    from_data = data_p_init(data.x, data.x_dot, settings.kappa)
    assert not np.allclose(lyap, from_data, rtol=1e-3)            # the premise: two different starts
    expected = lyap if p_init == "lyapunov" else from_data
    assert np.allclose(SubsystemSolver(data, settings).P_init, expected, rtol=1e-6, atol=1e-9)


# -- the round with P refined ----------------------------------------------------------------------


def test_the_refined_round_is_kept_only_when_it_fits_better(shear3):
    """refine_p: a last round re-solves every subsystem with P refined under the best budgets; the
    result keeps whichever of the two is better, and that round reports the margin it composed at.
    Here (P from the Lyapunov start) refining helps, so the refined round must be the one kept."""
    from lpvds.layout import groups
    layout = groups(3, SHEAR3_LAYOUT)
    settings = SolverSettings(n_components=2, rho=RHO, p_init="lyapunov")
    solvers = [SubsystemSolver(d, settings) for d in subsystem_slices(layout, shear3)]
    rate = float(np.sqrt(np.mean(shear3.x_dot ** 2)))

    def solve(requests):
        return [solvers[r.subsystem].solve_refined(r.center, r.P, r.cap) if r.refine_p
                else solvers[r.subsystem].solve(r.center, r.P, r.cap) for r in requests]

    result = negotiate(layout, solve, rate=rate, settings=NegotiationSettings(refine_p=True))
    refined = result.rounds[-1]
    assert refined.round == result.rounds[-2].round + 1
    best = min((r for r in result.rounds[:-1] if r.certified_fit is not None), key=lambda r: r.certified_fit)
    assert refined.margin == best.margin          # it composes at the best round's budgets
    assert refined.certified_fit < (1 - 1e-3) * best.certified_fit      # the premise: refining helps
    assert result.fit == pytest.approx(refined.certified_fit, rel=1e-12)
    assert result.fit == pytest.approx(sum(s.fit for s in result.solutions), rel=1e-12)
    assert np.linalg.eigvalsh(composition_matrix(layout, result.budgets, np.ones(2))).max() < 0


@pytest.mark.parametrize("mixture", ["position", "direction"])
@pytest.mark.parametrize("gating", ["own", "inputs"])
def test_the_gating_reads_what_it_is_told_to(shear3, mixture, gating):
    """γ_k of a subsystem with inputs: on its own coordinates ("own") or on (x, w) ("inputs"),
    whichever mixture is fitted."""
    from lpvds.layout import groups
    from lpvds.subsystem import fit_gating
    data = subsystem_slices(groups(3, SHEAR3_LAYOUT), shear3)[0]
    assert data.w.shape[1] > 0
    mix = fit_gating(data, SolverSettings(n_components=2, gating=gating, mixture=mixture))
    assert mix.means.shape[1] == (data.x.shape[1] if gating == "own" else data.x.shape[1] + data.w.shape[1])
