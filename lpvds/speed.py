"""A state-dependent speed factor: the learned motion runs ẋ = s(x) f(x) with s ≥ 1
(σ in :mod:`lpvds.model`, where s is the scaling).

Why it keeps the certificate: wherever the LPV-DS f has V̇ + ξV ≤ 0,
s ∇V·f + ξV = s (∇V·f + ξV) − (s − 1) ξV ≤ 0 when s ≥ 1, so every LMI of the model still proves
the same ξ, and the paths are those of f (s only re-times them).

Why it is needed: an LPV-DS decays exponentially near the target, so a rollout creeps in
(10-28 s on the Panda tasks) where the demonstrator stops in 8-10 s. s(x) depends on x only
through V(x) (scaled units):

    s(x) = 1 / u(log V(x)),   u(ℓ) = Σ_j c_j B_j(clip(ℓ, lo, hi)),

with B_j the uniform quadratic B-splines on [lo, hi] (m intervals, m + 2 coefficients; the end
coefficients are tied, so that u is C¹ also where the argument is clipped). The B_j are ≥ 0 and sum
to one, so u lies between the smallest and the largest coefficient: every "pace" coefficient
c_j ∈ (0, 1] gives 1 ≤ s ≤ 1 / min c_j everywhere, which the certificate checks from the stored
coefficients alone.

Fit (``fit_speed``): along a rollout of f, ℓ = log V decreases monotonically, and the time the
re-timed rollout needs is ∫ u(ℓ(τ)) dτ, linear in c. Per demonstration d and basis j,
a_dj = ∫ B_j(ℓ(τ)) dτ over the rollout of f from the demo's start until it converges, and
b_dj = ∫ B_j(L_d(t)) dt over the demo until it converges (L_d(t) = max over t' ≥ t of its log V:
the highest level still to come). c solves a bounded least-squares problem: Σ_j a_dj c_j ≈ D_d
(the demo's total time), a_dj c_j ≈ b_dj (its pace at every level, weighted less), and a smoothness term;
then c is shrunk until every rollout converges within ``target_ratio`` × its demo's time (a demo
that never comes within the radius counts until it ends, as near as it came; when f alone is within
``target_ratio`` of every demo, no factor is fitted: σ ≡ 1). Each c_j
is bounded below so that s never drives a rollout faster than ``peak_ratio`` × the demonstrated
peak speed (where f alone is faster, s stays 1 there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Default bound s_max on the speed factor.
S_MAX = 10.0


@dataclass(frozen=True)
class SpeedFactor:
    """s(V) = 1 / Σ_j pace_j B_j(clip(log V, lo, hi)).

    lo, hi: the range of log V (V dimensionless, scaled units) the spline spans; pace: (m + 2,)
    coefficients, in (0, 1] for s ≥ 1 (checked by :func:`lpvds.certificate.check`, not here).
    """

    lo: float
    hi: float
    pace: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "pace", np.asarray(self.pace, dtype=float))
        if self.pace.ndim != 1 or len(self.pace) < 3:
            raise ValueError(f"pace must have shape (m + 2,) with m ≥ 1, got {self.pace.shape}")
        if not (np.isfinite(self.lo) and np.isfinite(self.hi) and self.hi > self.lo):
            raise ValueError(f"need finite lo < hi, got {self.lo}, {self.hi}")

    @property
    def m(self) -> int:
        return len(self.pace) - 2

    @property
    def s_min(self) -> float:
        """A lower bound of s over all states, 1 / max pace_j."""
        return float(1.0 / self.pace.max())

    @property
    def s_max(self) -> float:
        """An upper bound of s over all states, 1 / min pace_j."""
        return float(1.0 / self.pace.min())

    def pace_of(self, v: np.ndarray) -> np.ndarray:
        """u = 1/s (M,) for V values v (M,); V = 0 (the target) is clipped to lo."""
        v = np.asarray(v, dtype=float)
        if v.size == 1:        # one state (the 1 kHz loop): plain floats, a few µs
            return np.full(v.shape, self._pace_scalar(float(v.reshape(-1)[0])))
        t, i = self._cell(v)
        r = t - i
        c = self.pace
        return c[i] * (0.5 * (1 - r) ** 2) + c[i + 1] * (0.5 + r - r * r) + c[i + 2] * (0.5 * r * r)

    def _pace_scalar(self, v: float) -> float:
        ell = math.log(v) if v > 1e-300 else math.log(1e-300)   # NaN (never from a finite state) → lo
        t = (ell - self.lo) * (self.m / (self.hi - self.lo))
        t = min(max(t, 0.0), float(self.m)) if t == t else 0.0
        i = min(int(t), self.m - 1)
        r = t - i
        c = self.pace
        return float(c[i] * (0.5 * (1 - r) ** 2) + c[i + 1] * (0.5 + r - r * r) + c[i + 2] * (0.5 * r * r))

    def __call__(self, v: np.ndarray) -> np.ndarray:
        """s (M,) for V values v (M,)."""
        return 1.0 / self.pace_of(v)

    def basis(self, v: np.ndarray) -> np.ndarray:
        """B (M, m + 2): u(v) = B @ pace."""
        t, i = self._cell(v)
        r = t - i
        B = np.zeros((len(t), self.m + 2))
        rows = np.arange(len(t))
        B[rows, i] = 0.5 * (1 - r) ** 2
        B[rows, i + 1] = 0.5 + r - r * r
        B[rows, i + 2] = 0.5 * r * r
        return B

    def _cell(self, v):
        """(t, i): position in units of intervals, clipped to [0, m], and its interval (ufuncs only:
        np.clip and np.errstate cost tens of µs on small arrays)."""
        ell = np.log(np.fmax(np.asarray(v, dtype=float), 1e-300))   # fmax: V = 0 and NaN → lo
        t = np.minimum(np.fmax((ell - self.lo) * (self.m / (self.hi - self.lo)), 0.0), float(self.m))
        return t, np.minimum(t.astype(np.intp), self.m - 1)

    def to_arrays(self) -> dict:
        return {"speed.range": np.array([self.lo, self.hi]), "speed.pace": self.pace.copy()}

    @classmethod
    def from_arrays(cls, arrays: dict) -> "SpeedFactor":
        r = np.asarray(arrays["speed.range"], dtype=float)
        if r.shape != (2,):
            raise ValueError(f"field speed.range has shape {r.shape}, expected (2,)")
        p = np.asarray(arrays["speed.pace"], dtype=float)
        if p.ndim != 1 or len(p) < 3 or not np.isfinite(p).all():
            raise ValueError(f"field speed.pace must be a finite (m + 2,) array with m ≥ 1, got shape {p.shape}")
        return cls(float(r[0]), float(r[1]), p)


@dataclass(frozen=True)
class SpeedSettings:
    """s_max: bound on s; intervals: m, the spline's intervals over the range of log V;
    target_ratio: each rollout's time to converge at most this × its demo's (the fit aims at 1);
    profile: weight of matching the demonstrator's time at every level of V (against 1 for the total
    times; higher values follow the demos' pace more closely but, where rollouts leave the demos,
    distort the velocities at the demo states); smooth: weight of the second differences of the
    coefficients; tol: convergence radius [data unit]; peak_ratio: rollouts of s f no faster than
    this × the demonstrated peak speed; rtol: of the rollouts."""

    s_max: float = S_MAX
    intervals: int = 24
    target_ratio: float = 1.1
    smooth: float = 0.05
    tol: float = 1e-3
    peak_ratio: float = 1.0
    rtol: float = 1e-4
    profile: float = 0.1


@dataclass(frozen=True)
class SpeedFit:
    """The fitted factor (None when f alone is within ``target_ratio`` of every demo: σ ≡ 1) and
    what it predicts per demo: base_s (rollout of f), demo_s (the demo), fitted_s (rollout of s f,
    computed along f's rollout), in seconds (to the demo's own radius: tol, or where it ends when it
    never gets within tol)."""

    speed: SpeedFactor | None
    base_s: np.ndarray
    demo_s: np.ndarray
    fitted_s: np.ndarray

    def summary(self) -> dict:
        lo, hi = (1.0, 1.0) if self.speed is None else (self.speed.s_min, self.speed.s_max)
        return {"s_min": lo, "s_max": hi,
                "ratio_before": float(np.max(self.base_s / self.demo_s)),
                "ratio_after": float(np.max(self.fitted_s / self.demo_s))}


def _converge_index(dist: np.ndarray, tol: float) -> int:
    """Index of the first sample of the final stretch within tol (len if never)."""
    out = np.flatnonzero(dist > tol)
    return 0 if not out.size else int(out[-1] + 1)


def _integrate(f_scaled, x0: np.ndarray, scale: np.ndarray, tol: float, t_max: float, rtol: float, dt: float):
    """Rollouts of scaled ẋ = f(x) from the rows of x0 until all are within tol/2 [data unit]."""
    from scipy.integrate import solve_ivp
    D, n = x0.shape

    def rhs(_, y):
        return f_scaled(y.reshape(D, n)).ravel()

    def all_in(_, y):
        return np.linalg.norm(y.reshape(D, n) * scale, axis=1).max() - tol / 2

    all_in.terminal = True
    sol = solve_ivp(rhs, (0.0, t_max), x0.ravel(), method="RK45", rtol=rtol, atol=rtol * 1e-3,
                    dense_output=True, events=[all_in])
    t = np.arange(0.0, float(sol.t[-1]) + dt / 2, dt)
    return t, sol.sol(t).T.reshape(len(t), D, n)


def fit_speed(f_scaled, V_scaled, demos_x: list[np.ndarray], demos_t: list[np.ndarray], scale: np.ndarray,
              settings: SpeedSettings = SpeedSettings(), demos_x_dot: list[np.ndarray] | None = None) -> SpeedFit:
    """Fit s for the LPV-DS ``f_scaled`` (scaled states (M, n) → ẋ) with Lyapunov function
    ``V_scaled``; demos_x: scaled demo states (T_d, n) (target at the origin), demos_t their times [s];
    scale (n,): data units per scaled unit (the convergence radius is in data units); demos_x_dot:
    their scaled velocities (for the peak speed; by default differences of demos_x)."""
    st = settings
    if demos_x_dot is None:
        demos_x_dot = [np.gradient(x, t, axis=0) if len(x) > 1 else np.zeros_like(x) for x, t in zip(demos_x, demos_t)]
    peak = max(float(np.linalg.norm(v * scale, axis=1).max()) for v in demos_x_dot)
    starts = np.array([x[0] for x in demos_x])
    demo_s, demo_ell, demo_dt, radius = [], [], [], []
    for x, t in zip(demos_x, demos_t):
        t = np.asarray(t, dtype=float) - t[0]
        dist = np.linalg.norm(x * scale, axis=1)
        # a demo that never comes within tol is compared where it ends (as near as it came)
        radius.append(max(st.tol, float(dist[-1]) * (1 + 1e-9)))
        k = min(_converge_index(dist, radius[-1]), len(x) - 1)
        demo_s.append(max(float(t[k]), 1e-6))
        with np.errstate(divide="ignore"):
            ell = np.log(V_scaled(x[:k + 1]))
        demo_ell.append(np.maximum.accumulate(ell[::-1])[::-1])   # the highest level still to come
        demo_dt.append(t[:k + 1])
    demo_s = np.array(demo_s)
    dt = max(1e-3, float(np.min(demo_s)) / 500)
    t_max = max(120.0, 20 * float(demo_s.max()))
    tau, y = _integrate(f_scaled, starts, scale, st.tol, t_max, st.rtol, dt)
    base_idx = [_converge_index(np.linalg.norm(y[:, d] * scale, axis=1), r) for d, r in enumerate(radius)]
    base_s = np.array([tau[min(k, len(tau) - 1)] for k in base_idx])
    if np.max(base_s / demo_s) <= st.target_ratio:  # f alone is as brisk as the demos: no factor (σ ≡ 1)
        return SpeedFit(None, base_s, demo_s, base_s)
    roll_ell = [np.log(np.maximum(V_scaled(y[:k + 1, d]), 1e-300)) for d, k in enumerate(base_idx)]

    finite = np.concatenate([e[np.isfinite(e)] for e in roll_ell + demo_ell])
    lo, hi = float(finite.min()), float(finite.max())
    hi = max(hi, lo + 1.0)
    m = st.intervals
    probe = SpeedFactor(lo, hi, np.ones(m + 2))
    E = np.zeros((m + 2, m))                       # tied ends: c = E θ, c_0 = c_1, c_m = c_{m+1}
    E[0, 0] = 1.0
    E[1:m + 1] = np.eye(m)
    E[m + 1, m - 1] = 1.0

    def time_in_basis(B, t):
        return np.trapezoid(B, t, axis=0) if len(t) > 1 else np.zeros(m + 2)

    B_roll = [probe.basis(np.exp(e)) for e in roll_ell]
    a = np.array([time_in_basis(B, tau[:len(B)]) for B in B_roll]) @ E            # (D, m)
    # lower bounds: where f moves at speed v, s ≤ peak_ratio·peak / v, i.e. c_j ≥ v / (peak_ratio·peak)
    lb = np.full(m + 2, 1.0 / st.s_max)
    for d, B in enumerate(B_roll):
        v = np.linalg.norm(np.gradient(y[:len(B), d], tau[:len(B)], axis=0) * scale, axis=1) if len(B) > 1 else np.zeros(1)
        need = np.where(B > 0, v[:, None] / (st.peak_ratio * peak), 0.0).max(axis=0)
        lb = np.maximum(lb, need)
    lb_theta = lb[1:m + 1].copy()                    # θ_j is c_{j+1}, and c_0 = θ_0, c_{m+1} = θ_{m-1}
    lb_theta[0], lb_theta[-1] = max(lb_theta[0], lb[0]), max(lb_theta[-1], lb[m + 1])
    lb_theta = np.minimum(lb_theta, 1.0)
    b = np.array([time_in_basis(probe.basis(np.exp(e)), t) for e, t in zip(demo_ell, demo_dt)]) @ E
    b = b * (demo_s / np.maximum(b.sum(axis=1), 1e-12))[:, None]              # Σ_j b_dj = D_d exactly

    from scipy.optimize import lsq_linear
    w = 1.0 / demo_s[:, None]
    pw = np.sqrt(st.profile)
    rows = [pw * ((a * w)[:, :, None] * np.eye(m)[None]).reshape(-1, m), a * w,   # a_dj θ_j ≈ b_dj, Σ_j ≈ D_d
            np.sqrt(st.smooth) * np.diff(np.eye(m), 2, axis=0)]
    rhs = [pw * (b * w).ravel(), np.ones(len(a)), np.zeros(m - 2)]
    rows, rhs = np.concatenate(rows), np.concatenate(rhs)
    upper = np.ones(m)
    lb_theta = np.minimum(lb_theta, upper - 1e-12)
    theta = np.clip(lsq_linear(rows, rhs, bounds=(lb_theta, upper)).x, lb_theta, upper)
    for _ in range(20):                              # shrink until every rollout is within target_ratio
        ratio = (a @ theta) / demo_s
        if ratio.max() <= st.target_ratio or np.all(theta <= lb_theta):
            break
        theta = np.clip(theta * (st.target_ratio / ratio.max()) * 0.999, lb_theta, upper)
    speed = SpeedFactor(lo, hi, np.clip(E @ theta, 1.0 / st.s_max, 1.0))
    return SpeedFit(speed, base_s, demo_s, a @ theta)
