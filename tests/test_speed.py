"""Tests of the speed factor σ (lpvds.speed): its math by inequalities and residuals, the model's
field with it (padded and per-subsystem paths, V̇ + ξV ≤ 0), the file format (round trip, files
without σ), the certificate's check of σ ≥ 1, and the default learn on the built-in example."""

from __future__ import annotations

import copy
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from lpvds.certificate import TOLERANCE, check, vdot_ratio
from lpvds.errors import ModelFileError
from lpvds.examples import OPENBOX
from lpvds.speed import PEAK_RELAXED, S_MAX, S_MAX_RAISED
from lpvds.field import PaddedField
from lpvds.layout import parse_layout
from lpvds.mixture import Mixture
from lpvds.model import Model, SubsystemModel
from lpvds.preprocessing import Scaling
from lpvds.speed import SpeedFactor, decay_rate, spline_basis


def _factor(rng, m=7, lo=-12.0, hi=3.0) -> SpeedFactor:
    """Random pace in [0.1, 1] with the end coefficients tied, as ``fit_speed`` writes them."""
    pace = rng.uniform(0.1, 1.0, m + 2)
    pace[0], pace[-1] = pace[1], pace[-2]
    return SpeedFactor(lo, hi, pace)


def _v_values(rng, M=5000):
    """V values spanning the spline's range and far beyond it (0 and huge included)."""
    return np.r_[0.0, 1e-300, np.exp(rng.uniform(-30.0, 15.0, M)), 1e300]


# -- the factor alone ---------------------------------------------------------------------------


def test_basis_is_a_partition_of_unity_and_s_is_at_least_one():
    rng = np.random.default_rng(0)
    sp = _factor(rng)
    v = _v_values(rng)
    B = sp.basis(v)
    assert B.min() >= 0
    np.testing.assert_allclose(B.sum(axis=1), 1.0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(sp.pace_of(v), B @ sp.pace[0], rtol=1e-14)
    one_by_one = np.array([sp.pace_of(np.array([vk]))[0] for vk in v[::25]])   # the one-state fast path
    np.testing.assert_allclose(one_by_one, sp.pace_of(v[::25]), rtol=1e-14)
    s = sp(v)
    assert np.isfinite(s).all()
    # 1 ≤ 1/max pace ≤ s ≤ 1/min pace
    assert s.min() >= 1.0 and s.min() >= sp.s_min * (1 - 1e-14) and s.max() <= sp.s_max * (1 + 1e-14)


def _gated(rng, K=3, n=4, m=7):
    """A factor with a random gate γ (K components on n coordinates) and random pace (K, m + 2)."""
    A = rng.normal(size=(K, n, n))
    gate = Mixture(rng.uniform(0.5, 1.0, K) / K, rng.normal(size=(K, n)),
                   np.triu(A) + 3 * np.eye(n)[None])
    pace = rng.uniform(0.1, 1.0, (K, m + 2))
    pace[:, 0], pace[:, -1] = pace[:, 1], pace[:, -2]
    return SpeedFactor(-12.0, 3.0, pace, gate)


def test_gated_factor_is_a_convex_combination_of_the_components_and_s_is_at_least_one():
    rng = np.random.default_rng(3)
    sp = _gated(rng)
    x = rng.normal(size=(400, 4)) * 2
    v = _v_values(rng)[:400]
    g = sp.gate.gamma(x)
    np.testing.assert_allclose(g.sum(axis=1), 1.0, atol=1e-14)
    expected = np.einsum("mk,mk->m", g, sp.basis(v) @ sp.pace.T)          # Σ_k γ_k (B pace_k)
    np.testing.assert_allclose(sp.pace_of(v, x), expected, rtol=1e-13)
    s = sp(v, x)
    assert np.all(s >= 1.0) and np.all(s >= sp.s_min - 1e-12) and np.all(s <= sp.s_max + 1e-12)
    one = np.array([sp(v[k:k + 1], x[k:k + 1])[0] for k in range(0, 400, 40)])   # one state at a time
    np.testing.assert_allclose(one, s[::40], rtol=1e-13)
    with pytest.raises(ValueError, match="needs the scaled state"):
        sp(v)


def test_gated_factor_round_trips_and_half_a_gate_is_refused():
    sp = _gated(np.random.default_rng(4))
    back = SpeedFactor.from_arrays(sp.to_arrays())
    np.testing.assert_array_equal(back.pace, sp.pace)
    np.testing.assert_array_equal(back.gate.means, sp.gate.means)
    arrays = sp.to_arrays()
    del arrays["speed.gate.means"]
    with pytest.raises(ValueError, match="come together"):
        SpeedFactor.from_arrays(arrays)
    arrays = sp.to_arrays()
    arrays["speed.pace"] = arrays["speed.pace"][:2]                       # K rows ≠ the gate's components
    with pytest.raises(ValueError, match="one per component of the gate"):
        SpeedFactor.from_arrays(arrays)


def _rate_gated(rng, K=5, m=7):
    """A factor gated on f's decay rate (K splines on log r in [−3, 2]) with random pace (K, m + 2)."""
    pace = rng.uniform(0.1, 1.0, (K, m + 2))
    pace[:, 0], pace[:, -1] = pace[:, 1], pace[:, -2]
    return SpeedFactor(-12.0, 3.0, pace, rate=(-3.0, 2.0))


def test_rate_gated_factor_is_a_convex_combination_and_s_is_at_least_one():
    """γ_k = C_k(log r), quadratic B-splines in the decay rate r = −V̇/V: a partition of unity, so u is
    a convex combination of the rows' splines in log V and 1 ≤ s ≤ 1/min pace, also for r = 0 (the
    target, or V̇ ≥ 0), r far outside the range and one state at a time (the 1 kHz loop's path)."""
    rng = np.random.default_rng(6)
    sp = _rate_gated(rng)
    v = _v_values(rng)[:400]
    r = np.r_[0.0, 1e-300, np.exp(rng.uniform(-8.0, 6.0, 397)), 1e300]
    C = spline_basis(np.log(np.fmax(r, 1e-300)), -3.0, 2.0, 3)
    assert C.min() >= 0
    np.testing.assert_allclose(C.sum(axis=1), 1.0, atol=1e-14)
    expected = np.einsum("mk,mk->m", C, sp.basis(v) @ sp.pace.T)
    np.testing.assert_allclose(sp.pace_of(v, r=r), expected, rtol=1e-13)
    s = sp(v, None, r)
    assert np.all(s >= 1.0) and np.all(s >= sp.s_min - 1e-12) and np.all(s <= sp.s_max + 1e-12)
    one = np.array([sp(v[k:k + 1], None, r[k:k + 1])[0] for k in range(0, 400, 13)])
    np.testing.assert_allclose(one, s[::13], rtol=1e-13)
    with pytest.raises(ValueError, match="decay rate"):
        sp(v)
    with pytest.raises(ValueError, match="decay rate"):
        sp(v[:1])
    np.testing.assert_array_equal(decay_rate(np.array([0.0, 1.0, 2.0, 1.0]), np.array([0.0, -3.0, 1.0, np.nan])),
                                  [0.0, 3.0, 0.0, 0.0])   # the target, f's rate, V̇ > 0, NaN


def test_rate_gated_factor_round_trips_and_bad_arrays_are_named():
    sp = _rate_gated(np.random.default_rng(7))
    arrays = sp.to_arrays()
    back = SpeedFactor.from_arrays(arrays)
    np.testing.assert_array_equal(back.pace, sp.pace)
    assert back.rate == sp.rate and back.gate is None
    for key, value, match in (("speed.rate", np.array([1.0, 0.0]), "speed.rate"),
                              ("speed.rate", np.array([0.0, np.inf]), "speed.rate"),
                              ("speed.pace", arrays["speed.pace"][:2], "K ≥ 3 rows")):
        bad = dict(arrays, **{key: value})
        with pytest.raises(ValueError, match=match):
            SpeedFactor.from_arrays(bad)
    with pytest.raises(ValueError, match="not both"):
        SpeedFactor(-12.0, 3.0, _gated(np.random.default_rng(8), K=3).pace, _gated(np.random.default_rng(8)).gate,
                    rate=(-3.0, 2.0))


def test_factor_is_continuously_differentiable_in_log_v():
    """C¹ in ℓ = log V, also at the ends where ℓ is clipped: one-sided slopes agree at every knot."""
    rng = np.random.default_rng(1)
    sp = _factor(rng)
    h = 1e-7
    knots = np.linspace(sp.lo, sp.hi, sp.m + 1)
    u = lambda ell: sp.pace_of(np.exp(ell))
    left = (u(knots) - u(knots - h)) / h
    right = (u(knots + h) - u(knots)) / h
    np.testing.assert_allclose(left, right, atol=1e-5)
    jump = np.abs(u(knots + h) - u(knots - h))
    assert jump.max() < 1e-5
    # flat outside the range: constant values beyond both ends
    assert u(np.array([sp.lo - 5.0]))[0] == pytest.approx(u(np.array([sp.lo]))[0], abs=1e-15)
    assert u(np.array([sp.hi + 5.0]))[0] == pytest.approx(u(np.array([sp.hi]))[0], abs=1e-15)


def test_bad_factor_arrays_are_refused():
    with pytest.raises(ValueError):
        SpeedFactor(0.0, -1.0, np.ones(5))
    with pytest.raises(ValueError):
        SpeedFactor(0.0, 1.0, np.ones(2))
    with pytest.raises(ValueError, match="speed.range"):
        SpeedFactor.from_arrays({"speed.range": np.zeros(3), "speed.pace": np.ones(5)})


# -- the model's field with σ ---------------------------------------------------------------------


def _random_model(spec: str, n: int, rng, gate: str = "none") -> Model:
    """Random subsystems on ``spec`` with random P ≻ 0, μ > 0 and a random speed factor (no solver):
    of V alone (gate "none") or gated on f's decay rate ("rate")."""
    layout = parse_layout(spec, n)
    parts = []
    for s in layout.subsystems:
        K = int(rng.integers(1, 5))
        U = np.tril(rng.normal(size=(K, s.n, s.n))) + 2 * np.eye(s.n)
        Q = rng.normal(size=(s.n, s.n))
        parts.append(SubsystemModel(Mixture(rng.dirichlet(np.ones(K)), rng.normal(size=(K, s.n)), U),
                                    rng.normal(size=(K, s.n, s.n)), rng.normal(size=(K, s.n, s.p)),
                                    Q @ Q.T + np.eye(s.n), np.zeros((s.n + s.p,) * 2)))
    scaling = Scaling(rng.normal(size=n), rng.uniform(0.5, 2.0, n))
    speed = _factor(rng, lo=-4.0, hi=4.0)
    if gate == "rate":
        speed = SpeedFactor(speed.lo, speed.hi, np.clip(rng.uniform(0.1, 1.0, (4, len(speed.pace[0]))), 0.1, 1.0),
                            rate=(-2.0, 2.0))
    return Model(scaling, layout, parts, rng.uniform(0.5, 2.0, len(parts)), 0.05, speed=speed)


@pytest.mark.parametrize("gate", ["none", "rate"])
@pytest.mark.parametrize("spec", ["per-joint", "monolithic", "groups=[[0,3],[1],[2,4,5]];reads=[[1],[],[0,1,3]]",
                                  "groups=[[5,0,2],[4,1,3]]"])
def test_padded_path_equals_subsystem_path_with_speed(spec, gate):
    rng = np.random.default_rng(3)
    model = _random_model(spec, 6, rng, gate)
    x = rng.normal(size=(300, 6))
    f = model.f_lpv_scaled(x)
    rate = decay_rate(model.V_scaled(x), np.sum(model.dV_scaled(x) * f, axis=1))   # −V̇/V of f
    np.testing.assert_allclose(rate, model.decay_rate_scaled(x), rtol=1e-14)
    sigma = model.speed(model.V_scaled(x), x, rate)
    assert sigma.min() >= 1.0 and np.ptp(sigma) > 0      # the factor really varies over these states
    by_subsystem = model.f_lpv_scaled(x) * sigma[:, None]   # 300 rows: the per-subsystem path
    np.testing.assert_allclose(model.f_scaled(x), by_subsystem, rtol=1e-12, atol=1e-12)
    padded = PaddedField(model.layout, model.parts, model.mu)(x, model.speed)
    np.testing.assert_allclose(padded, by_subsystem, rtol=1e-12, atol=1e-12)
    for k in range(0, 300, 37):                             # one state at a time (the 1 kHz loop)
        np.testing.assert_allclose(model.f_scaled(x[k:k + 1])[0], by_subsystem[k], rtol=1e-12, atol=1e-12)
    q = model.scaling.from_scaled(x)
    np.testing.assert_allclose(model.speed_factor(q), sigma, rtol=1e-14)


@pytest.fixture(scope="module")
def example():
    """The default learn on the built-in Panda example (speed factor on), shared by the tests below."""
    from lpvds import LPVDS, load_demos
    demos = load_demos(OPENBOX)
    return LPVDS().fit_demos(demos), demos


def test_default_learn_has_a_speed_factor_and_is_certified(example):
    est, _ = example
    model, cert = est.model_, est.certificate_
    assert est.speed_max is None    # the default: 10, raised to 100 only where 10 misses the timing
    assert model.speed is not None and 1.0 <= model.provenance["speed"]["s_max"] <= S_MAX
    assert model.provenance["speed"]["s_max"] == pytest.approx(model.speed.s_max)
    assert cert.certified and cert.failures == ()
    assert cert.speed_min == pytest.approx(1.0 / model.speed.pace.max()) and cert.speed_min >= 1.0
    assert model.speed.pace.max() <= 1.0 and model.speed.pace.min() > 0


def test_decrease_condition_holds_through_the_field_with_speed(example):
    est, demos = example
    model = est.model_
    q = np.concatenate(demos.x)
    lo, hi = q.min(axis=0), q.max(axis=0)
    rng = np.random.default_rng(5)
    states = np.r_[q[::10], lo + (hi - lo) * rng.random((5000, model.n))]
    sigma = model.speed_factor(states)
    assert sigma.min() >= 1.0
    v = model.V(states)
    grad_f = np.einsum("mi,mi->m", model.dV(states), model.f(states))
    grad_f_lpv = np.einsum("mi,mi->m", model.dV(states),
                           model.f_lpv_scaled(model.scaling.to_scaled(states)) * model.scaling.scale)
    # V̇ = σ ∇V·f (residual), and both the LPV-DS and σ f satisfy V̇ + ξV ≤ 0
    np.testing.assert_allclose(grad_f, sigma * grad_f_lpv, rtol=1e-10, atol=1e-14)
    assert np.max((grad_f_lpv + model.xi * v) / v) <= TOLERANCE
    assert np.max((grad_f + model.xi * v) / v) <= TOLERANCE
    assert np.nanmax(vdot_ratio(model, states)) <= TOLERANCE


def test_default_rollouts_converge_within_1_2_times_each_demo(example):
    from lpvds.evaluation import score_rollouts
    from lpvds.metrics import time_to_converge
    est, demos = example
    scores = score_rollouts(est.model_, demos)
    demo_s = np.array([time_to_converge(t - t[0], x, demos.target) for t, x in zip(demos.t, demos.x)])
    ratio = np.array(scores.time_to_converge) / demo_s
    assert scores.converged == 1.0
    assert np.isfinite(ratio).all() and ratio.max() <= 1.2, ratio
    # without σ the same LPV-DS is slower than that (the factor does the work)
    assert est.speed_fit_.summary()["ratio_before"] > 1.2


# -- file ---------------------------------------------------------------------------------------


def _arrays(path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def test_round_trip_keeps_the_speed_factor(example, tmp_path):
    model = example[0].model_
    back = Model.load(model.save(tmp_path / "m.npz"))
    assert back.speed is not None
    assert (back.speed.lo, back.speed.hi) == (model.speed.lo, model.speed.hi)
    np.testing.assert_array_equal(back.speed.pace, model.speed.pace)
    q = np.concatenate(example[1].x)[::50]
    np.testing.assert_array_equal(back.f(q), model.f(q))
    np.testing.assert_array_equal(back.f(q[0]), model.f(q[0]))


def test_file_without_speed_factor_loads_with_sigma_one(example, tmp_path):
    """Model files written before the speed factor (no speed.* arrays) load and give σ ≡ 1."""
    model = example[0].model_
    path = model.save(tmp_path / "m.npz")
    old = {k: v for k, v in _arrays(path).items() if not k.startswith("speed.")}
    np.savez(tmp_path / "old.npz", **old)
    back = Model.load(tmp_path / "old.npz")
    assert back.speed is None
    q = np.concatenate(example[1].x)[::50]
    np.testing.assert_array_equal(back.speed_factor(q), np.ones(len(q)))
    x = model.scaling.to_scaled(q)
    np.testing.assert_allclose(back.f(q), model.f_lpv_scaled(x) * model.scaling.scale, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(back.f(q[:3]), model.f_lpv_scaled(x[:3]) * model.scaling.scale, rtol=1e-12, atol=1e-15)
    assert check(back, q, n_samples=1000).certified


@pytest.mark.parametrize("field,value", [("speed.pace", np.ones((2, 3))), ("speed.range", np.array([1.0])),
                                         ("speed.pace", np.array([1.0, np.nan, 1.0])), ("speed.peak", np.array([0.0])),
                                         ("speed.peak", np.array([np.inf])), ("speed.peak", np.ones(2))])
def test_malformed_speed_arrays_are_named(example, tmp_path, field, value):
    path = example[0].model_.save(tmp_path / "m.npz")
    a = _arrays(path)
    a[field] = value
    np.savez(tmp_path / "bad.npz", **a)
    with pytest.raises(ModelFileError, match=field.replace(".", r"\.")):
        Model.load(tmp_path / "bad.npz")


def test_half_a_speed_factor_is_refused(example, tmp_path):
    path = example[0].model_.save(tmp_path / "m.npz")
    a = {k: v for k, v in _arrays(path).items() if k != "speed.range"}
    np.savez(tmp_path / "bad.npz", **a)
    with pytest.raises(ModelFileError, match="speed.range"):
        Model.load(tmp_path / "bad.npz")


@pytest.mark.parametrize("pace_max", [1.05, 1.0 + 1e-9])
def test_certificate_fails_when_sigma_below_one_is_written(example, tmp_path, pace_max):
    """A pace coefficient above 1 (σ < 1 somewhere) written into the file: loaded, then refused by the check."""
    model, demos = example[0].model_, example[1]
    a = _arrays(model.save(tmp_path / "m.npz"))
    pace = a["speed.pace"].copy()
    pace.flat[np.argmax(pace)] = pace_max
    a["speed.pace"] = pace
    np.savez(tmp_path / "slow.npz", **a)
    bad = Model.load(tmp_path / "slow.npz")
    cert = check(bad, np.concatenate(demos.x), n_samples=2000)
    assert not cert.certified
    assert any(f.startswith("speed factor") for f in cert.failures), cert.failures
    assert cert.speed_min == pytest.approx(1.0 / pace_max) and cert.speed_min < 1.0


def test_certificate_fails_on_a_non_positive_pace(example):
    bad = copy.deepcopy(example[0].model_)
    pace = bad.speed.pace.copy()
    pace[0] = 0.0
    bad.speed = replace(bad.speed, pace=pace)
    cert = check(bad, np.concatenate(example[1].x), n_samples=0)
    assert not cert.certified and any("speed factor" in f for f in cert.failures)
    assert cert.speed_min == 0.0                           # finite: the check's JSON stays valid


# -- command line -------------------------------------------------------------------------------


README_COMMANDS = ["lpvds learn openbox.npz --out model.npz",
                   "lpvds learn openbox.npz --out model-off.npz --speed off"]


def test_readme_commands_speed_on_and_off(tmp_path):
    """The README's two commands, exactly as typed, in a folder holding a copy of the example."""
    import shutil
    shutil.copy(OPENBOX, tmp_path / "openbox.npz")
    for cmd in README_COMMANDS:
        r = subprocess.run([sys.executable, "-m", "lpvds.cli", *cmd.split()[1:]], capture_output=True, text=True,
                           cwd=tmp_path, timeout=180)
        assert r.returncode == 0, (cmd, r.stderr)
    on, off = Model.load(tmp_path / "model.npz"), Model.load(tmp_path / "model-off.npz")
    assert on.speed is not None and on.provenance["speed"]["ratio_after"] <= 1.2
    assert off.speed is None and off.provenance["speed"] is None
    assert not any(k.startswith("speed.") for k in _arrays(tmp_path / "model-off.npz"))
    assert on.certified and off.certified


def test_speed_factor_never_makes_the_velocity_error_useless(small_demos):
    """limit_speed pulls σ toward 1 until σf's velocity error is within max(3×, +0.2) of f's and ≤ 1;
    here a speed factor of 10 everywhere (pace 0.1) must be pulled back, and σ ≥ 1 kept."""
    from lpvds.learner import LPVDS, limit_speed
    from lpvds.metrics import relative_error
    from lpvds.preprocessing import training_set
    from lpvds.speed import SpeedFactor
    est = LPVDS(layout="per-joint", n_components=2, check_samples=500, speed=False).fit_demos(small_demos)
    model, ts = est.model_, training_set(small_demos)
    fast = SpeedFactor(-10.0, 2.0, np.full(5, 0.1))
    kept = limit_speed(fast, model, ts)
    f = model.f_lpv_scaled(ts.x) * ts.scaling.scale
    q_dot = ts.x_dot * ts.scaling.scale
    base = relative_error(q_dot, f)
    assert relative_error(q_dot, fast(model.V_scaled(ts.x))[:, None] * f) > 1.0   # useless as fitted
    if kept is not None:
        assert kept.pace.min() > 0 and kept.pace.max() <= 1.0                       # σ ≥ 1 still
        err = relative_error(q_dot, kept(model.V_scaled(ts.x))[:, None] * f)
        assert err <= min(1.0, max(3 * base, base + 0.2)) + 1e-12
    assert limit_speed(SpeedFactor(-10.0, 2.0, np.ones(5)), model, ts).s_max == 1.0  # σ ≡ 1 is kept as it is


def test_the_gate_lets_rollouts_from_different_starts_keep_their_own_pace():
    """f = −x; demo A (from (3, 0)) moves as f does, demo B (from (0, 3)) twice as fast. They pass the
    same levels of V, so a σ of V alone that brings B within 1.1× of its time speeds A up as well; the
    gate (γ separating the two paths) keeps each near its own demo's time."""
    from lpvds.speed import SpeedSettings, _rollouts
    t = np.arange(0.0, 12.0, 0.005)
    demos_x = [np.outer(np.exp(-t), [3.0, 0.0]), np.outer(np.exp(-2 * t), [0.0, 3.0])]
    demos_v = [-x for x in demos_x[:1]] + [-2 * demos_x[1]]
    fit_with = _rollouts(lambda x: -x, lambda x: np.sum(x * x, axis=1), demos_x, [t, t], np.ones(2),
                         SpeedSettings(), demos_v)             # f's rollouts once, then one fit per gate size
    ratios = {}
    for k in (1, 6):
        fit = fit_with(k, "state")(SpeedSettings().velocity)
        assert fit.speed.pace.min() > 0 and fit.speed.pace.max() <= 1.0                  # σ ≥ 1
        ratios[k] = fit.fitted_s / fit.demo_s
        assert ratios[k].max() <= 1.1 + 1e-6
        np.testing.assert_allclose(fit.ratio(fit.speed), ratios[k].max(), rtol=1e-9)   # the same times
    assert ratios[1].min() < 0.8                           # V alone: A re-timed well below its own time
    assert ratios[6].min() > 0.9                           # gated: each within 10 % of its demo


# -- the fit: peak rows, the velocity term and its guard, the gate on the rollouts -------------------


def _two_paths(fast_b: float = 2.0, curve_b: bool = False):
    """f = −x in 2-D (V = ‖x‖²); demo A from (3, 0) moves as f does, demo B from (0, 3) ``fast_b``
    times as fast (along the y axis, as f's rollout from there, or curving to the diagonal and in:
    then f's rollout from B's start runs down the y axis, away from both demos)."""
    t = np.arange(0.0, 12.0, 0.005)
    a = np.outer(np.exp(-t), [3.0, 0.0])
    phi = (np.pi / 4) * (1 - np.exp(-4 * t)) if curve_b else np.zeros_like(t)
    b = 3.0 * np.exp(-fast_b * t)[:, None] * np.c_[np.sin(phi), np.cos(phi)]
    return [a, b], [t, t], [np.gradient(a, t, axis=0), np.gradient(b, t, axis=0)]


def _f(x):
    return -x


def _v(x):
    return np.sum(x * x, axis=1)


def _velocity_error(speed, xs, vs) -> float:
    from lpvds.metrics import relative_error
    x, v = np.concatenate(xs), np.concatenate(vs)
    return relative_error(v, speed(_v(x), x)[:, None] * _f(x))


def test_peak_rows_hold_at_every_sampled_rollout_state():
    """s never drives a rollout faster than the demonstrated peak (σ‖f‖ ≤ peak, or σ ≤ 1 + peak_slack
    where f alone is faster), checked at f's rollout states, including a gated fit whose γ_k are
    fractional there (where a bound per coefficient guessed from γ_k ≥ 0.2 does not hold)."""
    from lpvds.speed import SpeedSettings, _integrate, _rollouts
    xs, ts, vs = _two_paths(fast_b=3.0, curve_b=True)
    peak = max(float(np.linalg.norm(v, axis=1).max()) for v in vs)
    st = SpeedSettings()
    _, y = _integrate(_f, np.array([x[0] for x in xs]), np.ones(2), st.tol, 60.0, st.rtol, 0.01)
    states = y.reshape(-1, 2)
    states = states[np.linalg.norm(states, axis=1) > st.tol]
    speed_f = np.linalg.norm(_f(states), axis=1)
    for k in (1, 6):
        fit = _rollouts(_f, _v, xs, ts, np.ones(2), st, vs)(k, "state")(st.velocity)
        assert fit.speed is not None and fit.speed.pace.max() <= 1.0 and fit.speed.pace.min() > 0   # σ ≥ 1
        sigma = fit.speed(_v(states), states)
        cap = np.where(speed_f < peak, peak / speed_f, 1.0) * (1 + st.peak_slack)
        assert np.all(sigma <= np.maximum(cap, 1.0) * 1.02), (k, float(np.max(sigma / cap)))
        assert np.max(sigma * speed_f) <= peak * (1 + st.peak_slack) * 1.02
        assert sigma.max() > 1.5                                   # and the factor does speed B up


def test_velocity_term_lowers_the_error_at_the_demo_states_and_the_guard_keeps_the_factor():
    """K = 1 (s of V alone) cannot give A (as fast as f) and B (twice as fast) each its pace: bringing
    B within target_ratio speeds A's states up too. The velocity term keeps that cost low, and
    fit_speed raises its weight until a guard on the velocity error keeps the factor as fitted."""
    from lpvds.speed import SpeedSettings, _rollouts, fit_speed
    xs, ts, vs = _two_paths()
    st = SpeedSettings(gate_components=1, velocity=1e-3)
    problem = _rollouts(_f, _v, xs, ts, np.ones(2), st, vs)(1, None)
    fits = {w: problem(w) for w in (0.0, 1e-3, 1.0)}
    errors = {w: _velocity_error(fit.speed, xs, vs) for w, fit in fits.items()}
    assert errors[1.0] < errors[1e-3] < errors[0.0]
    for fit in fits.values():                                     # the timing holds at every weight
        assert fit.ratio(fit.speed) <= st.target_ratio + 1e-6
    bound = 0.5 * (errors[1e-3] + errors[1.0])                   # a guard the first weight fails
    seen = []

    def guard(speed):
        seen.append(speed)
        return speed if speed is None or _velocity_error(speed, xs, vs) <= bound else None

    fit, kept = fit_speed(_f, _v, xs, ts, np.ones(2), st, vs, limit=guard)
    assert len(seen) > 1 and seen[0] is not kept                  # the first weight was refused
    assert kept is fit.speed and kept is not None                 # then one kept as fitted, not pulled
    assert _velocity_error(kept, xs, vs) <= bound
    assert fit.ratio(kept) <= st.target_ratio + 1e-6
    assert kept.pace.min() > 0 and kept.pace.max() <= 1.0         # σ ≥ 1


def test_gate_on_the_rollouts_speeds_up_a_rollout_that_leaves_the_demos_alone():
    """f's rollout from B's start runs down the y axis, away from both demos, and needs σ ≈ 2 there;
    the gate, fitted on the rollouts too, has a component of its own there, so A's states (where f
    is right) keep σ = 1 and B's rollout is brought within target_ratio of its demo. A gate on the
    demo states alone gives that stretch to a demo's component and speeds A up with it."""
    from lpvds.speed import SpeedSettings, _rollouts
    xs, ts, vs = _two_paths(curve_b=True)
    r = np.linspace(0.3, 2.5, 50)
    y_axis, x_axis = np.c_[np.zeros_like(r), r], np.c_[r, np.zeros_like(r)]   # B's rollout; A (demo = rollout)
    errors = {}
    for on in (True, False):
        st = SpeedSettings(gate_on_rollouts=on)
        fit = _rollouts(_f, _v, xs, ts, np.ones(2), st, vs)(6, "state")(st.velocity)
        errors[on] = _velocity_error(fit.speed, xs[:1], vs[:1])              # on A's states
        if not on:
            continue
        ratio = fit.fitted_s / fit.demo_s
        assert fit.base_s[1] / fit.demo_s[1] > 1.8 and ratio[1] <= st.target_ratio + 1e-6
        assert ratio[0] > 0.8                  # A re-timed only near the target, where every path meets
        g_roll, g_demos = fit.speed.gate.gamma(y_axis), fit.speed.gate.gamma(np.concatenate(xs))
        own = np.argmax(g_roll.mean(axis=0))
        assert g_roll[:, own].mean() > 0.5 and np.quantile(g_demos[:, own], 0.9) < 0.1
        assert fit.speed(_v(y_axis), y_axis).min() > 1.8
        assert fit.speed(_v(x_axis), x_axis).max() < 1.05
    assert errors[True] < 0.01 < errors[False]


def _slow_y(x):
    """f = −diag(1, 0.1) x: along y the field decays 10× slower (V = ‖x‖²: r = 2 on x, 0.2 on y)."""
    return -x * np.array([1.0, 0.1])


def _slow_y_rate(x):
    return decay_rate(_v(x), np.sum(2 * x * _slow_y(x), axis=1))


def test_gate_on_the_decay_rate_speeds_up_only_where_f_creeps():
    """Demo A (from (3, 0)) moves as f does; demo B (from (0, 3)) down the y axis 5× faster than f.
    They pass the same levels of V, so σ of V alone cannot speed B up without A. Gated on f's decay
    rate, σ ≈ 5 where f creeps (the y axis, r = 0.2) and ≈ 1 where f moves as demonstrated (r = 2):
    both within target_ratio of their demo, A's velocities untouched, and fit_speed keeps that one."""
    from lpvds.speed import SpeedSettings, _rollouts, fit_speed
    t = np.arange(0.0, 20.0, 0.005)
    xs = [np.outer(np.exp(-t), [3.0, 0.0]), np.outer(np.exp(-0.5 * t), [0.0, 3.0])]
    vs = [-xs[0], -0.5 * xs[1]]
    st = SpeedSettings()
    fit = _rollouts(_slow_y, _v, xs, [t, t], np.ones(2), st, vs, _slow_y_rate)(12, "rate")(st.velocity)
    assert fit.speed.rate is not None and fit.speed.pace.min() > 0 and fit.speed.pace.max() <= 1.0
    assert fit.base_s[1] / fit.demo_s[1] > 4.0                       # f alone: B's rollout 5× too slow
    assert fit.ratio(fit.speed) <= st.target_ratio + 1e-6
    r = np.linspace(0.05, 3.0, 60)
    on_x, on_y = np.c_[r, np.zeros_like(r)], np.c_[np.zeros_like(r), r]
    assert fit.speed(_v(on_x), on_x, _slow_y_rate(on_x)).max() < 1.05
    assert fit.speed(_v(on_y), on_y, _slow_y_rate(on_y)).min() > 3.0
    assert fit.velocity_error(fit.speed) < 0.01
    _, kept = fit_speed(_slow_y, _v, xs, [t, t], np.ones(2), st, vs, rate=_slow_y_rate)
    assert kept is not None and kept.rate is not None                # V alone cannot: the rate's gate is kept
    x_a = xs[0][::20]
    sigma_a = kept(_v(x_a), x_a, _slow_y_rate(x_a))
    assert sigma_a.max() < 1.1


def _creeping_y(x):
    """f = −diag(1, 0.04) x: along y the field decays 25× slower than along x."""
    return -x * np.array([1.0, 0.04])


def _creeping_y_rate(x):
    return decay_rate(_v(x), np.sum(2 * x * _creeping_y(x), axis=1))


def test_the_bound_is_raised_where_ten_cannot_bring_a_creeping_rollout_in_time():
    """Demo B (down the y axis) moves 25× faster than f there, which no σ ≤ 10 can make up; the fit
    then tries σ ≤ 100 on the same rollouts and keeps that factor: within the target, σ ≥ 1 (every pace in
    (0, 1]) and at most 100. A bound the caller sets is never raised."""
    from lpvds.speed import SpeedSettings, fit_speed
    t = np.arange(0.0, 20.0, 0.005)
    xs = [np.outer(np.exp(-t), [3.0, 0.0]), np.outer(np.exp(-t), [0.0, 3.0])]
    vs = [-xs[0], -xs[1]]
    args = (_creeping_y, _v, xs, [t, t], np.ones(2))
    fixed, kept_fixed = fit_speed(*args, SpeedSettings(relaxed=((S_MAX, PEAK_RELAXED),)), vs, rate=_creeping_y_rate)
    assert fixed.ratio(kept_fixed) > 1.5 and (kept_fixed is None or kept_fixed.s_max <= S_MAX * (1 + 1e-9))
    fit, kept = fit_speed(*args, SpeedSettings(), vs, rate=_creeping_y_rate)
    assert fit.base_s[1] / fit.demo_s[1] > 10.0                   # f alone: B's rollout > 10× too slow
    assert kept is not None and fit.ratio(kept) <= SpeedSettings().target_ratio + 0.01
    assert S_MAX < kept.s_max <= S_MAX_RAISED * (1 + 1e-9) and kept.pace.max() <= 1.0 and kept.pace.min() > 0
    assert fit.velocity_error(kept) < fixed.velocity_error(kept_fixed)


def test_the_peak_bound_is_relaxed_where_no_bound_on_sigma_can_bring_a_long_path_in_time():
    """f spirals in (3 rad/s of turn against 0.2 /s of decay): its path from the demo's start is ~15×
    the demo's straight one, so at the demonstrated peak speed no σ brings it in within the target,
    σ ≤ 10 (1.5×) or σ ≤ 100 (1.3×); allowed PEAK_RELAXED = 1.2× the peak (never more), it comes in
    faster (1.22×), σ ≥ 1 throughout."""
    from lpvds.speed import SpeedSettings, fit_speed
    A = np.array([[-0.2, -3.0], [3.0, -0.2]])

    def spiral(x):
        return x @ A.T

    def rate(x):
        return decay_rate(_v(x), np.sum(2 * x * spiral(x), axis=1))
    t = np.arange(0.0, 20.0, 0.005)
    xs = [np.outer(np.exp(-t), [3.0, 0.0])]
    args = (spiral, _v, xs, [t], np.ones(2))
    ratios = [fit.ratio(kept) for fit, kept in (fit_speed(*args, SpeedSettings(relaxed=rel), [-xs[0]], rate=rate)
                                                for rel in ((), ((S_MAX_RAISED, 1.0),)))]
    fit, kept = fit_speed(*args, SpeedSettings(), [-xs[0]], rate=rate)
    assert ratios[0] > ratios[1] > fit.ratio(kept) > SpeedSettings().target_ratio   # 1.2× the peak is not enough
    assert fit.bounds[1] == PEAK_RELAXED == 1.2 and kept.pace.max() <= 1.0 and kept.pace.min() > 0


def test_a_near_miss_is_replaced_only_by_a_fit_as_faithful():
    """A fit under relaxed bounds replaces the kept one when it ranks better (within the target, else
    brisker); where the kept one misses by little (≤ near_miss), only if it changes f no more."""
    from lpvds.speed import SpeedFit, SpeedSettings, _replaces
    st = SpeedSettings()

    def fitted(ratio, error):      # σ ≡ 1 whose rollout takes ``ratio`` × its demo's time
        return SpeedFit(None, np.array([ratio]), np.array([1.0]), np.array([ratio]),
                        velocity_error=lambda speed: error), None
    assert _replaces(fitted(1.10, 0.02), fitted(1.62, 0.16), st)          # far off: the brisker wins
    assert _replaces(fitted(1.15, 0.17), fitted(1.23, 0.21), st)
    assert _replaces(fitted(1.10, 0.30), fitted(1.30, 0.20), st)
    assert not _replaces(fitted(1.10, 0.31), fitted(1.114, 0.20), st)    # a near miss, kept: more faithful
    assert _replaces(fitted(1.10, 0.019), fitted(1.146, 0.17), st)
    assert not _replaces(fitted(1.20, 0.01), fitted(1.15, 0.20), st)     # never a worse rank


def test_a_factor_that_changes_f_far_more_than_its_own_error_is_unfaithful():
    """Within the target, a factor is tried under the relaxed bounds too when σf's velocity error at the
    demo states exceeds 2 × f's + 0.01 (Baxter's monolithic f 0.018: σf 0.071 is, 0.030 is not)."""
    from lpvds.speed import SpeedFactor, SpeedFit, SpeedSettings, _unfaithful
    factor = SpeedFactor(0.0, 1.0, np.full(3, 0.5))

    def fitted(error_f, error_sigma):
        return SpeedFit(factor, np.array([3.0]), np.array([1.0]), np.array([1.1]),
                        velocity_error=lambda speed: error_f if speed is None else error_sigma), factor
    st = SpeedSettings()
    assert _unfaithful(fitted(0.018, 0.071), st) and not _unfaithful(fitted(0.018, 0.030), st)
    assert not _unfaithful(fitted(0.0015, 0.004), st)                    # tiny either way: the slack
    assert not _unfaithful((fitted(0.018, 0.071)[0], None), st)          # σ ≡ 1 changes nothing


@pytest.fixture(scope="module")
def xarm7():
    """The generated xArm7 pour recording (`lpvds record-demos xarm7 pour`'s defaults: 9 demos, seed 0)."""
    pytest.importorskip("pinocchio")
    import tempfile
    from pathlib import Path

    from lpvds.data import load_demos
    from lpvds.runtime.recordings import write_recording
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "xarm7-pour"
        write_recording("xarm7", "pour", out, n_demos=9, seed=0)
        yield load_demos(out)


def test_monolithic_xarm7_rollouts_within_1_2_times_each_demo(xarm7):
    """The case the guard used to limit (1.37): every rollout of the default monolithic model reaches
    its demo's radius (1e-3 rad, or where the demo ends) within 1.2× the demo's own time, certified."""
    from lpvds import LPVDS
    from lpvds.metrics import time_to_converge
    from lpvds.rollout import rollout
    demos = xarm7
    est = LPVDS("monolithic", "monolithic").fit_demos(demos)
    assert est.certificate_.certified and est.model_.speed is not None
    assert est.model_.speed.pace.max() <= 1.0 and est.model_.speed.pace.min() > 0
    assert not est.model_.provenance["speed"]["limited_by_fit"]         # the guard kept it as fitted
    radius = [max(1e-3, float(np.linalg.norm(x[-1] - demos.target)) * (1 + 1e-9)) for x in demos.x]
    demo_s = np.array([time_to_converge(t - t[0], x, demos.target, r) for t, x, r in zip(demos.t, demos.x, radius)])
    runs = rollout(est.model_.f, np.array([x[0] for x in demos.x]), demos.target, t_max=60.0, dt=2e-3, tol=1e-3)
    roll_s = np.array([time_to_converge(run.t, run.q, demos.target, r) for run, r in zip(runs, radius)])
    ratio = roll_s / demo_s
    assert np.isfinite(ratio).all() and ratio.max() <= 1.2, ratio
    # the fit's prediction (along f's rollouts, re-timed) is what the rollouts of σ f do
    np.testing.assert_allclose(est.speed_fit_.ratio(est.model_.speed), ratio.max(), atol=0.03)


README_XARM7 = ["lpvds record-demos xarm7 pour --out xarm7-pour",
                "lpvds learn xarm7-pour --robot xarm7 --layout monolithic --method monolithic --out xarm7.npz --json"]


def test_readme_commands_xarm7_monolithic_is_brisk_and_certified(tmp_path):
    """The README's two commands, exactly as typed: the generated xArm7 recording, learned monolithic,
    certified, the speed factor kept as fitted and predicting every rollout within 1.12× its demo."""
    pytest.importorskip("pinocchio")
    import json
    out = None
    for cmd in README_XARM7:
        r = subprocess.run([sys.executable, "-m", "lpvds.cli", *cmd.split()[1:]], check=False, capture_output=True,
                           text=True, cwd=tmp_path, timeout=300)
        assert r.returncode == 0, (cmd, r.stderr)
        out = r.stdout
    learned = json.loads(out)
    assert learned["certified"] and learned["exact"]
    assert learned["speed"]["ratio_before"] > 1.2 and learned["speed"]["ratio_after"] <= 1.12
    assert not learned["speed"]["limited_by_fit"] and learned["speed"]["s_min"] >= 1.0
    assert Model.load(tmp_path / "xarm7.npz").certified


def test_the_learn_output_says_when_the_bounds_were_relaxed():
    """`lpvds learn` prints the bounds a factor was fitted under when they are not σ ≤ 10 at the peak."""
    from lpvds.cli.learn import speed_line
    sp = {"s_min": 1.0, "s_max": 9.5, "ratio_before": 3.0, "ratio_after": 1.1, "gate_components": 12, "gate": "rate",
          "bound": S_MAX, "peak_ratio": 1.0}
    assert "relaxed" not in speed_line(sp, True)
    line = speed_line({**sp, "s_max": 60.0, "bound": S_MAX_RAISED, "peak_ratio": PEAK_RELAXED}, True)
    assert "relaxed bounds, σ ≤ 100, rollouts up to 1.2 × the demonstrated peak speed" in line
    assert "σ ≤ 100 (σ ≤ 10 missed" in speed_line({**sp, "s_max": 60.0, "bound": S_MAX_RAISED}, True)
