"""LPVDS as a scikit-learn estimator: sklearn's own check_estimator, each check that cannot apply
listed with its reason, and the property each of those checks guards, tested on velocities that
have the width of the positions (what a dynamical system needs)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from sklearn.base import clone, is_regressor
from sklearn.exceptions import NotFittedError as SklearnNotFittedError
from sklearn.utils.estimator_checks import check_estimator

from lpvds.errors import DataError, LPVDSError, NotFittedError
from lpvds.learner import LPVDS

# small and quick: one component, few sampled states, two rounds, no speed factor
FAST = dict(n_components=1, check_samples=300, max_rounds=2, max_points=300, speed=False)

# sklearn's checks make y of shape (n_samples,) (or (n_samples, 1), or 5 columns for the
# multi-output check) for X of several columns: for a dynamical system X_dot must be the velocity
# of X, of X's width, so each of these stops at LPVDS's shape check. The property each guards is
# tested below on data of the right shape (the test named after the check).
_Y_IS_NOT_A_VELOCITY = "sklearn's y is not of X's width; X_dot of LPVDS must be (see {})"
EXPECTED_FAILED = {name: _Y_IS_NOT_A_VELOCITY.format(test) for name, test in {
    "check_fit_score_takes_y": "test_fit_and_score_take_x_dot",
    "check_estimators_overwrite_params": "test_fit_leaves_params_and_dict_unchanged",
    "check_dont_overwrite_parameters": "test_fit_leaves_params_and_dict_unchanged",
    "check_dict_unchanged": "test_fit_leaves_params_and_dict_unchanged",
    "check_estimators_fit_returns_self": "test_fit_returns_self_and_is_idempotent",
    "check_fit_idempotent": "test_fit_returns_self_and_is_idempotent",
    "check_fit_check_is_fitted": "test_not_fitted_then_fitted",
    "check_readonly_memmap_input": "test_input_layouts_and_dtypes",
    "check_f_contiguous_array_estimator": "test_input_layouts_and_dtypes",
    "check_estimators_dtypes": "test_input_layouts_and_dtypes",
    "check_dtype_object": "test_input_layouts_and_dtypes",
    "check_regressors_int": "test_input_layouts_and_dtypes",
    "check_regressor_data_not_an_array": "test_input_layouts_and_dtypes",
    "check_positive_only_tag_during_fit": "test_input_layouts_and_dtypes",
    "check_n_features_in_after_fitting": "test_n_features_in_and_width_messages",
    "check_n_features_in": "test_n_features_in_and_width_messages",
    "check_fit2d_predict1d": "test_n_features_in_and_width_messages",
    "check_pipeline_consistency": "test_pickle_clone_and_pipeline",
    "check_estimators_pickle": "test_pickle_clone_and_pipeline",
    "check_estimators_nan_inf": "test_nan_inf_and_constant_coordinates",
    "check_regressors_train": "test_fit_and_score_take_x_dot",
    "check_regressor_multioutput": "test_fit_and_score_take_x_dot",
    "check_regressors_no_decision_function": "test_fit_and_score_take_x_dot",
    "check_supervised_y_2d": "test_fit_and_score_take_x_dot",
    "check_methods_sample_order_invariance": "test_predict_is_row_wise",
    "check_methods_subset_invariance": "test_predict_is_row_wise",
}.items()}


def test_check_estimator():
    """Every check passes except those listed, and each listed one fails for the stated reason:
    LPVDS's own DataError on the width of y (nothing else hides behind the list)."""
    results = check_estimator(LPVDS(**FAST), expected_failed_checks=EXPECTED_FAILED, on_fail=None, on_skip=None)
    status = {}
    for r in results:
        status.setdefault(r["check_name"], set()).add(r["status"])
        if r["status"] == "xfail":
            e = r["exception"]
            while not isinstance(e, DataError) and (e.__cause__ or e.__context__) is not None:
                e = e.__cause__ or e.__context__   # a check that wraps the error in its own assertion
            assert isinstance(e, DataError) and "like X" in str(e), (r["check_name"], repr(r["exception"]))
    failed = sorted(n for n, s in status.items() if "failed" in s)
    assert not failed, f"sklearn checks that fail: {failed}"
    unexpectedly_passing = sorted(n for n in EXPECTED_FAILED if status.get(n) == {"passed"})
    assert not unexpectedly_passing, f"listed as failing but pass (drop them from the list): {unexpectedly_passing}"
    assert set(EXPECTED_FAILED) <= set(status), sorted(set(EXPECTED_FAILED) - set(status))
    assert sum("passed" in s for s in status.values()) >= 20


@pytest.fixture(scope="module")
def samples(small_demos):
    return np.concatenate(small_demos.x), np.concatenate(small_demos.x_dot)


@pytest.fixture(scope="module")
def fitted(samples):
    return LPVDS(**FAST).fit(*samples)


def test_params_clone_repr():
    est = LPVDS("groups=[[0],[1,2]]", "coupled", xi=0.1, n_components=3)
    params = est.get_params()
    assert params["layout"] == "groups=[[0],[1,2]]" and params["method"] == "coupled" and params["xi"] == 0.1
    assert set(params) >= {"layout", "method", "n_components", "xi", "max_points", "max_rounds", "seed", "backend",
                           "on_round", "check_samples", "refine_p", "xi_terminal", "terminal_radius", "speed",
                           "speed_max", "gating"}
    twin = clone(est)
    assert twin is not est and twin.get_params() == params
    assert est.set_params(xi=0.2, method="monolithic") is est and est.xi == 0.2 and est.method == "monolithic"
    with pytest.raises(ValueError, match="Invalid parameter"):
        est.set_params(nope=1)
    assert repr(LPVDS(xi=0.1)) == "LPVDS(xi=0.1)"
    assert is_regressor(est)
    # the constructor stores, fit checks: a bad method is refused at fit, not at construction
    bad = LPVDS(method="magic")
    assert bad.method == "magic"


def test_not_fitted_then_fitted(samples):
    est = LPVDS(**FAST)
    for call in (lambda: est.predict(samples[0]), lambda: est.score(*samples)):
        with pytest.raises(SklearnNotFittedError, match="not fitted") as info:
            call()
        assert isinstance(info.value, NotFittedError) and isinstance(info.value, LPVDSError)
    est.fit(*samples)
    from sklearn.utils.validation import check_is_fitted
    check_is_fitted(est)


def test_fit_and_score_take_x_dot(fitted, samples):
    X, X_dot = samples
    assert fitted.certificate_.certified, fitted.certificate_.failures
    s = fitted.score(X, X_dot)
    # score = 1 − Σ‖Ẋ − f(X)‖² / Σ‖Ẋ‖², the training relative error fit reports
    resid = np.sum((X_dot - fitted.predict(X)) ** 2) / np.sum(X_dot ** 2)
    assert s == pytest.approx(1.0 - resid, rel=1e-12) and s == pytest.approx(1.0 - fitted.fit_rel_error_, rel=1e-9)
    assert 0.5 < s <= 1.0
    assert fitted.score(X, np.zeros_like(X_dot) + X_dot) == s
    # sample weights: weighting every sample alike changes nothing; weighting one sample alone gives its score
    assert fitted.score(X, X_dot, sample_weight=np.full(len(X), 3.0)) == pytest.approx(s, rel=1e-12)
    w = np.zeros(len(X))
    w[7] = 1.0
    one = 1 - np.sum((X_dot[7] - fitted.predict(X[7:8])[0]) ** 2) / np.sum(X_dot[7] ** 2)
    assert fitted.score(X, X_dot, sample_weight=w) == pytest.approx(one, rel=1e-9)
    assert fitted.predict(X).shape == X.shape   # multi-output: one velocity of X's width per sample
    with pytest.raises(DataError, match=r"X_dot has shape \(\d+,\), expected \(\d+, 3\) like X"):
        fitted.score(X, X_dot[:, 0])
    with pytest.raises(DataError, match="expected"):
        LPVDS(**FAST).fit(X, X_dot[:, 0])


def test_fit_leaves_params_and_dict_unchanged(samples):
    est = LPVDS(**FAST)
    before = est.get_params()
    est.fit(*samples)
    assert est.get_params() == before
    public = {k for k in vars(est) if not k.startswith("_") and not k.endswith("_")}
    assert public == set(before)
    state = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in vars(est).items()}
    est.predict(samples[0])
    est.score(*samples)
    assert vars(est).keys() == state.keys() and all(vars(est)[k] is state[k] or vars(est)[k] == state[k]
                                                    for k in state if not isinstance(state[k], np.ndarray))


def test_fit_returns_self_and_is_idempotent(fitted, samples):
    est = LPVDS(**FAST)
    assert est.fit(*samples) is est
    first = est.predict(samples[0])
    assert est.fit(*samples) is est
    np.testing.assert_allclose(est.predict(samples[0]), first, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fitted.predict(samples[0]), first, rtol=1e-9, atol=1e-12)


def test_predict_is_row_wise(fitted, samples):
    X = samples[0]
    full = fitted.predict(X)
    order = np.random.default_rng(0).permutation(len(X))
    np.testing.assert_allclose(fitted.predict(X[order]), full[order], rtol=1e-12, atol=1e-15)
    parts = np.concatenate([fitted.predict(X[i:i + 97]) for i in range(0, len(X), 97)])
    np.testing.assert_allclose(parts, full, rtol=1e-12, atol=1e-15)


def test_input_layouts_and_dtypes(fitted, samples, tmp_path):
    X, X_dot = samples
    ref = fitted.predict(X)
    np.testing.assert_allclose(fitted.predict(np.asfortranarray(X)), ref, rtol=1e-12)
    np.testing.assert_allclose(fitted.predict(X.tolist()), ref, rtol=1e-12)          # not an array
    np.testing.assert_allclose(fitted.predict(X.astype(np.float32)), ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(fitted.predict(X.astype(object)), ref, rtol=1e-12)
    np.save(tmp_path / "x.npy", X)
    np.save(tmp_path / "v.npy", X_dot)
    Xm, Vm = np.load(tmp_path / "x.npy", mmap_mode="r"), np.load(tmp_path / "v.npy", mmap_mode="r")
    est = LPVDS(**FAST).fit(Xm, Vm)                                                     # read-only memmap
    np.testing.assert_allclose(est.predict(Xm), ref, rtol=1e-9, atol=1e-12)
    assert est.n_features_in_ == 3
    # integers (positions on a grid): accepted as floats
    grid = np.round(X * 100).astype(np.int64)
    est_int = LPVDS(**FAST).fit(grid, np.round(X_dot * 100).astype(np.int64))
    assert est_int.predict(grid).dtype == np.float64
    # negative positions are the normal case (the target is the origin)
    assert (X < 0).any()


def test_n_features_in_and_width_messages(fitted, samples):
    X, X_dot = samples
    assert fitted.n_features_in_ == 3
    with pytest.raises(DataError, match=r"X has 2 features, but LPVDS is expecting 3 features.*\(n_samples, 3\)"):
        fitted.predict(X[:, :2])
    with pytest.raises(DataError, match=r"X has 4 features, but LPVDS is expecting 3"):
        fitted.score(np.c_[X, X[:, :1]], np.c_[X_dot, X_dot[:, :1]])
    with pytest.raises(DataError, match="Expected 2D array, got 1D array"):
        fitted.predict(X[0])
    with pytest.raises(DataError, match=r"X_dot has shape \(\d+, 2\), expected \(\d+, 3\) like X.*given width 2"):
        LPVDS(**FAST).fit(X, X_dot[:, :2])
    # fit_demos sets it too
    from lpvds.data import from_arrays
    est = LPVDS(**FAST).fit_demos(from_arrays(X[None, :301], X_dot[None, :301], t=np.arange(301) * 0.02,
                                              target=np.zeros(3)))
    assert est.n_features_in_ == 3


def test_pickle_clone_and_pipeline(fitted, samples):
    from sklearn.pipeline import make_pipeline
    X, X_dot = samples
    again = pickle.loads(pickle.dumps(fitted))
    np.testing.assert_array_equal(again.predict(X), fitted.predict(X))
    assert again.score(X, X_dot) == fitted.score(X, X_dot)
    fresh = clone(fitted)
    assert not hasattr(fresh, "model_") and fresh.get_params() == fitted.get_params()
    pipe = make_pipeline(LPVDS(**FAST)).fit(X, X_dot)
    np.testing.assert_allclose(pipe.predict(X), fitted.predict(X), rtol=1e-9, atol=1e-12)
    assert pipe.score(X, X_dot) == pytest.approx(fitted.score(X, X_dot), rel=1e-9)


def test_nan_inf_and_constant_coordinates(fitted, samples):
    X, X_dot = samples
    for bad in (np.nan, np.inf):
        Xb = X.copy()
        Xb[5, 1] = bad
        with pytest.raises(DataError):
            LPVDS(**FAST).fit(Xb, X_dot)
        with pytest.raises(DataError):
            LPVDS(**FAST).fit(X, np.where(np.arange(len(X))[:, None] == 5, bad, X_dot))
        with pytest.raises(DataError):
            fitted.predict(Xb)
    # a constant coordinate is no error: kept at its value (no bare numpy ValueError, no division by zero)
    Xc, Xc_dot = X.copy(), X_dot.copy()
    Xc[:, 2], Xc_dot[:, 2] = 0.25, 0.0
    held = LPVDS(**FAST).fit(Xc, Xc_dot)
    assert held.certificate_.certified and np.all(np.isfinite(held.predict(Xc)))
    with pytest.raises(DataError, match="1 sample"):
        LPVDS(**FAST).fit(X[:1], X_dot[:1])
    with pytest.raises(DataError, match="requires y to be passed"):
        LPVDS(**FAST).fit(X, None)
