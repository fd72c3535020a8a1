"""A state-dependent speed factor: the learned motion runs ẋ = s(x) f(x) with s ≥ 1
(σ in :mod:`lpvds.model`, where s is the scaling).

Why it keeps the certificate: wherever the LPV-DS f has V̇ + ξV ≤ 0,
s ∇V·f + ξV = s (∇V·f + ξV) − (s − 1) ξV ≤ 0 when s ≥ 1, so every LMI of the model still proves
the same ξ, and the paths are those of f (s only re-times them).

Why it is needed: an LPV-DS decays exponentially near the target, so a rollout creeps in
(10-28 s on the Panda tasks) where the demonstrator stops in 8-10 s. s(x) depends on x through
V(x) (scaled units) and, where rollouts from different starts need different paces at the same
level of V, through a partition of unity γ_k(x) (the gate):

    s(x) = 1 / u(x),   u(x) = Σ_k γ_k(x) Σ_j c_kj B_j(clip(log V(x), lo, hi)),

with B_j the uniform quadratic B-splines on [lo, hi] (m intervals, m + 2 coefficients per gate
component; the end coefficients are tied, so that u is C¹ also where the argument is clipped). The
B_j and the γ_k are ≥ 0 and each sum to one, so u lies between the smallest and the largest
coefficient: every "pace" coefficient c_kj ∈ (0, 1] gives 1 ≤ s ≤ 1 / min c everywhere, which the
certificate checks from the stored coefficients alone (whatever the gate is). Without a gate K = 1.

The gate, one of two kinds:

* on f's decay rate r(x) = −V̇/V = −∇V·f / V [1/s] (``rate``): γ_k are quadratic B-splines in
  clip(log r, lo_r, hi_r). Where f's rollout creeps (it left the demos, or a direction the demos
  never excited decays slowly near the target) r is small; at the demo states, where f moves as the
  demonstrator did, it is large. So the factor can speed up the creeping stretches and leave the
  demo states alone, wherever they are. γ is a function of x through f and V alone: nothing is
  fitted but the range (the 1st to 99th percentile of log r over the demos and f's rollouts).
* on the state (``gate``): a Gaussian mixture on the scaled state, fitted on the demo states and
  on the stretches of f's rollouts that leave them, so that where a rollout strays (and f is slow
  there) its own component can speed it up without speeding up the demos' states.

Fit (``fit_speed``): the paths of s f are those of f, re-timed, and the time a re-timed rollout
needs is ∫ u(x(τ)) dτ along f's rollout, linear in c. Per demonstration d and feature (k, j),
a_d,kj = ∫ γ_k B_j dτ over the rollout of f from the demo's start until it converges, and
b_d,kj = ∫ γ_k B_j(L_d(t)) dt over the demo until it converges (L_d(t) = max over t' ≥ t of its
log V: the highest level still to come). c solves a small quadratic programme (Clarabel, called directly):
Σ a_d c ≈ D_d (the demo's total time) and a_d,kj c_kj ≈ b_d,kj (its pace at every level, weighted
less), a smoothness term over j, subject to every rollout converging within ``target_ratio`` × its
demo's time (a demo that never comes within the radius counts until it ends, as near as it came;
when f alone is within ``target_ratio`` of every demo, no factor is fitted: σ ≡ 1; a rollout
that cannot be brought within it costs a large linear penalty instead). s never drives a rollout
faster than ``peak_ratio`` × the demonstrated peak speed: at every sampled state of f's rollouts
(the most demanding one per rollout and quarter interval of log V, and of log r when gated on the
rate), u ≥ ‖f‖ / (peak_ratio × peak),
a linear row in c (where f alone is faster, s ≤ 1 + ``peak_slack`` there).

The velocity term: σ re-times the rollouts, but it also changes the field at the demo states,
where f was fitted to the demonstrated velocities q̇. The cost therefore also holds
``velocity`` × Σ‖q̇ − s f‖² / Σ‖q̇‖² over the demo states, with s = 1/u linearised in u
(Gauss-Newton, ``velocity_iterations`` passes from the pace each state asks for, f·q̇ / ‖f‖²),
and ``fit_speed`` raises its weight (×10 per step, then bisected) until the caller's guard
(``limit``) keeps the factor as fitted, and then raises it further while the rollouts stay within
``target_ratio``. Three factors are fitted so (V alone, gated on the rate, gated on the state); of
those within the target the one that changes f least at the demo states is kept. Where none is, the
three are fitted again with the bounds relaxed (s ≤ 100, then rollouts up to 1.5× the demonstrated
peak speed), and the best kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from lpvds import defaults
from lpvds.mixture import Mixture, fit_mixture

#: Default bound s_max on the speed factor.
S_MAX = defaults.S_MAX
#: The bound it is raised to where S_MAX cannot bring the rollouts within the target (SpeedSettings.relaxed).
S_MAX_RAISED = defaults.S_MAX_RAISED
#: Then, where that cannot either, the rollouts may run this × the demonstrated peak speed, and never faster: a
#: robot asked for a motion faster than it was shown is asked for more than its demonstrator checked.
PEAK_RELAXED = defaults.PEAK_RELAXED


def spline_basis(t: np.ndarray, lo: float, hi: float, m: int) -> np.ndarray:
    """(M, m + 2): the uniform quadratic B-splines on [lo, hi] (m intervals) at t (M,), clipped to
    [lo, hi] (NaN → lo); each row ≥ 0 and sums to one."""
    u = np.minimum(np.fmax((np.asarray(t, dtype=float) - lo) * (m / (hi - lo)), 0.0), float(m))
    i = np.minimum(u.astype(np.intp), m - 1)
    r = u - i
    B = np.zeros((len(u), m + 2))
    rows = np.arange(len(u))
    B[rows, i] = 0.5 * (1 - r) ** 2
    B[rows, i + 1] = 0.5 + r - r * r
    B[rows, i + 2] = 0.5 * r * r
    return B


def decay_rate(v: np.ndarray, v_dot: np.ndarray) -> np.ndarray:
    """r = −V̇ / V [1/s] (M,) from V (M,) and V̇ = ∇V·f (M,) of the LPV-DS f (not of σ f): how fast f
    brings V down where it is; 0 where V̇ ≥ 0 or V = 0 (the target)."""
    v, v_dot = np.asarray(v, dtype=float), np.asarray(v_dot, dtype=float)
    r = np.zeros(np.broadcast_shapes(v.shape, v_dot.shape))
    np.divide(-v_dot, v, out=r, where=v > 0)        # ufuncs only: np.errstate costs tens of µs
    return np.fmax(r, 0.0)                            # fmax: NaN and r < 0 → 0


def _scalar_cell(value: float, lo: float, hi: float, m: int) -> tuple[int, tuple[float, float, float]]:
    """(i, (B_i, B_i+1, B_i+2)) of :func:`spline_basis` at log(value) for one value, with plain floats."""
    ell = math.log(value) if value > 1e-300 else math.log(1e-300)   # NaN (never from a finite state) → lo
    t = (ell - lo) * (m / (hi - lo))
    t = min(max(t, 0.0), float(m)) if t == t else 0.0
    i = min(int(t), m - 1)
    f = t - i
    return i, (0.5 * (1 - f) ** 2, 0.5 + f - f * f, 0.5 * f * f)


@dataclass(frozen=True)
class SpeedFactor:
    """s(x) = 1 / Σ_k γ_k(x) Σ_j pace_kj B_j(clip(log V(x), lo, hi)).

    lo, hi: the range of log V (V dimensionless, scaled units) the spline spans; pace: (K, m + 2)
    coefficients (or (m + 2,) for K = 1), in (0, 1] for s ≥ 1 (checked by
    :func:`lpvds.certificate.check`, not here). γ (K components, a partition of unity), one of:
    rate (lo_r, hi_r): the uniform quadratic B-splines (K − 2 intervals) on clip(log r(x), lo_r,
    hi_r), r = −V̇/V [1/s] the decay rate of the LPV-DS f at x (:func:`decay_rate`); gate: a mixture
    on the scaled state (n,); neither: K = 1, s depends on V alone. peak: the demonstrations' peak
    speed ‖q̇‖ [data unit/s] the factor was fitted against (None: not recorded), which the robot's
    loop takes as its speed scale (``runtime.simulation.speed_cap``).
    """

    lo: float
    hi: float
    pace: np.ndarray
    gate: Mixture | None = None
    rate: tuple[float, float] | None = None
    peak: float | None = None

    def __post_init__(self):
        pace = np.asarray(self.pace, dtype=float)
        object.__setattr__(self, "pace", pace.reshape(1, -1) if pace.ndim == 1 else pace)
        if self.gate is not None and self.rate is not None:
            raise ValueError("a speed factor is gated on the state (gate) or on f's decay rate (rate), not both")
        K = (1 if self.gate is None else self.gate.n_components) if self.rate is None else self.pace.shape[0]
        if self.pace.ndim != 2 or self.pace.shape[1] < 3 or self.pace.shape[0] != K or (self.rate is not None and K < 3):
            raise ValueError(f"pace must have shape (K, m + 2) with m ≥ 1 and K = {K} (the gate's components; "
                             f"≥ 3 on the decay rate), got {np.asarray(self.pace).shape}")
        if not (np.isfinite(self.lo) and np.isfinite(self.hi) and self.hi > self.lo):
            raise ValueError(f"need finite lo < hi, got {self.lo}, {self.hi}")
        if self.rate is not None:
            r = tuple(float(v) for v in self.rate)
            if len(r) != 2 or not (np.isfinite(r).all() and r[1] > r[0]):
                raise ValueError(f"rate must be a finite range (lo, hi) of log r with lo < hi, got {self.rate}")
            object.__setattr__(self, "rate", r)
        if self.peak is not None and not (np.isfinite(self.peak) and self.peak > 0):
            raise ValueError(f"peak must be a finite speed > 0, got {self.peak}")

    @property
    def m(self) -> int:
        """The spline's number of intervals (pace has m + 2 columns)."""
        return self.pace.shape[1] - 2

    @property
    def s_min(self) -> float:
        """A lower bound of s over all states, 1 / max pace."""
        return float(1.0 / self.pace.max())

    @property
    def s_max(self) -> float:
        """An upper bound of s over all states, 1 / min pace."""
        return float(1.0 / self.pace.min())

    def weights(self, x: np.ndarray | None, r: np.ndarray | None, count: int) -> np.ndarray:
        """γ (M, K) at the scaled states x (M, n) (a gate) or decay rates r (M,) [1/s] (rate); ones (M, 1)
        without either."""
        if self.rate is not None:
            if r is None:
                raise ValueError("this speed factor is gated on f's decay rate: it needs r = −V̇/V as well as V")
            with np.errstate(divide="ignore"):
                return spline_basis(np.log(np.asarray(r, dtype=float).reshape(-1)), *self.rate, len(self.pace) - 2)
        if self.gate is None:
            return np.ones((count, 1))
        if x is None:
            raise ValueError("this speed factor has a gate: it needs the scaled state x as well as V")
        return self.gate.gamma(np.atleast_2d(np.asarray(x, dtype=float)))

    def pace_of(self, v: np.ndarray, x: np.ndarray | None = None, r: np.ndarray | None = None) -> np.ndarray:
        """u = 1/s (M,) for V values v (M,) at scaled states x (M, n) (needed with a gate) with f's decay
        rates r (M,) [1/s] there (needed when gated on the rate); V = 0 (the target) is clipped to lo."""
        v = np.asarray(v, dtype=float)
        if v.size == 1 and self.gate is None:   # one state (the 1 kHz loop): plain floats, a few µs
            return np.full(v.shape, self._pace_scalar(float(v.reshape(-1)[0]),
                                                      None if r is None else float(np.reshape(r, -1)[0])))
        t, i = self._cell(v.reshape(-1))
        f = t - i
        c = self.weights(x, r, len(t)) @ self.pace                               # (M, m + 2)
        rows = np.arange(len(t))
        u = (c[rows, i] * (0.5 * (1 - f) ** 2) + c[rows, i + 1] * (0.5 + f - f * f)
             + c[rows, i + 2] * (0.5 * f * f))
        return u.reshape(v.shape)

    def _pace_scalar(self, v: float, r: float | None) -> float:
        i, b = _scalar_cell(v, self.lo, self.hi, self.m)
        p = self._pace_rows
        if self.rate is None:
            c = p[0]
        else:
            if r is None:
                raise ValueError("this speed factor is gated on f's decay rate: it needs r = −V̇/V as well as V")
            k, g = _scalar_cell(r, self.rate[0], self.rate[1], len(p) - 2)
            c = [g[0] * a + g[1] * b_ + g[2] * d for a, b_, d in zip(p[k][i:i + 3], p[k + 1][i:i + 3], p[k + 2][i:i + 3])]
            return float(c[0] * b[0] + c[1] * b[1] + c[2] * b[2])
        return float(c[i] * b[0] + c[i + 1] * b[1] + c[i + 2] * b[2])

    @cached_property
    def _pace_rows(self) -> list[list[float]]:
        """pace as nested lists of floats: the one-state path reads 9 of them (plain floats: µs)."""
        return self.pace.tolist()

    def __call__(self, v: np.ndarray, x: np.ndarray | None = None, r: np.ndarray | None = None) -> np.ndarray:
        """s (M,) for V values v (M,) at scaled states x (M, n) (needed with a gate), f's decay rates r
        (M,) [1/s] there (needed when gated on the rate)."""
        return 1.0 / self.pace_of(v, x, r)

    def basis(self, v: np.ndarray) -> np.ndarray:
        """B (M, m + 2): the level features at V values v (M,); u = Σ_k γ_k (B @ pace_k)."""
        with np.errstate(divide="ignore"):
            return spline_basis(np.log(np.fmax(np.asarray(v, dtype=float), 1e-300)), self.lo, self.hi, self.m)

    def _cell(self, v):
        """(t, i): position in units of intervals, clipped to [0, m], and its interval (ufuncs only:
        np.clip and np.errstate cost tens of µs on small arrays)."""
        ell = np.log(np.fmax(np.asarray(v, dtype=float), 1e-300))   # fmax: V = 0 and NaN → lo
        t = np.minimum(np.fmax((ell - self.lo) * (self.m / (self.hi - self.lo)), 0.0), float(self.m))
        return t, np.minimum(t.astype(np.intp), self.m - 1)

    def to_arrays(self) -> dict:
        """The arrays a model file stores: speed.range (2,), speed.pace (m + 2,) or (K, m + 2), and with a
        rate gate speed.rate (2,), with a gate on the state speed.gate.weights (K,), .means (K, n),
        .precisions_cholesky (K, n, n); speed.peak (1,) when recorded."""
        out = {"speed.range": np.array([self.lo, self.hi]),
               "speed.pace": self.pace[0].copy() if len(self.pace) == 1 else self.pace.copy()}
        if self.peak is not None:
            out["speed.peak"] = np.array([self.peak])
        if self.rate is not None:
            out["speed.rate"] = np.array(self.rate)
        if self.gate is not None:
            out.update({"speed.gate.weights": self.gate.weights.copy(), "speed.gate.means": self.gate.means.copy(),
                        "speed.gate.precisions_cholesky": self.gate.precisions_cholesky.copy()})
        return out

    @classmethod
    def from_arrays(cls, arrays: dict) -> "SpeedFactor":
        """The factor from :meth:`to_arrays`'s arrays, shapes checked (ValueError naming the field)."""
        peak = None
        if "speed.peak" in arrays:
            pk = np.asarray(arrays["speed.peak"], dtype=float)
            if pk.shape != (1,) or not (np.isfinite(pk).all() and pk[0] > 0):
                raise ValueError(f"field speed.peak must be one finite speed > 0, got shape {pk.shape}")
            peak = float(pk[0])
        r = np.asarray(arrays["speed.range"], dtype=float)
        if r.shape != (2,):
            raise ValueError(f"field speed.range has shape {r.shape}, expected (2,)")
        p = np.asarray(arrays["speed.pace"], dtype=float)
        if p.ndim not in (1, 2) or p.shape[-1] < 3 or not np.isfinite(p).all():
            raise ValueError(f"field speed.pace must be a finite (m + 2,) or (K, m + 2) array with m ≥ 1, "
                             f"got shape {p.shape}")
        keys = ("speed.gate.weights", "speed.gate.means", "speed.gate.precisions_cholesky")
        present = [k for k in keys if k in arrays]
        if present and len(present) < len(keys):
            raise ValueError(f"fields {', '.join(keys)} come together; {', '.join(set(keys) - set(present))} missing")
        gate = None
        if present:
            w, mu, U = (np.asarray(arrays[k], dtype=float) for k in keys)
            K = len(w)
            if not (w.ndim == 1 and mu.ndim == 2 and mu.shape[0] == K and U.shape == (K, mu.shape[1], mu.shape[1])
                    and np.isfinite(w).all() and np.isfinite(mu).all() and np.isfinite(U).all() and np.all(w > 0)
                    and np.all(np.abs(np.diagonal(U, axis1=1, axis2=2)) > 0)):
                raise ValueError(f"fields speed.gate.*: weights (K,) > 0, means (K, n), precisions_cholesky "
                                 f"(K, n, n) finite and invertible expected, got {w.shape}, {mu.shape}, {U.shape}")
            gate = Mixture(w, mu, U)
        rate = None
        if "speed.rate" in arrays:
            rate = np.asarray(arrays["speed.rate"], dtype=float)
            if gate is not None or rate.shape != (2,) or not (np.isfinite(rate).all() and rate[1] > rate[0]):
                raise ValueError(f"field speed.rate must be a finite range (lo < hi) of shape (2,), without "
                                 f"speed.gate.*, got shape {rate.shape}")
            if p.ndim != 2 or len(p) < 3:
                raise ValueError(f"field speed.pace must have K ≥ 3 rows with speed.rate (one per rate spline), "
                                 f"got shape {p.shape}")
            return cls(float(r[0]), float(r[1]), p, rate=(float(rate[0]), float(rate[1])), peak=peak)
        K = 1 if gate is None else gate.n_components
        if (p.shape[0] if p.ndim == 2 else 1) != K:
            raise ValueError(f"field speed.pace has {p.shape[0] if p.ndim == 2 else 1} rows of coefficients, one per "
                             f"component of the gate expected ({K})")
        return cls(float(r[0]), float(r[1]), p, gate, peak=peak)


@dataclass(frozen=True)
class SpeedSettings:
    """s_max: bound on s; intervals: m, the spline's intervals over the range of log V;
    target_ratio: each rollout's time to converge at most this × its demo's (the fit aims at 1);
    profile: weight of matching the demonstrator's time at every level of V (against 1 for the total
    times; higher values follow the demos' pace more closely but, where rollouts leave the demos,
    distort the velocities at the demo states); smooth: weight of the second differences of the
    coefficients; tol: convergence radius [data unit]; peak_ratio: rollouts of s f no faster than
    this × the demonstrated peak speed (peak_slack: where f alone is faster, s ≤ 1 + peak_slack);
    relaxed: (s_max, peak_ratio) pairs tried in turn while no factor brings the rollouts within
    target_ratio, the best kept (an f that decays exponentially where the demonstrator stopped in
    finite time can need σ > 10 near the target: G1's monolithic f rolls out 10.7× slower than its
    demos; and where rollouts from different starts pass the same levels of V and r at different speeds,
    the peak rows of the fast ones keep the slow ones slow: Baxter's monolithic carry); near_miss: a fit
    within this ratio is replaced by a relaxed one only if that changes f no more at the demo states
    (a few hundredths over the target are not worth a factor that changes the field more, and may run
    faster than the demonstrator); unfaithful: (ratio, slack): a fit within the target whose σf has
    more than ratio × f's velocity error at the demo states + slack is tried under the relaxed bounds too (the
    same f, 0.018 on Baxter's carry, got σf 0.071 within the target at σ ≤ 10 in one run, 0.018 under the relaxed
    bounds in another); rtol: of the rollouts; gate_components: K of the gate γ (1: s depends on V alone; on the state at
    most one per demo and rollout that leaves them); gates: the kinds of gate fitted besides K = 1
    ("rate": on f's decay rate, needs fit_speed's rate; "state": a mixture on the state);
    faithful: within the target, raise the velocity weight further (:func:`_faithful`: ×10 up to
    faithful_steps times, then faithful_bisections bisections);
    gate_on_rollouts: fit the state's γ on the stretches of f's rollouts
    that leave the demos (farther from every demo state than off_demos × their distance to the
    target) as well as on the demos; velocity: the first
    weight of the velocity error Σ‖q̇ − s f‖² / Σ‖q̇‖² at the demo states (against 1 for the total
    times, 1e3 per unit of a rollout's lateness), raised ×10 up to velocity_steps times and then
    bisected velocity_bisections times against the guard; velocity_iterations: Gauss-Newton passes;
    velocity_points: demo states it is evaluated on (evenly thinned)."""

    s_max: float = S_MAX
    relaxed: tuple[tuple[float, float], ...] = ((S_MAX_RAISED, 1.0), (S_MAX_RAISED, PEAK_RELAXED))
    near_miss: float = 1.2
    unfaithful: tuple[float, float] = (2.0, 0.01)
    intervals: int = 24
    gate_components: int = 12
    gates: tuple[str, ...] = ("rate", "state")
    target_ratio: float = 1.1
    smooth: float = 0.05
    tol: float = 1e-3
    peak_ratio: float = 1.0
    rtol: float = 1e-4
    profile: float = 0.1
    velocity: float = 10.0
    velocity_steps: int = 4
    velocity_bisections: int = 3
    velocity_iterations: int = 2
    velocity_points: int = 2000
    gate_on_rollouts: bool = True
    off_demos: float = 0.1
    peak_slack: float = 0.05
    faithful: bool = True
    faithful_steps: int = 4
    faithful_bisections: int = 3


@dataclass(frozen=True)
class SpeedFit:
    """The fitted factor (None when f alone is within ``target_ratio`` of every demo: σ ≡ 1) and
    what it predicts per demo: base_s (rollout of f), demo_s (the demo), fitted_s (rollout of s f,
    computed along f's rollout), each (D,) in seconds [s] (to the demo's own radius: tol, or where it
    ends when it never gets within tol)."""

    speed: SpeedFactor | None
    base_s: np.ndarray
    demo_s: np.ndarray
    fitted_s: np.ndarray
    times: np.ndarray | None = None    # (D, K (m + 2)): f's rollout d's time in each feature γ_k B_j [s]
    velocity_error: object = None      # SpeedFactor | None → Σ‖q̇ − s f‖² / Σ‖q̇‖² at the (thinned) demo states
    bounds: tuple[float, float] = (S_MAX, 1.0)   # the (s_max, peak_ratio) it was fitted under

    def ratio(self, speed: SpeedFactor | None) -> float:
        """Max over demos of (rollout time of σ f) / (demo time) for ``speed``: this fit's factor or one
        with its gate and range and other pace (e.g. pulled toward 1); None: f alone."""
        if speed is None or self.times is None:
            return float(np.max(self.base_s / self.demo_s))
        return float(np.max(self.times @ speed.pace.ravel() / self.demo_s))

    def summary(self) -> dict:
        """{s_min, s_max (dimensionless), ratio_before, ratio_after (rollout / demo time), gate_components,
        gate ("rate": on f's decay rate, "state": a mixture on the state, "none": V alone), bound (the
        bound on s it was fitted under), peak_ratio (its rollouts' bound, × the demonstrated peak speed)}."""
        sp = self.speed
        lo, hi = (1.0, 1.0) if sp is None else (sp.s_min, sp.s_max)
        gate = "none" if sp is None or len(sp.pace) == 1 else ("rate" if sp.rate is not None else "state")
        return {"s_min": lo, "s_max": hi,
                "ratio_before": float(np.max(self.base_s / self.demo_s)),
                "ratio_after": float(np.max(self.fitted_s / self.demo_s)),
                "gate_components": 0 if sp is None else len(sp.pace), "gate": gate,
                "bound": float(self.bounds[0]), "peak_ratio": float(self.bounds[1])}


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
    end = float(sol.t[-1])
    t = np.minimum(np.arange(0.0, end + dt / 2, dt), end)   # the last sample at the end, not extrapolated past it
    return t, sol.sol(t).T.reshape(len(t), D, n)


def _fit_pace(aw: np.ndarray, bw: np.ndarray, lb: np.ndarray, K: int, m: int, st: SpeedSettings,
              extra: tuple[np.ndarray, np.ndarray] | None = None, floor: tuple[np.ndarray, np.ndarray] | None = None,
              cache: dict | None = None):
    """θ (K m,) of the quadratic programme in the module docstring, solved by Clarabel (None when it
    fails): aw, bw (D, K m) the rollouts' and demos' times per feature over each demo's time, lb (K m,)
    the lower bounds; extra: (H_v, g_v), a convex quadratic θᵀH_vθ + g_vᵀθ added to the cost (the
    velocity error at the demo states); floor: (G, h), rows G θ ≥ h (u at sampled states at least h).
    Variables z = (θ, late, t): late_d ≥ 0 is how far rollout d may end up past target_ratio, at a
    cost of 1e3 per unit; t_d = aw_d θ − 1 its total time's error (so that the cost's matrix stays as
    sparse as the features: Σ t² instead of the dense θᵀ awᵀaw θ). cache: a dict that keeps the constraints
    (they do not depend on the velocity term) between calls with the same aw, lb and floor."""
    import clarabel
    import scipy.sparse as sp
    D, nv = aw.shape
    D2 = sp.csr_matrix(np.kron(np.eye(K), np.diff(np.eye(m), 2, axis=0)))
    # cost θᵀHθ + gᵀθ + 1e3 Σ late + Σ t², with Σ_d Σ_kj (aw θ − bw)² = Σ_kj (q θ² − 2 r θ) + const (diagonal)
    H = sp.diags(st.profile * np.sum(aw ** 2, axis=0)) + st.smooth * (D2.T @ D2)
    g = -2.0 * st.profile * np.sum(aw * bw, axis=0)
    if extra is not None:
        H, g = H + extra[0], g + extra[1]
    H = sp.csc_matrix(H)
    P = sp.block_diag([sp.triu(H + H.T), sp.csc_matrix((D, D)), 2.0 * sp.identity(D)], format="csc")
    q = np.concatenate([g, np.full(D, 1e3), np.zeros(D)])
    if cache is not None and "A" in cache:
        A, b = cache["A"], cache["b"]
    else:
        A, b = _pace_constraints(aw, lb, st, floor)
        if cache is not None:
            cache.update(A=A, b=b)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    # tight: the same f must give the same σ to ~1e-9 (a model learned over Zenoh equals one learned here)
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-11
    cones = [clarabel.ZeroConeT(D), clarabel.NonnegativeConeT(len(b) - D)]
    solution = clarabel.DefaultSolver(P, q, A, b, cones, settings).solve()
    if solution.status not in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
        return None
    return np.asarray(solution.x[:nv], dtype=float)


def _pace_constraints(aw: np.ndarray, lb: np.ndarray, st: SpeedSettings, floor):
    """(A, b) of :func:`_fit_pace`'s constraints on z = (θ, late, t): the first D rows A z = b, the
    others A z ≤ b."""
    import scipy.sparse as sp
    D, nv = aw.shape
    I, Z, ZD = sp.identity(nv), sp.csc_matrix((nv, D)), sp.csc_matrix((D, D))
    A = sp.vstack([sp.hstack([sp.csc_matrix(aw), ZD, -sp.identity(D)]),            # aw θ − t = 1
                   sp.hstack([I, Z, Z]), sp.hstack([-I, Z, Z]),                      # lb ≤ θ ≤ 1
                   sp.hstack([sp.csc_matrix(aw), -sp.identity(D), ZD]),              # aw θ − late ≤ target_ratio
                   sp.hstack([sp.csc_matrix((D, nv)), -sp.identity(D), ZD])], format="csc")   # late ≥ 0
    b = np.concatenate([np.ones(D), np.ones(nv), -lb, np.full(D, st.target_ratio), np.zeros(D)])
    if floor is not None and len(floor[1]):                                   # G θ ≥ h
        A = sp.vstack([A, sp.hstack([-sp.csc_matrix(floor[0]), sp.csc_matrix((len(floor[1]), 2 * D))])],
                      format="csc")
        b = np.concatenate([b, -floor[1]])
    return A, b


def fit_speed(f_scaled, V_scaled, demos_x: list[np.ndarray], demos_t: list[np.ndarray], scale: np.ndarray,
              settings: SpeedSettings = SpeedSettings(), demos_x_dot: list[np.ndarray] | None = None,
              limit=None, rate=None) -> tuple[SpeedFit, SpeedFactor | None]:
    """Fit s for the LPV-DS ``f_scaled`` (scaled states (M, n) → ẋ) with Lyapunov function
    ``V_scaled``; demos_x: scaled demo states (T_d, n) (target at the origin), demos_t their times [s];
    scale (n,): data units per scaled unit (the convergence radius is in data units); demos_x_dot:
    their scaled velocities (for the peak speed and the velocity term; by default differences of demos_x);
    rate: scaled states (M, n) → f's decay rate r = −V̇/V (M,) [1/s] (:func:`decay_rate`), needed for
    the gate on the rate ("rate" in ``settings.gates``).

    limit: a guard that returns the factor to keep (the same object when it keeps it as fitted, or
    one pulled toward 1, or None); identity by default. Returns (the fit, the factor kept). The
    factors are fitted on the same rollouts: s of V alone (K = 1) and, per kind in ``settings.gates``,
    one gated with ``settings.gate_components`` components; of those whose rollouts are within
    ``target_ratio`` of the demos' times the one that changes f least at the demo states (velocity
    error) is kept, and when none is, the briskest. Each is refitted with the velocity term weighted more
    (:func:`_search`) while the guard pulls it toward 1; the one kept, within the target, then as
    long as it stays there (:func:`_faithful`). While none is within the target, all is redone on the
    same rollouts with the next bounds of ``settings.relaxed``, and the best kept (within the target and
    the least velocity error, else the briskest; a near miss only by a fit as faithful); so is a fit within
    the target whose σ changes f at the demo states far more than f's own error (``settings.unfaithful``)."""
    limit = limit or (lambda speed: speed)
    runs = _rollouts(f_scaled, V_scaled, demos_x, demos_t, scale, settings, demos_x_dot, rate)
    best = _fit_bounded(runs, limit, settings, rate is not None)
    for s_max, peak_ratio in settings.relaxed:
        if _rank(best, settings)[0] == 0 and not _unfaithful(best, settings):
            break
        relaxed = replace(settings, s_max=max(s_max, settings.s_max), peak_ratio=max(peak_ratio, settings.peak_ratio))
        candidate = _fit_bounded(runs, limit, relaxed, rate is not None)
        if _replaces(candidate, best, settings):
            best = candidate
    return best


def keep_speed(speed: SpeedFactor, f_scaled, V_scaled, demos_x: list[np.ndarray], demos_t: list[np.ndarray],
               scale: np.ndarray, settings: SpeedSettings = SpeedSettings(), demos_x_dot: list[np.ndarray] | None = None,
               *, peak_ratio: float = 1.0, rate=None) -> tuple[SpeedFit, SpeedFactor] | None:
    """An existing factor (a model's, when the model is updated: :meth:`lpvds.learner.LPVDS.update`) kept for a new
    LPV-DS ``f_scaled`` where it still does what a fit would ask of it: the rollouts of σ f from every demo start
    within ``settings.target_ratio`` of the demo's time, and nowhere faster than ``peak_ratio`` × the demonstrated
    peak speed (or than 1 + peak_slack × f where f alone is faster). Arguments as :func:`fit_speed`: demos_x,
    demos_x_dot lists of scaled (T_d, n) arrays, demos_t of (T_d,) [s], scale (n,); ``rate``: f's decay rate (M,)
    of states (M, n), for a factor gated on it. Returns (the fit, the factor with the demos' peak) or None: fit it anew
    (also where f alone is within the target: then no factor is needed)."""
    if demos_x_dot is None:
        demos_x_dot = [np.gradient(x, t, axis=0) if len(x) > 1 else np.zeros_like(x) for x, t in zip(demos_x, demos_t)]
    peak = max(float(np.linalg.norm(v * scale, axis=1).max()) for v in demos_x_dot)
    kept = replace(speed, peak=peak)
    st = settings
    demo_s, radius = [], []
    for x, t in zip(demos_x, demos_t):
        t = np.asarray(t, dtype=float) - t[0]
        dist = np.linalg.norm(x * scale, axis=1)
        radius.append(max(st.tol, float(dist[-1]) * (1 + 1e-9)))
        demo_s.append(max(float(t[min(_converge_index(dist, radius[-1]), len(x) - 1)]), 1e-6))
    demo_s = np.array(demo_s)
    dt = max(1e-3, float(np.min(demo_s)) / 500)
    t_max = max(120.0, 20 * float(demo_s.max()))
    starts = np.array([x[0] for x in demos_x])

    # σ is a scalar: σ f runs along f's paths, re-timed (dt / σ), so f's rollouts tell both
    tau, y = _integrate(f_scaled, starts, scale, st.tol, t_max, st.rtol, dt)
    T, D, n = y.shape
    xs = y.reshape(-1, n)
    sigma = kept(V_scaled(xs), xs, None if rate is None else rate(xs)).reshape(T, D)
    dtau = np.diff(tau)
    base_s, fitted_s = np.zeros(D), np.zeros(D)
    for d, r in enumerate(radius):
        k = min(_converge_index(np.linalg.norm(y[:, d] * scale, axis=1), r), T - 1)
        base_s[d] = tau[k]
        fitted_s[d] = float(np.sum(dtau[:k] * 2.0 / (sigma[:k, d] + sigma[1:k + 1, d])))   # ∫ dt / σ, trapezoids
    if np.max(base_s / demo_s) <= st.target_ratio or np.max(fitted_s / demo_s) > st.target_ratio + 0.01:
        return None
    f_speed = np.linalg.norm(f_scaled(xs) * scale, axis=1)
    if np.any(sigma.ravel() * f_speed > np.maximum(peak_ratio * peak, (1 + st.peak_slack) * f_speed) * (1 + 1e-6)):
        return None
    return SpeedFit(kept, base_s, demo_s, fitted_s, bounds=(speed.s_max, peak_ratio)), kept


def _unfaithful(fitted: tuple[SpeedFit, SpeedFactor | None], st: SpeedSettings) -> bool:
    """Whether the kept factor changes f at the demo states by more than ``unfaithful`` = (ratio, slack):
    σf's velocity error above ratio × f's + slack."""
    fit, kept = fitted
    if fit.velocity_error is None or kept is None:
        return False
    ratio, slack = st.unfaithful
    return fit.velocity_error(kept) > ratio * fit.velocity_error(None) + slack


def _replaces(new, old, st: SpeedSettings) -> bool:
    """Whether a fit under relaxed bounds replaces the one kept: it ranks better (:func:`_rank`), and, where
    the kept one misses the target by little (ratio ≤ ``near_miss``), it changes f no more at the demo states."""
    rank_new, rank_old = _rank(new, st), _rank(old, st)
    return rank_new < rank_old and (rank_old[0] > st.near_miss or rank_new[1] <= rank_old[1])


def _rank(fitted: tuple[SpeedFit, SpeedFactor | None], st: SpeedSettings) -> tuple[float, float]:
    """(0 within the target, else the kept factor's ratio to 2 decimals; velocity error at the demo
    states): smaller is better."""
    fit, kept = fitted
    ratio = fit.ratio(kept)
    error = fit.velocity_error(kept) if fit.velocity_error is not None else 0.0
    return (0.0 if ratio <= st.target_ratio + 0.01 else round(ratio, 2), error)


def _fit_bounded(runs, limit, settings: SpeedSettings, has_rate: bool) -> tuple[SpeedFit, SpeedFactor | None]:
    """:func:`fit_speed` with s ≤ settings.s_max: (the fit, the factor kept)."""
    within = settings.target_ratio + 0.01
    gates = [g for g in settings.gates if g != "rate" or has_rate] if settings.gate_components > 1 else []
    problems = [runs(1, None, settings)] + [runs(settings.gate_components, g, settings) for g in gates]
    cands = [(problem, _search(problem, limit, settings)) for problem in problems]   # (problem, (w, fit, kept))
    good = [c for c in cands if c[1][1].ratio(c[1][2]) <= within]
    if not good:
        return min((c[1][1:] for c in cands), key=lambda b: _rank(b, settings))
    problem, best = min(good, key=lambda c: _rank(c[1][1:], settings))
    if settings.faithful and best[2] is best[1].speed:
        best = _faithful(problem, limit, settings, best)
    return best[1:]


def _search(problem, limit, st: SpeedSettings):
    """(weight, fit, kept) of the least velocity weight (``velocity`` × 10^i, then bisected in log
    between the last refused and the first kept, when the refused one was within the target as
    fitted) whose factor the guard keeps as fitted; of those tried, the one whose kept factor is
    briskest."""
    within = st.target_ratio + 0.01
    tried, pulled, w = [], None, st.velocity
    for _ in range(st.velocity_steps + 1):
        fit = problem(w)
        tried.append((w, fit, limit(fit.speed)))
        if tried[-1][2] is fit.speed:            # kept as fitted: more weight only slows it down
            break
        pulled, w = (w, fit), w * 10.0
    else:
        w = None
    # bisect where the last weight refused was within the target as fitted (else nothing to gain)
    if (w is not None and pulled is not None and tried[-1][1].ratio(tried[-1][2]) > within
            and pulled[1].ratio(pulled[1].speed) <= within):
        pulled = pulled[0]
        for _ in range(st.velocity_bisections):
            mid = math.sqrt(pulled * w)
            fit = problem(mid)
            tried.append((mid, fit, limit(fit.speed)))
            pulled, w = (pulled, mid) if tried[-1][2] is fit.speed else (mid, w)
    return min(tried, key=lambda p: p[1].ratio(p[2]))


def _faithful(problem, limit, st: SpeedSettings, best):
    """From ``best`` (weight, fit, kept), kept as fitted and within the target: the velocity weight
    raised ×10 per step, then bisected in log, while the factor stays kept as fitted and within the
    target; of those, the one with the least velocity error at the demo states."""
    within = st.target_ratio + 0.01

    def trial(w):
        fit = problem(w)
        kept = limit(fit.speed)
        return (w, fit, kept), kept is fit.speed and fit.ratio(kept) <= within
    good, bad, last = [best], None, best
    for _ in range(st.faithful_steps):
        t, fine = trial(last[0] * 10.0)
        if not fine:
            bad = t
            break
        good.append(t)
        last = t
    if bad is not None:
        for _ in range(st.faithful_bisections):
            t, fine = trial(math.sqrt(last[0] * bad[0]))
            if fine:
                good.append(t)
                last = t
            else:
                bad = t
    if best[1].velocity_error is None:
        return good[-1]
    return min(good, key=lambda g: g[1].velocity_error(g[1].speed))


def _rollouts(f_scaled, V_scaled, demos_x, demos_t, scale, settings, demos_x_dot, rate=None):
    """f's rollouts from the demo starts and the demos' levels of V, computed once; returns a function
    of the gate's K, its kind and the settings (by default ``settings``; e.g. another s_max) that returns a function of the velocity term's weight that fits the factor on
    them (a SpeedFit)."""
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
        return lambda K, gate, bounded=st: (lambda w: SpeedFit(None, base_s, demo_s, base_s,
                                                               bounds=(bounded.s_max, bounded.peak_ratio)))
    roll_ell = [np.log(np.maximum(V_scaled(y[:k + 1, d]), 1e-300)) for d, k in enumerate(base_idx)]
    # the velocity term's samples: the demo states (evenly thinned), f there and the demonstrated velocity
    xs, vs = np.concatenate(demos_x), np.concatenate(demos_x_dot)
    stride = max(1, len(xs) // st.velocity_points)
    xs, vs = xs[::stride], vs[::stride]
    samples = (xs, np.log(np.maximum(V_scaled(xs), 1e-300)), f_scaled(xs) * scale, vs * scale)
    return lambda K, gate, bounded=st: _fit_factor(K, gate, bounded, demos_x, scale, peak, demo_s, demo_ell, demo_dt,
                                                   tau, y, base_s, roll_ell, samples, rate)


def _off_demos(demos_x: list[np.ndarray], runs: list[np.ndarray], rel: float) -> list[np.ndarray]:
    """The stretches of the rollouts (scaled states (T, n) each) farther from every demo state than
    ``rel`` × their distance to the target, for those rollouts that have at least 5 % of their samples
    there (the others follow the demos, whose states the gate already has)."""
    from scipy.spatial import cKDTree
    xs = np.concatenate(demos_x)
    tree = cKDTree(xs[:: max(1, len(xs) // 5000)])
    out = []
    for run in runs:
        off = tree.query(run)[0] > rel * np.linalg.norm(run, axis=1)
        if off.mean() >= 0.05:
            out.append(run[off])
    return out


def _velocity_term(G: np.ndarray, f: np.ndarray, v: np.ndarray, u0: np.ndarray, s_max: float):
    """(H, g): Σ_i ‖v_i − σ_i f_i‖² / Σ‖v_i‖² with σ_i = 1/u_i, u = G θ, linearised in u at u0 (Gauss-
    Newton: σ ≈ 2/u0 − u/u0²), as θᵀHθ + gᵀθ + const (H sparse, scipy). G (M, nv) sparse (scipy), f, v (M, n) in
    data units."""
    u0 = np.clip(u0, 1.0 / s_max, 1.0)
    a = f / u0[:, None] ** 2                   # residual v − σf ≈ (v − 2f/u0) + a u
    r = v - 2.0 * f / u0[:, None]
    norm = max(float(np.sum(v * v)), 1e-300)
    H = G.T @ G.multiply((np.sum(a * a, axis=1) / norm)[:, None]).tocsr()
    g = 2.0 * G.T @ (np.sum(a * r, axis=1) / norm)
    return H, np.asarray(g).ravel()


def _fit_factor(K, kind, st, demos_x, scale, peak, demo_s, demo_ell, demo_dt, tau, y, base_s, roll_ell, samples,
                rate=None):
    """The factor with a gate of K components (kind "rate", "state"; None for K = 1) fitted on f's rollouts y (T, D, n) at times
    tau (T,) and the demos' levels (module docstring); returns a function of the velocity term's weight."""
    finite = np.concatenate([e[np.isfinite(e)] for e in roll_ell + demo_ell])
    lo, hi = float(finite.min()), float(finite.max())
    hi = max(hi, lo + 1.0)
    m = st.intervals
    runs = [y[:len(e), d] for d, e in enumerate(roll_ell)]
    gate, rate_range = None, None
    if K > 1 and kind == "rate":
        # the splines span f's decay rates where the rollouts and the demos go (1st to 99th percentile)
        with np.errstate(divide="ignore"):
            lr = np.log(np.concatenate([rate(x) for x in runs + list(demos_x)]))
        lr = lr[np.isfinite(lr)]
        if len(lr) and np.ptp(np.quantile(lr, [0.01, 0.99])) > 1e-3:
            rate_range = tuple(float(v) for v in np.quantile(lr, [0.01, 0.99]))
        else:
            K = 1
    elif K > 1:
        pts = list(demos_x)
        if st.gate_on_rollouts:   # where the rollouts leave the demos the gate tells them apart
            pts += _off_demos(demos_x, runs, st.off_demos)
        K = max(1, min(K, len(pts)))        # at most one per demo and rollout that leaves them
        if K > 1:
            from threadpoolctl import threadpool_limits
            with threadpool_limits(1):       # a small mixture: BLAS threads only contend (10× slower on a busy machine)
                gate = fit_mixture(np.concatenate(pts), K)
    probe = SpeedFactor(lo, hi, np.ones((K, m + 2)), gate, rate_range)
    E = np.zeros((m + 2, m))                       # tied ends: c = E θ, c_0 = c_1, c_m = c_{m+1}
    E[0, 0] = 1.0
    E[1:m + 1] = np.eye(m)
    E[m + 1, m - 1] = 1.0
    EK = np.kron(np.eye(K), E)                     # (K (m + 2), K m): per gate component

    def features(ell, x):
        """(γ, γ_k B_j) at the levels ell (T,) and scaled states x (T, n): (T, K), (T, K (m + 2))."""
        g = probe.weights(x, None if rate_range is None else rate(x), len(ell))
        return g, (g[:, :, None] * probe.basis(np.exp(ell))[:, None, :]).reshape(len(ell), -1)

    def time_in(F, t):
        return np.trapezoid(F, t, axis=0) if len(t) > 1 else np.zeros(F.shape[1])

    nv = K * m
    a = np.zeros((len(demo_s), nv))
    times = np.zeros((len(demo_s), K * (m + 2)))
    lb = np.full(nv, 1.0 / st.s_max)
    rows, need = [], []
    for d, e in enumerate(roll_ell):
        x_d, t_d = y[:len(e), d], tau[:len(e)]
        F = features(e, x_d)[1]
        times[d] = time_in(F, t_d)
        a[d] = times[d] @ EK
        # where f moves at speed v, s ≤ peak_ratio·peak / v, i.e. u ≥ v / (peak_ratio·peak), at every
        # sampled state of the rollout (its paths are those of s f); where f alone is faster, s ≤ 1 + peak_slack
        v = np.linalg.norm(np.gradient(x_d, t_d, axis=0) * scale, axis=1) if len(e) > 1 else np.zeros(1)
        h = np.minimum(v / (st.peak_ratio * peak), 1.0 / (1.0 + st.peak_slack))
        # one row per level bin (a quarter of a spline interval) and rollout: its most demanding state
        cell = np.minimum((np.clip(e, lo, hi) - lo) * (4 * m / (hi - lo)), 4 * m - 1e-9).astype(int)
        if rate_range is not None:   # and per quarter interval of the rate's splines
            m_r = K - 2
            with np.errstate(divide="ignore"):
                lr = np.log(rate(x_d))
            lr = np.where(np.isfinite(lr), lr, rate_range[0])
            cell = cell * (4 * m_r) + np.minimum((np.clip(lr, *rate_range) - rate_range[0])
                                                 * (4 * m_r / (rate_range[1] - rate_range[0])), 4 * m_r - 1e-9).astype(int)
        order = np.lexsort((h, cell))                  # by bin, then by h: each bin's last is its largest
        top = order[np.flatnonzero(np.diff(cell[order], append=-1) != 0)]
        top = top[h[top] > lb[0] * (1 + 1e-9)]
        rows.append(F[top] @ EK)
        need.append(h[top])
    floor = np.concatenate(rows)
    floor[floor < 1e-12] = 0.0                     # sparse rows: γ_k is mostly tiny
    floor = (floor, np.concatenate(need))
    b = np.array([time_in(features(e, x[:len(e)])[1], t) for e, t, x in zip(demo_ell, demo_dt, demos_x)]) @ EK
    b = b * (demo_s / np.maximum(b.sum(axis=1), 1e-12))[:, None]              # Σ b_d = D_d exactly
    aw, bw = a / demo_s[:, None], b / demo_s[:, None]          # in units of each demo's time

    xs, ell_s, f_s, v_s = samples
    import scipy.sparse as sp
    F = features(ell_s, xs)[1]
    F[F < 1e-12] = 0.0                             # γ_k B_j: 3 of the m + 2 B_j per sample, γ_k mostly tiny
    G = sp.csr_matrix(F) @ sp.csr_matrix(EK)       # u at the velocity samples = G θ
    ff = np.maximum(np.sum(f_s * f_s, axis=1), 1e-300)
    u_demo = 1.0 / np.clip(np.sum(f_s * v_s, axis=1) / ff, 1.0, st.s_max)    # the pace each sample asks for
    v_s_rate = None if rate_range is None else rate(xs)
    v_norm = max(float(np.sum(v_s * v_s)), 1e-300)

    def velocity_error(speed: SpeedFactor | None) -> float:
        """Σ‖q̇ − s f‖² / Σ‖q̇‖² at the samples for a factor with this fit's gate (None: σ ≡ 1)."""
        s = 1.0 if speed is None else speed(np.exp(ell_s), xs, v_s_rate)[:, None]
        return float(np.sum((v_s - s * f_s) ** 2)) / v_norm

    constraints: dict = {}      # the QP's constraints, the same for every weight

    def solve(weight: float) -> SpeedFit:
        theta, u0 = None, u_demo
        for _ in range(st.velocity_iterations if weight > 0 else 1):
            extra = None
            if weight > 0:
                Hv, gv = _velocity_term(G, f_s, v_s, u0, st.s_max)
                extra = (weight * Hv, weight * gv)
            step = _fit_pace(aw, bw, lb, K, m, st, extra, floor, constraints)
            if step is None:
                break
            theta = np.clip(step, lb, 1.0)
            u0 = np.asarray(G @ theta).ravel()
        if theta is None:        # the factor is a fit, not a certificate: without a solution, σ ≡ 1
            return SpeedFit(None, base_s, demo_s, base_s, velocity_error=velocity_error,
                            bounds=(st.s_max, st.peak_ratio))
        speed = SpeedFactor(lo, hi, np.clip((EK @ theta).reshape(K, m + 2), 1.0 / st.s_max, 1.0), gate, rate_range,
                            peak)
        return SpeedFit(speed, base_s, demo_s, a @ theta, times, velocity_error, (st.s_max, st.peak_ratio))

    return solve
