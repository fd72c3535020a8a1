"""The learner, in the scikit-learn manner: settings in the constructor, ``fit``, ``predict``.

    model = LPVDS(layout="per-joint").fit_demos(load_demos("openbox.npz")).model_

``fit`` runs: training set (shift, scale) → one data slice per subsystem → mixtures and Gram
factors (in whoever solves the subsystems: this process by default, Zenoh workers through the
coordinator) → the method's solves → μ-LMI → the speed factor (fitted to the demos' timing,
:mod:`lpvds.speed`) → the independent certificate check.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from lpvds.certificate import check
from lpvds.composition import solve_mu
from lpvds.coupled import solve_coupled
from lpvds.data import Demos
from lpvds.errors import DataError, NotFittedError
from lpvds.autolayout import propose_layout
from lpvds.layout import Layout, monolithic, parse_layout
from lpvds.metrics import mse, relative_error
from lpvds.model import Model, SubsystemModel
from lpvds.negotiation import NegotiationSettings, RoundReport, SolveRequest, negotiate
from lpvds.preprocessing import TrainingSet, training_set
from lpvds.speed import S_MAX, SpeedSettings, fit_speed
from lpvds.subsystem import SolverSettings, SubsystemData, SubsystemSolution, SubsystemSolver
from lpvds.verify import check_model_fit, data_digest

METHODS = ("compositional", "monolithic", "coupled", "lstsq")


def subsystem_slices(layout: Layout, ts: TrainingSet) -> list[SubsystemData]:
    """Each subsystem's data: its own coordinates, those it reads, its velocities, and error
    weights scale² / mean(scale²) so that every fit is measured in data units."""
    w = ts.scaling.scale ** 2 / np.mean(ts.scaling.scale ** 2)
    return [SubsystemData(ts.x[:, s.owns], ts.x[:, s.reads], ts.x_dot[:, s.owns], w[list(s.owns)])
            for s in layout.subsystems]


class LocalSubsystems:
    """Solves subsystems in this process; solves run on a small thread pool (Clarabel releases the GIL)."""

    def __init__(self, threads: int = 2):
        self._pool = ThreadPoolExecutor(max(1, threads))
        self.solvers: list[SubsystemSolver] = []

    def start(self, slices: Sequence[SubsystemData], settings: SolverSettings, layout: Layout | None = None) -> None:
        # serially: the mixture fits hold the GIL, threads would only add contention. Subsystems
        # gated on the same coordinates (per-joint, gating "inputs": all of them) share one fit.
        cache: dict = {}
        self.solvers = [SubsystemSolver(d, settings, mixture_cache=cache) for d in slices]
        self.setup_s = [sv.timings["mixture_s"] + sv.timings["gram_s"] for sv in self.solvers]

    def __call__(self, requests: Sequence[SolveRequest]) -> list[SubsystemSolution]:
        # one task per subsystem: its compiled problem holds parameter values, so two requests
        # for the same subsystem must never run at once
        by_subsystem: dict[int, list[int]] = {}
        for k, r in enumerate(requests):
            by_subsystem.setdefault(r.subsystem, []).append(k)

        def run(indices):
            out = []
            for k in indices:
                r = requests[k]
                sv = self.solvers[r.subsystem]
                out.append(sv.solve_refined(r.center, r.P, r.cap) if r.refine_p else sv.solve(r.center, r.P, r.cap))
            return out

        answers: list = [None] * len(requests)
        for indices, sols in zip(by_subsystem.values(), self._pool.map(run, by_subsystem.values())):
            for k, sol in zip(indices, sols):
                answers[k] = sol
        return answers

    def close(self) -> None:
        self._pool.shutdown()


_WARM = False


def import_solvers() -> float:
    """Import cvxpy and scikit-learn and run each once on a toy problem (their lazy imports and
    first-call set-up are a fixed start-up cost, once per process); returns the seconds spent."""
    global _WARM
    t0 = time.perf_counter()
    if not _WARM:
        import cvxpy as cp

        from lpvds.mixture import fit_mixture
        from lpvds.sdp import solve
        fit_mixture(np.linspace(0.0, 1.0, 20)[:, None], 2)
        X = cp.Variable((2, 2), symmetric=True)
        solve(cp.Problem(cp.Minimize(cp.trace(X)), [X >> np.eye(2)]), "warm-up")
        _WARM = True
    return time.perf_counter() - t0


@dataclass(frozen=True)
class Timings:
    """Seconds per stage of one fit; ``total_s`` excludes ``imports_s`` (start-up, once per process).
    composition_s: the μ-LMI and the speed factor; speed_s: the speed factor's part of it."""

    imports_s: float = 0.0
    data_s: float = 0.0
    mixtures_s: float = 0.0
    solves_s: float = 0.0
    composition_s: float = 0.0
    check_s: float = 0.0
    speed_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.data_s + self.mixtures_s + self.solves_s + self.composition_s + self.check_s


class LPVDS:
    """Certified LPV-DS learner.

    layout: "per-joint", "per-arm", "monolithic", "groups=[[0,1,2],[3,4],[5,6]]", a layout file, a Layout,
    or "auto" (proposed from the demos by :mod:`lpvds.autolayout`; the proposal is kept in auto_layout_).
    method: "compositional" (negotiated supply rates, the default), "coupled" (all subsystems in one
    SDP, the reference), "monolithic" (one LPV-DS on the full state) or "lstsq" (unconstrained floor:
    no stability constraint; the check decides, and it usually fails). n_components: K per subsystem, or "auto" (BIC). xi: decay rate ξ [1/s].
    xi_terminal: a faster decay [1/s] for components centred within terminal_radius (scaled units)
    of the target, so that rollouts finish as briskly as the demos (None: ξ everywhere).
    max_points: training samples kept (every s-th). backend: who solves subsystems (default: this
    process); it has ``start(slices, settings, layout)`` and is called with a list of SolveRequest.
    on_round: called with each negotiation RoundReport. check_samples: states sampled by the check.
    refine_p: alternate P-steps (maximal LMI slack for fixed A, B) and re-fits after the solve
    (P otherwise stays at its Lyapunov initialisation; on the Panda tasks refining changed nothing).
    speed: fit the speed factor σ(V) ≥ 1 of ẋ = σ f (:mod:`lpvds.speed`) so that rollouts from the
    demo starts take about as long as the demos (True, the default; False: σ ≡ 1; never for "lstsq");
    speed_max: its bound. gating: what each subsystem's mixture activations γ_k read, "inputs"
    (its own coordinates and those it reads, z_i = (x_i, w_i)) or "own" (x_i alone); the
    certificate holds either way (:func:`lpvds.subsystem.gate_input`).

    After ``fit``: model_, certificate_, rounds_, timings_, fit_rel_error_, mse_, layout_,
    solutions_ and subsystem_fit_ (per subsystem), setup_s_, speed_fit_ (a :class:`lpvds.speed.SpeedFit`
    or None), fit_rel_error_lpv_ (the relative error of f alone, σ ≡ 1; fit_rel_error_ is that of σ f).
    """

    def __init__(self, layout: str | Layout = "per-joint", method: str = "compositional", *,
                 n_components: int | str = "auto", xi: float = 0.05, max_points: int = 4000,
                 max_rounds: int = 6, seed: int = 0, backend=None,
                 on_round: Callable[[RoundReport], None] | None = None, check_samples: int = 100_000,
                 refine_p: bool = False, xi_terminal: float | None = None, terminal_radius: float = 0.7,
                 speed: bool = True, speed_max: float = S_MAX, gating: str = SolverSettings.gating):
        self.layout = layout
        self.method = method
        self.n_components = n_components
        self.xi = xi
        self.max_points = max_points
        self.max_rounds = max_rounds
        self.seed = seed
        self.backend = backend
        self.on_round = on_round
        self.check_samples = check_samples
        self.refine_p = refine_p
        self.xi_terminal = xi_terminal
        self.terminal_radius = terminal_radius
        self.speed = speed
        self.speed_max = speed_max
        self.gating = gating

    # -- fitting -------------------------------------------------------------------------------
    def fit(self, X: np.ndarray, X_dot: np.ndarray, target: np.ndarray | None = None) -> "LPVDS":
        """X, X_dot: (n_samples, n_features) positions and velocities of one or more demos;
        target (n_features,), default the origin."""
        X = np.asarray(X, dtype=float)
        if X.ndim != 2:
            raise DataError(f"X must have shape (n_samples, n_features), got {X.shape}")
        target = np.zeros(X.shape[1]) if target is None else np.asarray(target, dtype=float)
        demos = Demos((X,), (np.asarray(X_dot, dtype=float),), (np.arange(len(X), dtype=float),), target)
        _check_samples(demos)
        return self._fit(demos, time.perf_counter())

    def fit_demos(self, demos: Demos) -> "LPVDS":
        """Learn from validated demonstrations (see :mod:`lpvds.data`)."""
        return self._fit(demos, time.perf_counter())

    def _fit(self, demos: Demos, t_start: float) -> "LPVDS":
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        t_imports = import_solvers()
        t_start += t_imports
        ts = training_set(demos, max_points=self.max_points)
        n = ts.x.shape[1]
        self.auto_layout_ = None
        if isinstance(self.layout, str) and self.layout.strip() == "auto":
            self.auto_layout_ = propose_layout(demos)
            layout = self.auto_layout_.layout
        else:
            layout = self.layout if isinstance(self.layout, Layout) else parse_layout(self.layout, n)
        if layout.n != n:
            raise DataError(f"layout is for {layout.n} coordinates, the data has {n}")
        if self.method in ("monolithic", "lstsq"):
            layout = monolithic(n)
        settings = SolverSettings(xi=self.xi, n_components=self.n_components, seed=self.seed,
                                  rho=NegotiationSettings().rho, xi_terminal=self.xi_terminal,
                                  terminal_radius=self.terminal_radius, gating=self.gating)
        slices = subsystem_slices(layout, ts)
        t_data = time.perf_counter()

        backend = self.backend if self.backend is not None else LocalSubsystems()
        try:
            backend.start(slices, settings, layout)
            t_mix = time.perf_counter()
            rounds: list[RoundReport] = []
            # fits reported as relative errors Σ‖ẋ−f‖²/Σ‖ẋ‖² (data units)
            norm = float(sum(np.sum(d.x_dot ** 2 * d.weight) for d in slices) / len(ts.x))
            if self.method == "compositional":
                rate = float(np.sqrt(np.mean(ts.x_dot ** 2)))

                def relative(r: RoundReport) -> RoundReport:
                    r = replace(r, fit=r.fit / norm, subsystem_fit=tuple(f / norm for f in r.subsystem_fit),
                                certified_fit=None if r.certified_fit is None else r.certified_fit / norm)
                    rounds.append(r)
                    if self.on_round:
                        self.on_round(r)
                    return r

                result = negotiate(layout, backend, rate=rate,
                                   settings=NegotiationSettings(max_rounds=self.max_rounds, rho=settings.rho,
                                                                refine_p=self.refine_p),
                                   on_round=relative)
                sols = result.solutions
            elif self.method == "coupled":
                sols = solve_coupled(layout, backend.solvers)
            elif self.method == "monolithic":
                m = layout.n
                cap = -NegotiationSettings().eps * np.eye(m)  # the same composition margin as the others
                sols = list(backend([SolveRequest(0, 0, cap, cap, None, self.refine_p)]))
            else:
                sols = [sv.least_squares() for sv in backend.solvers]
        finally:
            if self.backend is None:
                backend.close()
        t_solve = time.perf_counter()
        Ds = [s.D for s in sols]
        mu = solve_mu(layout, Ds)[0] if self.method != "lstsq" else np.ones(len(sols))

        parts = [SubsystemModel(s.mixture, s.A, s.B, s.P, s.D) for s in sols]
        model = Model(ts.scaling, layout, parts, mu, self.xi, tuple(demos.names),
                      provenance={"source": demos.source, "method": self.method, "layout": layout.name,
                                  "n_components": [p.mixture.n_components for p in parts],
                                                                    "rounds": len(rounds), "samples": len(ts.x), "notes": list(demos.notes),
                                  "xi_terminal": self.xi_terminal, "terminal_radius": self.terminal_radius,
                                  "gating": settings.gating})
        # the assembled model's fit on the full training set must be the sum the subsystems reported
        self.model_fit_ = check_model_fit(model, ts, sols, settings.ridge)
        model.provenance.update(data_sha256=data_digest(demos), max_points=self.max_points)
        self.speed_fit_ = None
        t_speed0 = time.perf_counter()
        if self.speed and self.method != "lstsq":   # the unconstrained floor is left as it is
            sc = ts.scaling
            self.speed_fit_ = fit_speed(model.f_lpv_scaled, model.V_scaled, [sc.to_scaled(x) for x in demos.x],
                                        list(demos.t), sc.scale, SpeedSettings(s_max=self.speed_max),
                                        [v / sc.scale for v in demos.x_dot])
            model.speed = limit_speed(self.speed_fit_.speed, model, ts)
        model.provenance["speed"] = ({"s_max": self.speed_max, **self.speed_fit_.summary(),
                                      "limited_by_fit": model.speed is not self.speed_fit_.speed}
                                     if self.speed_fit_ is not None else None)
        if self.speed_fit_ is not None and model.speed is not self.speed_fit_.speed:   # the range σ kept
            model.provenance["speed"].update(s_min=1.0 if model.speed is None else model.speed.s_min,
                                             s_max=1.0 if model.speed is None else model.speed.s_max)
        t_speed = time.perf_counter()
        q = ts.scaling.from_scaled(ts.x)
        q_dot = ts.x_dot * ts.scaling.scale
        cert = check(model, q, n_samples=self.check_samples, seed=self.seed)
        model.certificate = cert.to_dict()
        t_check = time.perf_counter()

        f_q = model.f(q)
        self.layout_, self.model_, self.certificate_, self.rounds_ = layout, model, cert, rounds
        self.fit_rel_error_ = relative_error(q_dot, f_q)
        self.fit_rel_error_lpv_ = (self.fit_rel_error_ if model.speed is None else
                                   relative_error(q_dot, model.f_lpv_scaled(ts.x) * ts.scaling.scale))
        self.mse_ = mse(q_dot, f_q)
        self.timings_ = Timings(t_imports, t_data - t_start, t_mix - t_data, t_solve - t_mix, t_speed - t_solve,
                                t_check - t_speed, t_speed - t_speed0)
        self.solutions_ = sols
        self.subsystem_fit_ = [s.fit / norm for s in sols]  # each subsystem's share of the relative error
        self.setup_s_ = list(getattr(backend, "setup_s", []))  # each subsystem's mixture + Gram factor [s]
        model.provenance.update(fit_rel_error=self.fit_rel_error_, mse=self.mse_, fit_rel_error_lpv=self.fit_rel_error_lpv_)
        return self

    # -- using ------------------------------------------------------------------------------------
    def predict(self, X: np.ndarray) -> np.ndarray:
        """q̇ = f(q) for X of shape (n_samples, n_features) in data units."""
        if not hasattr(self, "model_"):
            raise NotFittedError("this LPVDS is not fitted yet: call fit or fit_demos first")
        return self.model_.f(X)


def limit_speed(speed, model: Model, ts: TrainingSet, *, ratio: float = 3.0, slack: float = 0.2):
    """The speed factor, pulled toward σ ≡ 1 (pace 1 − α(1 − pace), α = 1, 1/2, 1/4, ..., 0) until the
    velocity error of σf on the training set is at most max(ratio × that of f, that of f + slack),
    and never above 1 (the zero field's). σ is fitted to the time the rollouts take; where they stray
    from the demos it can also speed f up at the demo states, and this keeps that from making the
    field worse than useless there. Every pace stays in (0, 1], so σ ≥ 1 still holds."""
    if speed is None:
        return None
    q_dot = ts.x_dot * ts.scaling.scale
    f = model.f_lpv_scaled(ts.x)
    base = relative_error(q_dot, f * ts.scaling.scale)
    bound = min(1.0, max(ratio * base, base + slack))
    V = model.V_scaled(ts.x)
    for alpha in (1.0, 0.5, 0.25, 0.125, 0.0625):
        trial = speed if alpha == 1.0 else replace(speed, pace=1.0 - alpha * (1.0 - speed.pace))
        if relative_error(q_dot, trial(V)[:, None] * f * ts.scaling.scale) <= bound:
            return trial
    return None


def _check_samples(demos: Demos) -> None:
    x, v = demos.x[0], demos.x_dot[0]
    if v.shape != x.shape:
        raise DataError(f"X_dot has shape {v.shape}, X has {x.shape}")
    for name, a in (("X", x), ("X_dot", v)):
        if not np.isfinite(a).all():
            raise DataError(f"{name} has {int((~np.isfinite(a)).sum())} non-finite values")
    if len(x) < 2:
        raise DataError("need at least two samples")
