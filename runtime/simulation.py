"""The 1 kHz loop: the learned DS gives the desired motion, a joint impedance controller follows it.

    τ = K (q_d − q) + D (q̇_d − q̇) + M(q) q̈_d + C(q, q̇) q̇ + g(q),   clipped to the effort limits,
    q̈ = ABA(q, q̇, τ + τ_push),   semi-implicit Euler on simulated time (dt = 1 ms).

The feed-forward M(q) q̈_d + C q̇ + g is the model's inverse dynamics (RNEA at the robot's state with
the plan's acceleration), so the error e = q_d − q obeys M ë + D ė + K e = 0: the loop
``runtime.robot.impedance_gains`` checks stable at 1 kHz, driven by nothing but the start (the plan
starts moving while the robot is at rest) and the effort limits. ``feedforward="gravity"`` drops
M q̈_d (the error is then driven by M q̈_d: about q̈_d / ω² at the gains' ω).

Modes: ``plan`` integrates the DS from the start state and tracks that trajectory (the paper's
experiments; started from rest and no faster than the loop tracks: ``robot_plan``); ``reactive`` asks the DS for a velocity at the robot's own state, q̇_d = f(q),
and tracks that velocity by computed torque,

    τ = M(q) λ (q̇_d − q̇) + C(q, q̇) q̇ + g(q)   (RNEA with the acceleration λ (q̇_d − q̇)),

(the correction shortened as a whole where it would exceed an effort limit: ``reactive_torque``),
so that every joint's velocity error decays as e^(−λt) whatever the arm's inertia couples, with
λ = ``REACTIVE_RATE`` (4ω = 120 1/s: the bandwidth of the diagonal 2D/M̄ it replaces; λ·dt = 0.12,
a stable 1 kHz loop); a push is absorbed and the arm still converges. A diagonal 2D (q̇_d − q̇)
let heavy, coupled arms (Baxter, with its shoulder's gravity at 64 % of its effort limit) saturate
and wander instead of converging.

The reactive loop follows the DS no faster than it can track: where the DS's local rate ‖f(q)‖ / ‖q − q*‖
exceeds ``TRACKABLE_RATE`` (λ/4 = 30 1/s), or a joint half its velocity limit (``REACTIVE_SPEED``), the
velocity is slowed (``trackable``). Near its target a learned DS can be far stiffer than that (the speed
factor and the terminal decay rate make its Jacobian's eigenvalues reach −220 1/s on Baxter's carry); a
velocity loop of 120 1/s chasing it, with the shoulders' torque margin, fell into a limit cycle 0.02-0.1 rad
from the target. Given ∇V (``grad``: the model's Lyapunov gradient; ``lpvds simulate`` and ``lpvds runtime``
pass it for joint-space models) the loop keeps the part of f that lowers V and gives up the motion along
V's level sets first; V̇ = a ∇V·f with a > 0 either way, so the certificate's convergence holds, and with
∇V at V's own rate wherever the limits allow that part. Plan mode scales its plan as a whole (the path stays f's).
The reactive loop also commands no more than ``PEAK_CAP`` × the demonstrations' peak speed, which the model's
speed factor records (``speed_cap``): off the demonstrations a DS can ask many times the demonstrated speed, more
than a heavy joint's effort limit can follow.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from lpvds.runtime.robot import DAMPING, REACTIVE_RATE, STIFFNESS, Panda
from lpvds.speed import PEAK_RELAXED

#: [1/s] the largest local rate ‖f(q)‖ / ‖q − q*‖ of the DS the reactive loop follows (``trackable``)
TRACKABLE_RATE = REACTIVE_RATE / 4.0
#: the reactive loop commands at most this fraction of each joint's velocity limit (``trackable``): at full
#: speed a heavy arm's own Coriolis and inertia torques exceed its effort limits (Baxter's shoulders, which
#: gravity loads to 64-92 %), the correction is cut short and the arm wandered (1 start of 6, for 20 s)
REACTIVE_SPEED = 0.5
#: the reactive loop commands at most this × the demonstrations' peak speed ‖q̇‖ (``speed_cap``): the speed factor
#: lets its rollouts reach PEAK_RELAXED × it, and no more (lpvds.speed). Off the demos a DS can ask far more: G1's
#: reach model asked 6-23 rad/s after a deviation (the demos peak at 1.5), its 35 N·m waist saturated and the upper
#: body fell away from the target (2 of 6 reactive runs diverged; all 6 converge with the cap)
PEAK_CAP = PEAK_RELAXED
#: [s] the plan starts from rest, reaching the DS's own speed after this (``robot_plan``)
PLAN_RAMP_S = 0.3


def _within(v: np.ndarray, e: np.ndarray, rate: float, v_max: np.ndarray | None, speed: float,
            peak: float | None = None) -> float:
    """The largest c ≤ 1 for which c·v (n,) [rad/s] is within ``trackable``'s limits at the error e (n,) [rad]."""
    c, norm = 1.0, float(np.linalg.norm(v))
    limit = _norm_limit(e, rate, peak)
    if norm > limit:
        c = limit / norm
    if v_max is not None:
        c = min(c, speed / max(float(np.max(np.abs(v) / v_max)), 1e-300))
    return c


def _norm_limit(e: np.ndarray, rate: float, peak: float | None) -> float:
    """The largest ‖v‖ [rad/s] ``trackable`` allows at the error e (n,) [rad]: rate · ‖e‖, and peak if given."""
    limit = rate * float(np.linalg.norm(e))
    return limit if peak is None else min(limit, float(peak))


def trackable(v: np.ndarray, e: np.ndarray, rate: float = TRACKABLE_RATE, v_max: np.ndarray | None = None,
              speed: float = REACTIVE_SPEED, grad=None, peak: float | None = None) -> np.ndarray:
    """The DS's velocity v (n,) [rad/s] at the error e = q − q* (n,) [rad], slowed where it exceeds the local
    rate ``rate`` [1/s] (‖v‖ > rate · ‖e‖), ``peak`` [rad/s] (‖v‖ > peak, given) or (v_max (n,) [rad/s]
    given) ``speed`` × v_max in some joint.

    grad None: scaled down as a whole (the path stays f's). grad = ∇V(q) (n,), or a function of no
    argument returning it or None (called only where v must be slowed): the part of v along ∇V,
    d = (∇V·v / ‖∇V‖²) ∇V (what lowers V), is kept as far as the limits allow (a ≤ 1), and the rest,
    r = v − d (motion along V's level set), gets what they leave (b ≤ a): a·d + b·r. Either way V̇ is a
    positive multiple of ∇V·v (∇V·r = 0), so the certificate's convergence holds; with grad it holds at
    V's own rate wherever the limits allow d. Off the demonstrations a learned DS can swirl around its target
    (Baxter's joint-space carry: ‖f‖ = 35 rad/s at 0.1 rad, at 89° to ∇V); scaled as a whole, V fell 35×
    slower than the DS's and the arm circled for 25 s."""
    c = _within(v, e, rate, v_max, speed, peak)
    if c >= 1.0:
        return v
    if callable(grad):        # asked only here: the loop's DS query needs no ∇V where f is within the limits
        grad = grad()
    gg, gv = (0.0, 0.0) if grad is None else (float(grad @ grad), float(grad @ v))
    if gg <= 0.0 or gv >= 0.0:
        return v * c
    d = (gv / gg) * grad
    r = v - d                                            # ⟂ ∇V and ⟂ d
    a = _within(d, e, rate, v_max, speed, peak)
    if a <= c:                # d alone exceeds a joint's share where c·v does not: scaling as a whole descends more
        return v * c
    b = a
    rr = float(r @ r)
    if rr > 0.0:
        room = _norm_limit(e, rate, peak) ** 2 - a * a * float(d @ d)
        b = min(b, float(np.sqrt(max(room, 0.0) / rr)))
        if v_max is not None:
            moving = np.abs(r) > 0.0
            cap = speed * v_max[moving] - a * d[moving] * np.sign(r[moving])
            b = min(b, float(np.min(cap / np.abs(r[moving]), initial=np.inf)))
    return a * d + max(b, 0.0) * r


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
        """Simulated seconds per wall-clock second (dimensionless; inf when no wall time was counted)."""
        return float(self.t[-1] / self.wall_s) if self.wall_s > 0 else float("inf")

    def summary(self) -> dict:
        """The run's figures for JSON: final_error_rad, tracking_rms_rad [rad], sim_seconds, wall_s [s],
        realtime_factor, max_torque_ratio (dimensionless), converged."""
        return {"final_error_rad": self.final_error_rad, "tracking_rms_rad": self.tracking_rms_rad,
                "realtime_factor": self.realtime_factor, "max_torque_ratio": self.max_torque_ratio,
                "converged": self.converged, "sim_seconds": float(self.t[-1]), "wall_s": self.wall_s}


def plan_trajectory(f, q0: np.ndarray, target: np.ndarray, seconds: float, dt: float = 0.01,
                    tol: float = 1e-4, ramp_s: float = 0.0) -> np.ndarray:
    """The DS integrated from q0 (adaptive RK45, dense output sampled every dt [s]) until
    ‖q − q*‖ ≤ tol or ``seconds``: (T, n), T ≤ seconds/dt + 1, the last sample at that end. ramp_s [s]: q̇ = α(t) f(q) with α rising
    from 0 to 1 over ramp_s (C¹, 3s² − 2s³): the same path, started from rest."""
    from scipy.integrate import solve_ivp

    def inside(_, q):
        return float(np.linalg.norm(q - target)) - tol

    def rhs(t, q):
        if t >= ramp_s:
            return f(q)
        s = t / ramp_s
        return (s * s * (3.0 - 2.0 * s)) * f(q)

    inside.terminal = True
    sol = solve_ivp(rhs, (0.0, seconds), np.array(q0, dtype=float), method="RK45", rtol=1e-6,
                    atol=1e-8, dense_output=True, events=inside)
    end = min(float(sol.t[-1]), seconds)
    # every dt up to the end, and the last sample at the end itself: the dense output past it is an
    # extrapolation (on a G1 reach model it put the plan's last state 4.8 mrad from the target, 1e-4 at the end)
    t = np.minimum(np.arange(0.0, end + dt / 2, dt), end)
    return sol.sol(t).T


def robot_plan(f, q0: np.ndarray, target: np.ndarray, seconds: float, v_max: np.ndarray,
               dt: float = 0.01) -> np.ndarray:
    """The plan simulate tracks: the DS from q0 (n,) started from rest (``PLAN_RAMP_S``), no faster than the
    loop tracks (``trackable``: within REACTIVE_SPEED × v_max (n,) [rad/s], as the reactive loop); (T, n) [rad]
    every dt [s]. Both are positive scalars on f, so the path is f's and the certificate's convergence holds
    (clipping joint by joint, as before, bent it). The speed factor can burst near the target (0.2 → 1.2 rad/s
    on a 4-demo carry model): at half the limits the shoulders saturate less, and the grasp opened 4.8 mm
    there instead of 16.6. A DS does not vanish at a
    demo's start (the demonstrator was at rest, f is not): without the ramp the plan jumps to full speed
    (1.9 rad/s on Baxter's carry), the arm at rest cannot follow, and the joints' tracking errors opened a
    held grasp by 9 mm."""
    return plan_trajectory(lambda q: trackable(f(q), q - target, v_max=v_max), q0, target, seconds, dt,
                           ramp_s=PLAN_RAMP_S)


def speed_cap(model) -> float | None:
    """PEAK_CAP × the demonstrations' peak speed [rad/s] a joint-space model's speed factor was fitted against
    (``SpeedFactor.peak``): the most the reactive loop commands (``trackable``'s ``peak``); None without one."""
    speed = getattr(model, "speed", None)
    peak = None if speed is None else speed.peak
    return None if peak is None else PEAK_CAP * peak


def _interpolate(t_plan: np.ndarray, y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """y (T_p, n) sampled at the uniform t_plan, linearly interpolated at t (T,), held after the end."""
    dt = t_plan[1] - t_plan[0] if len(t_plan) > 1 else 1.0
    s = np.clip(t / dt, 0, len(t_plan) - 1)
    j = np.minimum(s.astype(int), max(len(t_plan) - 2, 0))
    a = (s - j)[:, None]
    return y[j] + a * (y[np.minimum(j + 1, len(y) - 1)] - y[j])


def _gains(robot) -> tuple[np.ndarray, np.ndarray]:
    """Joint impedance (K [N·m/rad], D [N·m·s/rad]) of the robot: its own (``Robot.stiffness``, ``damping``:
    critically damped on each joint's inertia, see ``runtime.robot.load_robot``), else libfranka's."""
    K, D = getattr(robot, "stiffness", None), getattr(robot, "damping", None)
    return (STIFFNESS, DAMPING) if K is None or D is None else (np.asarray(K, float), np.asarray(D, float))


def simulate(robot: Panda, f, q0: np.ndarray, target: np.ndarray, *, mode: str = "plan", seconds: float = 10.0,
             dt: float = 1e-3, push: Push | None = None, tol: float = 1e-3, ds_rate: float = 200.0,
             settle: float = 0.2, feedforward: str = "dynamics", grad=None, peak: float | None = None) -> SimResult:
    """Run the loop from rest at q0; stops ``settle`` s after ‖q − q*‖ ≤ tol, or at ``seconds``.

    robot: a ``runtime.robot.Robot`` (the Panda, or any robot of ``load_robot``: its n joints).
    f: q (n,) -> q̇ (n,) in rad/s. In reactive mode the DS is asked at ``ds_rate`` [Hz] (zero-order
    hold in between); in plan mode the plan (100 Hz samples of the DS rollout) is interpolated, and
    ``feedforward`` says what the torque adds to the impedance: "dynamics" (default) the inverse dynamics
    of the plan's acceleration, M(q) q̈_d + C(q, q̇) q̇ + g(q), or "gravity" C(q, q̇) q̇ + g(q) alone
    (the reactive mode always adds the latter). grad: q (n,) -> ∇V(q) (n,), the DS's Lyapunov gradient, with
    which the reactive loop slows the DS by giving up its motion along V's level sets first (``trackable``);
    None: as a whole. peak: the reactive loop's cap on ‖q̇_d‖ [rad/s] (``speed_cap``; None: none). wall_s counts the plan's integration and the loop."""
    import pinocchio as pin

    if mode not in ("plan", "reactive"):
        raise ValueError(f"mode must be plan or reactive, got {mode!r}")
    if feedforward not in ("dynamics", "gravity"):
        raise ValueError(f"feedforward must be dynamics or gravity, got {feedforward!r}")
    model, data = robot.model, robot.data
    n_steps = int(round(seconds / dt))
    q, v = np.array(q0, dtype=float), np.zeros(len(q0))
    zeros = np.zeros(len(q0))
    K, Dg = _gains(robot)
    tau_max, v_max = robot.tau_max, robot.v_max
    lo, hi = -tau_max, tau_max
    start = time.perf_counter()
    plan_dt = 0.01  # the DS rollout: tracked in plan mode, the reference for tracking_rms in both
    plan = robot_plan(f, q, target, seconds, v_max, plan_dt)
    plan_t = np.arange(len(plan)) * plan_dt
    T = np.arange(n_steps + 1) * dt
    Q, V, TAU = (np.empty((n_steps + 1, len(q0))) for _ in range(3))
    if mode == "plan":
        QD = _interpolate(plan_t, plan, T)
        v_plan = np.gradient(plan, plan_dt, axis=0) if len(plan) > 1 else 0 * plan
        VD = _interpolate(plan_t, v_plan, T)
        VD[T > plan_t[-1]] = 0.0
        AD = np.zeros_like(QD)
        if feedforward == "dynamics" and len(plan) > 2:
            AD = _interpolate(plan_t, np.gradient(v_plan, plan_dt, axis=0), T)
            AD[T > plan_t[-1]] = 0.0
        plan_inside = np.sum((QD - target) ** 2, axis=1) <= tol ** 2
        impedance = K * QD + Dg * VD                                   # τ = K q_d + D q̇_d − (K q + D q̇) + ...
    else:
        QD, VD = Q, np.empty((n_steps + 1, len(q0)))
    push_steps = (int(round(push.t_start / dt)), int(round((push.t_start + push.duration) / dt))) if push else (-1, -1)
    ds_every = max(1, int(round(1.0 / (ds_rate * dt))))
    settle_steps = int(round(settle / dt))
    tol2 = tol * tol
    inside_since = -1
    k = 0
    vd = zeros
    for k in range(n_steps + 1):
        if mode == "plan":
            tau = impedance[k] - (K * q + Dg * v) + pin.rnea(model, data, q, v, AD[k])
        else:
            if k % ds_every == 0:
                vd = trackable(f(q), q - target, v_max=v_max, grad=None if grad is None else (lambda: grad(q)),
                               peak=peak)
            VD[k] = vd
            tau = reactive_torque(robot, q, v, vd)
        tau = np.minimum(np.maximum(tau, lo), hi)
        Q[k], V[k], TAU[k] = q, v, tau
        if k % 10 == 0:   # convergence is checked every 10 ms
            e = q - target
            if e @ e <= tol2 and (mode == "reactive" or plan_inside[k]):
                inside_since = k if inside_since < 0 else inside_since
                if k - inside_since >= settle_steps:
                    break
            else:
                inside_since = -1
        acc = pin.aba(model, data, q, v, tau + push.tau if push_steps[0] <= k < push_steps[1] else tau)
        v = v + dt * acc
        q = q + dt * v
    wall = time.perf_counter() - start
    n = k + 1
    T, Q, V, QD, VD, TAU = T[:n], Q[:n], V[:n], QD[:n], VD[:n], TAU[:n]
    final = float(np.linalg.norm(Q[-1] - target))
    ref = _interpolate(plan_t, plan, T)
    track = float(np.sqrt(np.mean(np.sum((ref - Q) ** 2, axis=1))))
    g_free = np.abs(TAU) / tau_max
    return SimResult(T, Q, V, QD, VD, TAU, plan_t, plan, wall, final <= tol, final, track, float(g_free.max()))


def mass_matrix(robot, q: np.ndarray) -> np.ndarray:
    """The joint-space inertia M(q), (n, n) [kg·m²], armature included, at q (n,) [rad]."""
    import pinocchio as pin
    M = pin.crba(robot.model, robot.data, q)
    return np.triu(M) + np.triu(M, 1).T      # CRBA fills the upper triangle


def reactive_torque(robot: Panda, q: np.ndarray, v: np.ndarray, vd: np.ndarray) -> np.ndarray:
    """The reactive mode's command, one step [N·m]: τ = g(q) + C(q, q̇) q̇ + s M(q) λ (q̇_d − q̇) (λ =
    ``REACTIVE_RATE``), s ≤ 1 the largest that keeps every joint within its effort limit: near a limit
    the decoupled correction is shortened, not bent (clipping joints one by one would turn it, and
    the arm's coupling then makes it chatter), and τ is clipped only where g + C q̇ alone exceeds the
    limit (what ``simulate`` applies in reactive mode; the live runtime calls it).
    q, v, vd: (n,) [rad], [rad/s], [rad/s]."""
    import pinocchio as pin
    base = pin.rnea(robot.model, robot.data, q, v, np.zeros(len(q)))
    correction = mass_matrix(robot, q) @ (REACTIVE_RATE * (vd - v))
    room = np.where(correction > 0, robot.tau_max - base, -robot.tau_max - base)   # the correction's headroom
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = np.where(np.abs(correction) > 1e-12, room / correction, np.inf)
    scale = float(np.clip(ratios.min(initial=1.0), 0.0, 1.0))
    return np.minimum(np.maximum(base + scale * correction, -robot.tau_max), robot.tau_max)


def advance(robot: Panda, q: np.ndarray, v: np.ndarray, tau: np.ndarray, dt: float = 1e-3,
            tau_ext: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One step of the plant: q̈ = ABA(q, q̇, τ + τ_ext), semi-implicit Euler over dt [s]; (q, q̇) after it."""
    import pinocchio as pin
    acc = pin.aba(robot.model, robot.data, q, v, tau if tau_ext is None else tau + tau_ext)
    v = v + dt * acc
    return q + dt * v, v
