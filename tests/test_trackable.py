"""The velocity the loop commands (runtime.simulation.trackable): within the local rate and the joints' share of
their limits, V̇ a positive multiple of the DS's, and with ∇V the descent of V kept before the swirl around the
target: a real Baxter joint-space carry model that circled its target for 25 s in reactive mode now converges
from every demo start within the default 20 s."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from lpvds.runtime.simulation import PEAK_CAP, REACTIVE_SPEED, TRACKABLE_RATE, speed_cap, trackable


def _within_limits(u, e, v_max, rate=TRACKABLE_RATE, tol=1e-9, peak=np.inf):
    return (np.linalg.norm(u) <= min(rate * np.linalg.norm(e), peak) * (1 + tol)
            and np.all(np.abs(u) <= REACTIVE_SPEED * v_max * (1 + tol)))


@pytest.mark.parametrize("seed", range(40))
def test_with_the_gradient_the_command_keeps_the_descent_within_the_limits(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 15))
    e = rng.normal(size=n) * 10.0 ** rng.uniform(-3, 0)
    L = rng.normal(size=(n, n))
    P = L @ L.T + 0.1 * np.eye(n)
    grad = 2 * P @ e
    v = rng.normal(size=n) * 10.0 ** rng.uniform(-1, 2)
    if grad @ v > 0:
        v = -v                                              # the DS lowers V
    v_max = rng.uniform(0.5, 4.0, size=n) * (10.0 ** rng.uniform(-2, 0) if seed % 2 else 1.0)   # odd: tight joints
    peak = float(np.linalg.norm(v)) * rng.uniform(0.01, 1.0) if seed % 3 == 0 else None   # a cap on ‖v‖ too
    u, whole = trackable(v, e, v_max=v_max, grad=grad, peak=peak), trackable(v, e, v_max=v_max, peak=peak)
    cap = np.inf if peak is None else peak
    assert _within_limits(u, e, v_max, peak=cap) and _within_limits(whole, e, v_max, peak=cap)
    # V̇ along the command is a positive multiple of the DS's, never smaller than scaling as a whole gives
    a, c = (grad @ u) / (grad @ v), (grad @ whole) / (grad @ v)
    assert a > 0 and a >= c * (1 - 1e-9)
    # what is given up is motion along V's level set: u − a·v is orthogonal to ∇V
    assert abs(grad @ (u - a * v)) <= 1e-9 * np.linalg.norm(grad) * np.linalg.norm(v)


def test_where_the_descent_alone_exceeds_a_tight_joint_the_velocity_is_scaled_as_a_whole():
    """d = (∇V·v/‖∇V‖²)∇V can load a joint v does not move (here joint 2, limit 0.01 rad/s): keeping d there
    would break that joint's limit, so v is scaled as a whole."""
    e, v, grad, v_max = np.ones(2), np.array([-1.9, 0.0]), np.ones(2), np.array([1.0, 0.01])
    u = trackable(v, e, v_max=v_max, grad=grad)
    assert _within_limits(u, e, v_max) and np.allclose(u, trackable(v, e, v_max=v_max))


def test_a_velocity_within_the_limits_is_left_as_it_is_and_its_gradient_never_asked_for():
    e, grad = np.array([0.1, -0.2, 0.05]), np.array([1.0, -2.0, 0.3])
    v = -0.5 * e

    def never():
        raise AssertionError("∇V asked for where v is within the limits")
    assert trackable(v, e, v_max=np.ones(3), grad=grad) is v and trackable(v, e, v_max=np.ones(3), grad=never) is v
    fast = -100.0 * e                                        # slowed: a callable ∇V is asked for, once
    assert np.allclose(trackable(fast, e, grad=lambda: grad), trackable(fast, e, grad=grad))


def test_a_swirling_field_converges_at_its_own_rate_when_its_swirl_is_given_up():
    """f = −ξ q + ω S q (S skew, ω ≫ ξ) with V = ‖q‖²: scaled as a whole to the local rate, V falls at
    ξ · rate / ω; with ∇V it falls at ξ, the DS's own rate."""
    xi, omega, dt = 1.0, 300.0, 1e-4   # a short Euler step: the swirl's own step inflates ‖q‖ by (ω' dt)²/2
    S = np.array([[0.0, -1.0], [1.0, 0.0]])

    def f(q):
        return -xi * q + omega * S @ q

    def run(with_grad):
        q = np.array([0.1, 0.0])
        for _ in range(20000):   # 2 s
            q = q + dt * trackable(f(q), q, grad=2 * q if with_grad else None)
        return np.linalg.norm(q)

    assert run(True) < 0.1 * np.exp(-1.5 * xi)                   # e^(−ξ t) up to the Euler step
    assert run(False) > 0.1 * np.exp(-0.5 * xi)                  # 10× slower


def test_the_reactive_cap_is_peak_cap_times_the_demonstrated_peak_speed_the_model_records(tmp_path):
    """A learned model's speed factor records the demos' peak ‖q̇‖ (speed.peak; the model file and the wire carry it):
    ``speed_cap`` is PEAK_CAP × it, the most the speed factor lets its rollouts reach; trackable holds ‖q̇_d‖ to it."""
    from lpvds import LPVDS, load_demos
    from lpvds.examples import OPENBOX
    from lpvds.model import Model
    demos = load_demos(OPENBOX)
    model = LPVDS().fit_demos(demos).model_
    peak = max(float(np.linalg.norm(v, axis=1).max()) for v in demos.x_dot)
    assert model.speed.peak == pytest.approx(peak) and speed_cap(model) == pytest.approx(PEAK_CAP * peak)
    v = np.full(7, 30.0)
    assert np.linalg.norm(trackable(v, np.ones(7), peak=speed_cap(model))) == pytest.approx(PEAK_CAP * peak)
    assert speed_cap(object()) is None
    model.save(tmp_path / "m.npz")                                          # the file keeps it, and so does the wire
    assert Model.load(tmp_path / "m.npz").speed.peak == pytest.approx(peak)
    from lpvds import wire
    box, starts = np.array([demos.x[0].min(0) - 1, demos.x[0].max(0) + 1]), np.array([x[0] for x in demos.x])
    sent = wire.decode_model(wire.encode_model("m", 1, model, box=box, starts=starts))[2]
    assert sent.speed.peak == pytest.approx(peak)


@pytest.fixture(scope="module")
def baxter_joint_model(tmp_path_factory):
    pytest.importorskip("pinocchio")
    d = tmp_path_factory.mktemp("carry-joints")
    for line in ("demos carry --robot baxter --out carry.npz", "learn carry.npz --layout auto --out carry-auto.npz"):
        r = subprocess.run([sys.executable, "-m", "lpvds.cli", *line.split()], capture_output=True, text=True,
                           timeout=600, cwd=d)
        assert r.returncode == 0, line + "\n" + r.stdout + r.stderr
    return d


def test_the_reactive_loop_brings_a_swirling_baxter_model_home_from_every_start(baxter_joint_model):
    """The joint-space `auto` model of Baxter's carry (seed 0) swirls around its target off the demonstrations
    (‖f‖ up to 35 rad/s at 0.1 rad, nearly tangent to V's level sets): start 4 took 31 s in reactive mode when the
    command was scaled as a whole. With the descent kept first every start converges within 20 s."""
    for k in range(6):
        r = subprocess.run([sys.executable, "-m", "lpvds.cli", "simulate", "carry-auto.npz", "--data", "carry.npz",
                            "--start", str(k), "--mode", "reactive", "--seconds", "10", "--json", "--quiet"],
                           capture_output=True, text=True, timeout=600, cwd=baxter_joint_model)
        assert r.returncode == 0, r.stdout + r.stderr
        out = json.loads(r.stdout.strip().splitlines()[-1])
        assert out["converged"], (k, out)   # within 10 s of simulated time (--seconds 10)


def test_the_plan_ends_where_its_integration_ends():
    """plan_trajectory's last sample is the state where the integration stopped (within tol of the target),
    not the dense output extrapolated up to dt/2 past it: on a G1 reach model (--seed 3) that put the plan's
    last state, which the robot then holds, 4.8 mrad from the target. q̇ = −q from ‖q0‖ = 1 reaches tol at
    ln(1/tol) = 9.21 s, which the 0.8 s grid passes at 9.6 s."""
    from lpvds.runtime.simulation import plan_trajectory
    tol = 1e-4
    plan = plan_trajectory(lambda q: -q, np.array([0.6, 0.8]), np.zeros(2), 20.0, dt=0.8, tol=tol)
    assert len(plan) == 13                                          # 0, 0.8, ..., 9.6: the grid past the end
    assert abs(np.linalg.norm(plan[-1]) / tol - 1.0) < 1e-6          # the end: exactly tol from the target
    assert np.allclose(plan[:-1], np.exp(-0.8 * np.arange(12))[:, None] * [0.6, 0.8], rtol=1e-4)
