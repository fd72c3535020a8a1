"""Tests of lpvds.learner: every method on the small demos, the scikit-learn style interface, and
(slow) the per-joint composition against the monolithic baseline on the Panda data."""

from __future__ import annotations

import numpy as np
import pytest

from lpvds.certificate import check
from lpvds.data import load_demos
from lpvds.errors import DataError, NotFittedError
from lpvds.layout import per_joint
from lpvds.learner import METHODS, LPVDS, LocalSubsystems
from lpvds.negotiation import RoundReport

KW = dict(n_components=2, check_samples=2000)


@pytest.fixture(scope="module")
def fitted(small_demos, learned):
    """One fitted learner per method on the 3-D demos (compositional is the shared one)."""
    out = {"compositional": learned}
    for method in METHODS[1:]:
        out[method] = LPVDS(layout="per-joint", method=method, **KW).fit_demos(small_demos)
    return out


def test_methods_listed():
    assert METHODS == ("compositional", "monolithic", "coupled", "lstsq")


@pytest.mark.parametrize("method", ["compositional", "monolithic", "coupled"])
def test_certified_methods(fitted, small_demos, method):
    lr = fitted[method]
    assert lr.certificate_.certified, lr.certificate_.failures
    assert lr.model_.certified
    assert 0 <= lr.fit_rel_error_ < 1 and np.isfinite(lr.mse_)
    # the stored certificate is the check's, independently recomputed here
    again = check(lr.model_, np.concatenate(small_demos.x), n_samples=2000, seed=1)
    assert again.certified, again.failures


def test_layouts_per_method(fitted):
    assert fitted["compositional"].layout_ == per_joint(3)
    assert fitted["coupled"].layout_ == per_joint(3)
    assert len(fitted["monolithic"].layout_.subsystems) == 1
    assert len(fitted["lstsq"].layout_.subsystems) == 1


def test_lstsq_is_the_floor_of_its_model_class(fitted):
    """lstsq fits the monolithic model class unconstrained: no certified monolithic fit beats it."""
    floor = fitted["lstsq"].fit_rel_error_
    assert np.isfinite(floor) and floor < 1
    mono = fitted["monolithic"].fit_rel_error_
    assert floor <= mono * (1 + 1e-6) + 1e-12
    for method in ("compositional", "monolithic", "coupled"):
        assert np.isfinite(fitted[method].fit_rel_error_) and fitted[method].fit_rel_error_ < 1


def test_per_joint_least_squares_is_the_floor_of_compositional(small_demos):
    """The per-joint model class has its own floor: every certified subsystem fit lies above it."""
    backend = LocalSubsystems()
    try:
        lr = LPVDS(layout="per-joint", backend=backend, **KW).fit_demos(small_demos)
        for sv, sol in zip(backend.solvers, lr.solutions_):
            assert sv.least_squares().fit <= sol.fit + 1e-12 * (1 + sol.fit)
    finally:
        backend.close()


def test_rounds_for_compositional(fitted):
    rounds = fitted["compositional"].rounds_
    assert rounds and all(isinstance(r, RoundReport) for r in rounds)
    assert [r.round for r in rounds] == sorted(r.round for r in rounds)
    assert any(r.certified_fit is not None for r in rounds)
    assert fitted["coupled"].rounds_ == [] and fitted["monolithic"].rounds_ == []


def test_on_round_callback(small_demos):
    seen = []
    lr = LPVDS(layout="per-joint", on_round=seen.append, max_rounds=2, **KW).fit_demos(small_demos)
    assert seen == lr.rounds_ and seen


def test_timings_and_provenance(fitted, small_demos):
    lr = fitted["compositional"]
    t = lr.timings_
    assert min(t.imports_s, t.data_s, t.mixtures_s, t.solves_s, t.composition_s, t.check_s, t.speed_s) >= 0
    assert t.speed_s <= t.composition_s      # the speed factor is a part of the composition stage
    assert lr.model_.provenance["method"] == "compositional"
    # the recorded fit is the model's own: Σ‖q̇ − f(q)‖² / Σ‖q̇‖² recomputed here on the demos
    # (all 4 × 301 samples are training samples: fewer than max_points)
    q, q_dot = np.concatenate(small_demos.x), np.concatenate(small_demos.x_dot)
    assert lr.model_.provenance["samples"] == len(q)
    recomputed = np.sum((q_dot - lr.model_.f(q)) ** 2) / np.sum(q_dot ** 2)
    assert lr.model_.provenance["fit_rel_error"] == pytest.approx(recomputed, rel=1e-9)


def test_predict(fitted, small_demos):
    lr = fitted["compositional"]
    q = small_demos.x[0]
    np.testing.assert_array_equal(lr.predict(q), lr.model_.f(q))
    assert lr.predict(q).shape == q.shape


def test_predict_before_fit():
    with pytest.raises(NotFittedError, match="not fitted"):
        LPVDS().predict(np.zeros((2, 3)))
    assert issubclass(NotFittedError, AttributeError)


def test_fit_on_samples(small_demos):
    X, X_dot = np.concatenate(small_demos.x), np.concatenate(small_demos.x_dot)
    lr = LPVDS(layout="per-joint", **KW).fit(X, X_dot)
    assert lr.certificate_.certified, lr.certificate_.failures
    assert lr.predict(X[:5]).shape == (5, 3)
    assert 0 <= lr.fit_rel_error_ < 1
    np.testing.assert_array_equal(lr.model_.target, np.zeros(3))


def test_fit_on_samples_rejects_bad_arrays(small_demos):
    X, X_dot = np.concatenate(small_demos.x), np.concatenate(small_demos.x_dot)
    with pytest.raises(DataError):
        LPVDS(**KW).fit(X[0], X_dot[0])              # 1-D
    with pytest.raises(DataError):
        LPVDS(**KW).fit(X, X_dot[:, :2])             # shapes differ
    bad = X_dot.copy()
    bad[3, 1] = np.nan
    with pytest.raises(DataError):
        LPVDS(**KW).fit(X, bad)


def test_unknown_method(small_demos):
    with pytest.raises(ValueError, match="method"):
        LPVDS(method="magic", **KW).fit_demos(small_demos)


def test_layout_of_the_wrong_size(small_demos):
    with pytest.raises(DataError):
        LPVDS(layout=per_joint(4), **KW).fit_demos(small_demos)


def test_grouped_layout_4d(small_demos_4d):
    lr = LPVDS(layout="groups=[[0,1],[2,3]]", **KW).fit_demos(small_demos_4d)
    assert lr.certificate_.certified, lr.certificate_.failures
    assert len(lr.model_.parts) == 2 and 0 <= lr.fit_rel_error_ < 1


@pytest.mark.slow
def test_panda_per_joint_against_monolithic(panda_path):
    demos = load_demos(panda_path)
    comp = LPVDS(layout="per-joint", check_samples=20_000).fit_demos(demos)
    mono = LPVDS(method="monolithic", check_samples=20_000).fit_demos(demos)
    assert comp.certificate_.certified, comp.certificate_.failures
    assert mono.certificate_.certified, mono.certificate_.failures
    # the model classes compared: f alone (σ ≡ 1); the speed factor fitted after f trades fit for
    # timing, and by more at per-joint (README: 0.119 → 0.158) than monolithic (0.089 → 0.090)
    assert comp.fit_rel_error_lpv_ <= 1.5 * mono.fit_rel_error_lpv_


def test_local_backend_serialises_requests_of_one_subsystem(small_demos):
    """A round asks the same subsystem twice (certify + propose): answers match solving one by one."""
    from lpvds.composition import BudgetProjection, small_gain_budgets
    from lpvds.layout import per_joint
    from lpvds.learner import LocalSubsystems, subsystem_slices
    from lpvds.negotiation import SolveRequest
    from lpvds.preprocessing import training_set
    from lpvds.subsystem import SolverSettings

    layout = per_joint(3)
    slices = subsystem_slices(layout, training_set(small_demos))
    budgets = BudgetProjection(layout)(small_gain_budgets(layout, 0.1))
    backend = LocalSubsystems(threads=2)
    backend.start(slices, SolverSettings(n_components=2))
    try:
        requests = [SolveRequest(i, 0, b, b) for i, b in enumerate(budgets)]
        requests += [SolveRequest(i, 0, b, None) for i, b in enumerate(budgets)]
        answers = backend(requests * 3)
        for r, a in zip(requests * 3, answers):
            alone = backend.solvers[r.subsystem].solve(r.center, r.P, r.cap)
            assert abs(a.fit - alone.fit) <= 1e-7 * max(1.0, alone.fit)
            np.testing.assert_allclose(a.D, alone.D, atol=1e-6)
    finally:
        backend.close()


class _RemoteOnly:
    """A backend seen only through the protocol (start, __call__, close), like ZenohSubsystems: no
    solvers in this process. The whole-problem methods must not need it."""

    def start(self, *a, **k):
        raise AssertionError("coupled and lstsq solve every subsystem together, in this process")

    __call__ = start

    def close(self):
        pass


@pytest.mark.parametrize("method", ["coupled", "lstsq"])
def test_whole_problem_methods_never_go_through_a_remote_backend(small_demos, method):
    est = LPVDS("per-joint", method, n_components=2, check_samples=500, speed=False, backend=_RemoteOnly())
    est.fit_demos(small_demos)
    assert len(est.solutions_) == len(est.layout_.subsystems) and est.model_.provenance["box"]


def test_a_subsystem_whose_sdp_stalls_falls_back_to_one_subsystem(small_demos):
    """A subsystem SDP that stalls after lpvds.sdp's retries (here: a backend whose multi-subsystem solves
    report a stall, as Clarabel's 'optimal_inaccurate' does) does not fail the fit: the learner falls back
    to one subsystem, says so in ``fallback_``, and certifies; the whole-problem fit is monolithic's."""
    from lpvds.errors import SolverError
    from lpvds.learner import LocalSubsystems

    class Stalling(LocalSubsystems):
        def __call__(self, requests):
            if len(self.solvers) > 1:
                raise SolverError("subsystem fit: solver status 'optimal_inaccurate' is not a certificate",
                                  "optimal_inaccurate")
            return super().__call__(requests)

    backend = Stalling()
    try:
        est = LPVDS("per-joint", n_components=2, check_samples=500, backend=backend).fit_demos(small_demos)
    finally:
        backend.close()
    mono = LPVDS("per-joint", "monolithic", n_components=2, check_samples=500).fit_demos(small_demos)
    assert est.certificate_.certified and len(est.layout_.subsystems) == 1
    assert "optimal_inaccurate" in est.fallback_ and "learned as one subsystem instead" in est.fallback_
    assert est.fit_rel_error_ == pytest.approx(mono.fit_rel_error_, rel=1e-9)
    assert LPVDS("per-joint", n_components=2, check_samples=500).fit_demos(small_demos).fallback_ is None


def test_a_solver_failure_has_its_own_exit_code():
    from lpvds.cli.common import EXIT_SOLVER
    from lpvds.errors import SolverError
    assert SolverError("x").exit_code == EXIT_SOLVER == 5 and issubclass(SolverError, RuntimeError)
