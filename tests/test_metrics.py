"""Property tests of lpvds.metrics (no stored numbers)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lpvds.metrics import (cosine_error, dtw_distance, mse, relative_error, rmse,
                           time_to_converge)

seeds = st.integers(0, 2**32 - 1)


def _walk(rng, T, n=3):
    return np.cumsum(rng.normal(size=(T, n)), axis=0)


def _dtw_reference(a, b):
    """Plain-loop DTW: (accumulated cost, shortest optimal path length)."""
    na, nb = len(a), len(b)
    best = {(0, 0): (0.0, 0)}
    for i in range(1, na + 1):
        for j in range(1, nb + 1):
            prev = [best[p] for p in ((i - 1, j - 1), (i - 1, j), (i, j - 1)) if p in best]
            c, n = min(prev)
            best[i, j] = (c + float(np.linalg.norm(a[i - 1] - b[j - 1])), n + 1)
    return best[na, nb]


# --- velocity errors --------------------------------------------------------------------------

@given(seeds)
@settings(max_examples=30, deadline=None)
def test_velocity_errors(seed):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(40, 3))
    assert mse(v, v) == relative_error(v, v) == 0.0
    assert cosine_error(v, 2.5 * v) == pytest.approx(0.0, abs=1e-12)
    assert cosine_error(v, -v) == pytest.approx(2.0)
    assert relative_error(v, np.zeros_like(v)) == pytest.approx(1.0)
    assert mse(v, np.zeros_like(v)) == pytest.approx(np.mean(v ** 2))
    f = rng.normal(size=v.shape)
    assert relative_error(v, f) == pytest.approx(mse(v, f) / np.mean(v ** 2))
    assert 0.0 <= cosine_error(v, f) <= 2.0


def test_cosine_error_skips_zero_vectors():
    v = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    f = np.array([[0.0, 3.0], [1.0, 1.0], [0.0, 0.0]])
    assert cosine_error(v, f) == pytest.approx(1.0)  # only sample 0 counts: orthogonal
    assert np.isnan(cosine_error(np.zeros((3, 2)), f))


def test_shape_mismatch_is_rejected():
    with pytest.raises(ValueError):
        mse(np.zeros((3, 2)), np.zeros((4, 2)))


# --- path errors --------------------------------------------------------------------------------

def test_rmse_of_a_translated_path_is_the_offset():
    a = _walk(np.random.default_rng(0), 30)
    offset = np.array([3.0, -4.0, 0.0])
    assert rmse(a, a + offset) == pytest.approx(5.0)


@given(seeds, st.integers(1, 40), st.integers(1, 40))
@settings(max_examples=40, deadline=None)
def test_dtw_properties(seed, ta, tb):
    rng = np.random.default_rng(seed)
    a, b = _walk(rng, ta), _walk(rng, tb)
    assert dtw_distance(a, a) == 0.0
    assert dtw_distance(a, b) == dtw_distance(b, a)
    cost, steps = _dtw_reference(a, b)
    assert dtw_distance(a, b) == pytest.approx(cost / steps)
    c = _walk(rng, ta)
    assert dtw_distance(a, c) <= rmse(a, c) + 1e-12


def test_dtw_ignores_timing_along_the_same_path():
    a = _walk(np.random.default_rng(2), 50)
    slow = np.repeat(a, np.random.default_rng(3).integers(1, 4, len(a)), axis=0)
    assert dtw_distance(a, slow) == 0.0
    assert rmse(a, a[::-1]) > 0 and dtw_distance(a, a[::-1]) > 0


def test_dtw_subsamples_long_paths():
    """Long paths are cut to 250 evenly spaced points before the O(n m) table (its cost is then
    bounded whatever the recording length; how long it takes is for bench/, not a test)."""
    rng = np.random.default_rng(4)
    a, b = _walk(rng, 3000, 7), _walk(rng, 2000, 7)
    assert dtw_distance(a, a) == 0.0
    def keep(p):
        return p[np.round(np.linspace(0, len(p) - 1, 250)).astype(int)]

    assert dtw_distance(a, b) == dtw_distance(keep(a), keep(b), max_points=10**6)


# --- convergence time ---------------------------------------------------------------------------

@pytest.mark.parametrize("rate, tol", [(1.0, 1e-3), (3.7, 1e-2), (0.5, 0.05)])
def test_time_to_converge_exponential_decay(rate, tol):
    dt = 0.01
    t = np.arange(0.0, 20.0, dt)
    x0 = np.array([0.6, -0.8])  # norm 1
    x = 2.0 + x0 * np.exp(-rate * t)[:, None]
    exact = np.log(1.0 / tol) / rate
    got = time_to_converge(t, x, np.full(2, 2.0), tol)
    assert exact <= got < exact + dt


def test_time_to_converge_edge_cases():
    t = np.linspace(0.0, 1.0, 11)
    x = np.zeros((11, 1))
    assert time_to_converge(t, x, [0.0]) == 0.0
    x[-1] = 1.0
    assert time_to_converge(t, x, [0.0]) == np.inf
    x[-1], x[5] = 0.0, 1.0  # leaves the ball and comes back
    assert time_to_converge(t, x, [0.0]) == pytest.approx(0.6)


def test_excursions_past_a_box_and_inside_it():
    """A rollout that swings to 1.2 in coordinate 1 leaves the box [-1, 1]² by 0.2 where it peaks; one that
    stays within 0.7 is 0.3 inside at its closest. The demos' range is their samples' min and max."""
    from lpvds.evaluation import demo_range, excursions
    from lpvds.rollout import Rollout
    t = np.linspace(0.0, np.pi, 2001)
    out = Rollout(t, np.c_[0.5 * np.cos(t), 1.2 * np.sin(t)])
    inside = Rollout(t, np.c_[0.7 * np.cos(t), 0.3 * np.sin(t)])
    lo, hi = -np.ones(2), np.ones(2)
    e_out, e_in = excursions([out, inside], lo, hi)
    assert e_out.coordinate == 1 and abs(e_out.by - 0.2) < 1e-6 and abs(e_out.t - np.pi / 2) < 2e-3
    assert e_in.coordinate == 0 and abs(e_in.by + 0.3) < 1e-12 and e_in.t in (0.0, t[-1])
    demos = type("D", (), {"x": (out.q, inside.q)})()
    lo, hi = demo_range(demos)
    assert np.allclose(lo, [-0.7, 0.0]) and np.allclose(hi, [0.7, 1.2], atol=1e-6)
    assert np.all(np.array([e.by for e in excursions([out, inside], lo, hi)]) <= 1e-12)
