"""Shared fixtures: small synthetic demonstrations, the Panda data path, and the `slow` marker."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from lpvds.data import from_arrays

from lpvds.examples import OPENBOX

# the shared data set when this checkout sits beside it, else the copy shipped as package data
_SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "panda_joint" / "openbox.npz"
PANDA_OPENBOX = _SHARED if _SHARED.exists() else OPENBOX


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: takes more than a few seconds (real Panda data)")


def stable_system(n: int, seed: int = 0) -> np.ndarray:
    """A Hurwitz A (n, n): −I plus a skew part plus a small random part, checked."""
    rng = np.random.default_rng(seed)
    Q = rng.standard_normal((n, n))
    A = -np.eye(n) + 0.3 * (Q - Q.T) + 0.2 * rng.standard_normal((n, n))
    assert np.linalg.eigvals(A).real.max() < -0.2
    return A


def make_demos(n: int, seed: int = 0, *, starts: int = 4, t_end: float = 6.0, dt: float = 0.02):
    """Demos of ẋ = A x + 0.1 sin(x) (target 0) from `starts` unit-norm starts, exact velocities."""
    A = stable_system(n, seed)
    rng = np.random.default_rng(seed + 100)

    def f(_, x):
        return A @ x + 0.1 * np.sin(x)

    t = np.arange(0.0, t_end + dt / 2, dt)
    xs, xds = [], []
    for _ in range(starts):
        x0 = rng.uniform(-1.0, 1.0, n)
        x0 /= np.linalg.norm(x0)
        x = solve_ivp(f, (0.0, t[-1]), x0, t_eval=t, rtol=1e-9, atol=1e-11).y.T
        xs.append(x)
        xds.append((x @ A.T) + 0.1 * np.sin(x))
    return from_arrays(np.array(xs), np.array(xds), t=t, target=np.zeros(n))


@pytest.fixture(scope="session")
def small_demos():
    """Four demos of a stable 3-D system with a mild nonlinearity, ending near the target 0."""
    return make_demos(3, seed=0)


@pytest.fixture(scope="session")
def small_demos_4d():
    """The same construction in 4-D."""
    return make_demos(4, seed=1)


@pytest.fixture(scope="session")
def panda_path() -> Path:
    """The shared Panda 'openbox' task; tests that use it skip when it is absent."""
    if not PANDA_OPENBOX.is_file():
        pytest.skip(f"{PANDA_OPENBOX} not present")
    return PANDA_OPENBOX


@pytest.fixture(scope="session")
def learned(small_demos):
    """A per-joint compositional LPVDS fitted on `small_demos` (K = 2), shared by the tests that
    only read it (copy the model before changing it)."""
    from lpvds.learner import LPVDS
    return LPVDS(layout="per-joint", n_components=2, check_samples=2000).fit_demos(small_demos)


@pytest.fixture
def procs():
    """A list to append started subprocess.Popen objects to: SIGTERM (then SIGKILL) at the end."""
    import signal
    import subprocess
    started: list = []
    yield started
    for p in started:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in started:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
