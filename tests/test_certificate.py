"""Tests of lpvds.certificate: a learned model is certified with consistent margins, and planted
faults (an unstable subsystem, μ_i = 0, an indefinite P) are caught and named."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest

from lpvds.certificate import TOLERANCE, Certificate, check, vdot_ratio
from lpvds.composition import composition_matrix
from lpvds.subsystem import lmi_max_eig


@pytest.fixture(scope="module")
def model(learned):
    return learned.model_


@pytest.fixture(scope="module")
def data_q(small_demos):
    return np.concatenate(small_demos.x)


def _planted(model, i=None, **part_changes):
    bad = copy.deepcopy(model)
    if i is not None:
        bad.parts[i] = replace(bad.parts[i], **part_changes)
    return bad


def test_learned_model_is_certified(learned):
    cert = learned.certificate_
    assert isinstance(cert, Certificate)
    assert cert.certified and cert.failures == ()
    assert learned.model_.certified
    assert learned.model_.certificate == cert.to_dict()


def test_stored_margins_are_consistent(learned, model, data_q):
    cert = learned.certificate_
    N = len(model.parts)
    assert len(cert.lmi_max) == N and len(cert.p_min) == N
    assert max(cert.lmi_max) < 0
    assert cert.composition_max <= 0
    assert min(cert.p_min) > 0 and cert.mu_min > 0
    assert cert.vdot_data_max <= TOLERANCE and cert.vdot_sample_max <= TOLERANCE
    assert cert.n_samples == 2000
    expected_margin = min(-max(cert.lmi_max), -cert.composition_max, min(cert.p_min), cert.mu_min,
                          -cert.vdot_data_max, -cert.vdot_sample_max)
    assert cert.margin == pytest.approx(expected_margin, rel=1e-12) and cert.margin > 0
    # recomputed here, from the model's parts
    for part, stored in zip(model.parts, cert.lmi_max):
        assert lmi_max_eig(part.A, part.B, part.P, part.D, model.xi) == pytest.approx(stored, rel=1e-9, abs=1e-12)
        assert np.linalg.eigvalsh(part.P).min() > 0
    comp = composition_matrix(model.layout, [p.D for p in model.parts], model.mu)
    assert np.linalg.eigvalsh(comp).max() == pytest.approx(cert.composition_max, rel=1e-9, abs=1e-12)


def test_check_is_reproducible(model, data_q):
    a = check(model, data_q, n_samples=500, seed=3)
    b = check(model, data_q, n_samples=500, seed=3)
    assert a == b and a.certified


def test_vdot_ratio_nonpositive_in_the_bounding_box(model, data_q):
    rng = np.random.default_rng(123)
    lo, hi = data_q.min(axis=0), data_q.max(axis=0)
    q = lo + (hi - lo) * rng.random((20_000, model.n))
    r = vdot_ratio(model, q)
    assert r.shape == (len(q),) and np.isfinite(r).all()
    assert r.max() <= TOLERANCE
    assert np.isnan(vdot_ratio(model, model.target[None]))[0]  # V = 0 at the target


def test_vdot_ratio_matches_its_definition(model, data_q):
    q = data_q[::50]
    v, dv, f = model.V(q), model.dV(q), model.f(q)
    np.testing.assert_allclose(vdot_ratio(model, q), (np.sum(dv * f, axis=1) + model.xi * v) / v, rtol=1e-12)


@pytest.mark.parametrize("i", [0, 2])
def test_unstable_subsystem_is_caught_and_named(model, data_q, i):
    part = model.parts[i]
    A = np.broadcast_to(np.eye(part.A.shape[1]), part.A.shape).copy()
    cert = check(_planted(model, i, A=A), data_q, n_samples=2000)
    assert not cert.certified and cert.margin < 0
    assert cert.lmi_max[i] >= 0
    lmi_failures = [s for s in cert.failures if "Theorem-2" in s]
    assert lmi_failures and all(s.startswith(f"subsystem {i}:") for s in lmi_failures)


def test_zero_mu_is_caught(model, data_q):
    bad = copy.deepcopy(model)
    bad.mu = np.array(bad.mu, dtype=float)
    bad.mu[0] = 0.0
    cert = check(bad, data_q, n_samples=2000)
    assert not cert.certified
    assert cert.mu_min == 0.0
    assert any("μ" in s for s in cert.failures)


@pytest.mark.parametrize("i", [0, 1])
def test_indefinite_p_is_caught(model, data_q, i):
    cert = check(_planted(model, i, P=-model.parts[i].P), data_q, n_samples=2000)
    assert not cert.certified
    assert cert.p_min[i] < 0
    assert any(s.startswith(f"subsystem {i}: P") for s in cert.failures)


def test_positive_supply_rate_is_caught(model, data_q):
    """D_0 = +I: its own LMI (−D11 block) and the composition both fail."""
    D = np.eye(model.parts[0].D.shape[0])
    cert = check(_planted(model, 0, D=D), data_q, n_samples=2000)
    assert not cert.certified
    assert cert.composition_max > 0
    assert any("composition" in s for s in cert.failures)


def test_wrong_f_is_caught_by_the_decrease_check(model, data_q):
    """A model whose f is replaced by −f (the LMIs still read the stored A, B) fails on V̇."""
    class Flipped:
        def __init__(self, m):
            self._m = m

        def __getattr__(self, name):
            return getattr(self._m, name)

        def f(self, q):
            return -self._m.f(q)

    cert = check(Flipped(model), data_q, n_samples=2000)
    assert not cert.certified
    assert cert.vdot_data_max > 0 and cert.vdot_sample_max > 0
    assert max(cert.lmi_max) < 0  # only the assembled check sees it


def test_check_with_box_and_without_samples(model, data_q):
    lo, hi = data_q.min(axis=0), data_q.max(axis=0)
    cert = check(model, None, n_samples=1000, box=(lo, hi))
    assert cert.certified and cert.n_samples == 1000 and cert.vdot_data_max == -np.inf
    cert = check(model, data_q, n_samples=0)
    assert cert.certified and cert.n_samples == 0 and cert.vdot_sample_max == -np.inf


def test_require_certified_refuses_a_broken_model_naming_why_and_passes_a_good_one():
    """The library's gate before a robot moves: NotCertifiedError (exit 3) with every failure, else the Certificate."""
    from lpvds.certificate import require_certified
    from lpvds.errors import NotCertifiedError
    from lpvds.learner import LPVDS
    from lpvds.data import load_demos
    from lpvds.examples import OPENBOX
    model = LPVDS("monolithic", n_components=2, check_samples=2000, speed=False).fit_demos(load_demos(OPENBOX)).model_
    assert require_certified(model, n_samples=2000, exact=True).certified
    part = model.parts[0]
    bad = replace(model, parts=[replace(part, A=part.A + 5 * np.eye(part.A.shape[1]))])
    with pytest.raises(NotCertifiedError, match="Theorem-2 LMI has eigenvalue") as e:
        require_certified(bad, n_samples=2000)
    assert e.value.exit_code == 3 and e.value.failures
