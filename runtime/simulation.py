"""The 1 kHz loop: the learned DS gives the desired motion, a joint impedance controller follows it.

    τ = K (q_d − q) + D (q̇_d − q̇) + g(q) + C(q, q̇) q̇,   clipped to the effort limits,
    q̈ = ABA(q, q̇, τ + τ_push),   semi-implicit Euler on simulated time (dt = 1 ms).

Modes: ``plan`` integrates the DS from the start state and tracks that trajectory (the paper's
experiments); ``reactive`` asks the DS for a velocity at the robot's own state, q̇_d = f(q),
with q_d = q (velocity tracking), so that a push is absorbed and the arm still converges.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from runtime.robot import DAMPING, STIFFNESS, Panda


@dataclass(frozen=True)
class Push:
    """An external torque impulse: tau [N·m] (7,) applied from t_start for duration [s]."""

    t_start: float
    tau: np.ndarray
    duration: float = 0.1


@dataclass
class SimResult:
    """t (T,) [s]; q, dq, q_des, dq_des, tau (T, 7); plan (T_p, 7) the DS rollout from q0 at plan_t;
    tracking_rms_rad: RMS of ‖q − plan‖ over the run (in plan mode, the tracking error)."""

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    q_des: np.ndarray
    dq_des: np.ndarray
    tau: np.ndarray
    plan_t: np.ndarray
    plan: np.ndarray
    wall_s: float
    converged: bool
    final_error_rad: float
    tracking_rms_rad: float
    max_torque_ratio: float

    @property
    def realtime_factor(self) -> float:
        return float(self.t[-1] / self.wall_s) if self.wall_s > 0 else float("inf")

    def summary(self) -> dict:
        return {"final_error_rad": self.final_error_rad, "tracking_rms_rad": self.tracking_rms_rad,
                "realtime_factor": self.realtime_factor, "max_torque_ratio": self.max_torque_ratio,
                "converged": self.converged, "sim_seconds": float(self.t[-1]), "wall_s": self.wall_s}


def plan_trajectory(f, q0: np.ndarray, target: np.ndarray, seconds: float, dt: float) -> np.ndarray:
    """The DS integrated from q0 with RK4 at dt [s]: (T, 7) with T = seconds/dt + 1."""
    steps = int(round(seconds / dt))
    out = np.empty((steps + 1, len(q0)))
    q = np.array(q0, dtype=float)
    out[0] = q
    for k in range(steps):
        k1 = f(q)
        k2 = f(q + dt / 2 * k1)
        k3 = f(q + dt / 2 * k2)
        k4 = f(q + dt * k3)
        q = q + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out[k + 1] = q
    return out


def simulate(robot: Panda, f, q0: np.ndarray, target: np.ndarray, *, mode: str = "plan", seconds: float = 10.0,
             dt: float = 1e-3, push: Push | None = None, tol: float = 1e-3, ds_rate: float = 200.0,
             settle: float = 0.2) -> SimResult:
    """Run the loop from rest at q0; stops ``settle`` s after ‖q − q*‖ ≤ tol, or at ``seconds``.

    f: q (7,) -> q̇ (7,) in rad/s. In reactive mode the DS is asked at ``ds_rate`` [Hz] (zero-order
    hold in between); in plan mode the plan is integrated at 100 Hz and interpolated."""
    import pinocchio as pin

    if mode not in ("plan", "reactive"):
        raise ValueError(f"mode must be plan or reactive, got {mode!r}")
    model, data = robot.model, robot.data
    n_steps = int(round(seconds / dt))
    q, v = np.array(q0, dtype=float), np.zeros(len(q0))
    zeros = np.zeros(len(q0))
    K, Dg, tau_max, v_max = STIFFNESS, DAMPING, robot.tau_max, robot.v_max
    plan_dt = 0.01  # the DS rollout: tracked in plan mode, the reference for tracking_rms in both
    plan = plan_trajectory(lambda x: np.clip(f(x), -v_max, v_max), q, target, seconds, plan_dt)
    plan_t = np.arange(len(plan)) * plan_dt
    plan_v = np.gradient(plan, plan_dt, axis=0)
    T = np.empty(n_steps + 1)
    Q, V, QD, VD, TAU = (np.empty((n_steps + 1, len(q0))) for _ in range(5))
    push_steps = (int(round(push.t_start / dt)), int(round((push.t_start + push.duration) / dt))) if push else (-1, -1)
    ds_every = max(1, int(round(1.0 / (ds_rate * dt))))
    inside_since = None
    start = time.perf_counter()
    k = 0
    vd = zeros
    for k in range(n_steps + 1):
        t = k * dt
        if mode == "plan":
            j = min(int(t / plan_dt), len(plan) - 2)
            a = t / plan_dt - j
            qd = plan[j] + a * (plan[j + 1] - plan[j])
            vd = plan_v[j] + a * (plan_v[j + 1] - plan_v[j])
            tau = K * (qd - q) + Dg * (vd - v)
        else:
            if k % ds_every == 0:
                vd = np.clip(f(q), -v_max, v_max)
            qd = q
            tau = 2.0 * Dg * (vd - v)
        tau = np.clip(tau + pin.rnea(model, data, q, v, zeros), -tau_max, tau_max)
        T[k], Q[k], V[k], QD[k], VD[k], TAU[k] = t, q, v, qd, vd, tau
        err = np.linalg.norm(q - target)
        if err <= tol and (mode == "reactive" or t >= plan_t[-1] or np.linalg.norm(qd - target) <= tol):
            inside_since = t if inside_since is None else inside_since
            if t - inside_since >= settle:
                break
        else:
            inside_since = None
        ext = push.tau if push_steps[0] <= k < push_steps[1] else zeros
        acc = pin.aba(model, data, q, v, tau + ext)
        v = v + dt * acc
        q = q + dt * v
    wall = time.perf_counter() - start
    n = k + 1
    T, Q, V, QD, VD, TAU = T[:n], Q[:n], V[:n], QD[:n], VD[:n], TAU[:n]
    final = float(np.linalg.norm(Q[-1] - target))
    ref = np.array([np.interp(T, plan_t, plan[:, j]) for j in range(plan.shape[1])]).T
    track = float(np.sqrt(np.mean(np.sum((ref - Q) ** 2, axis=1))))
    g_free = np.abs(TAU) / tau_max
    return SimResult(T, Q, V, QD, VD, TAU, plan_t, plan, wall, final <= tol, final, track, float(g_free.max()))
