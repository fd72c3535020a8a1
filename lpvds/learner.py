"""The learner, in the scikit-learn manner: settings in the constructor, ``fit``, ``predict``.

    model = LPVDS(layout="per-joint").fit_demos(load_demos("openbox.npz")).model_

``fit`` runs: training set (shift, scale) → one data slice per subsystem → mixtures and Gram
factors (in whoever solves the subsystems: this process by default, Zenoh workers through the
coordinator) → the method's solves → μ-LMI → the speed factor (fitted to the demos' timing,
:mod:`lpvds.speed`) → the independent certificate check.
"""

from __future__ import annotations

import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.exceptions import NotFittedError as _SklearnNotFittedError
from sklearn.utils.validation import check_is_fitted, validate_data

from lpvds import defaults, errors
from lpvds.certificate import CHECK_SAMPLES, check
from lpvds.composition import solve_mu
from lpvds.coupled import solve_coupled
from lpvds.data import Demos, validate
from lpvds.constraints import Interval, check_settings
from lpvds.errors import DataError, SettingsError, SolverError
from lpvds.autolayout import propose_chain_layout, propose_layout
from lpvds.layout import Layout, Subsystem, default_layout, monolithic, parse_layout
from lpvds.metrics import mse, relative_error
from lpvds.model import Model, SubsystemModel
from lpvds.negotiation import NegotiationSettings, RoundReport, SolveRequest, negotiate
from lpvds.principal import is_principal, principal_layout, requested_modes, synergy_modes
from lpvds.lineage import DemoRecord
from lpvds.preprocessing import MAX_POINTS, TrainingSet, training_set, training_stride
from lpvds.speed import PEAK_RELAXED, SpeedSettings, fit_speed, keep_speed
from lpvds.subsystem import SolverSettings, SubsystemData, SubsystemSolution, SubsystemSolver
from lpvds.subsystem import import_solvers, lmi_max_eig
from lpvds.update import UPDATE_TOL, plan_update
from lpvds.verify import check_model_fit, data_digest, decay_rates, subsystem_fit

METHODS = ("compositional", "monolithic", "coupled", "lstsq")
#: The ranges of the learner's own numeric settings (the solver's are SolverSettings', the negotiation's
#: NegotiationSettings'; LPVDS.solver_settings checks all three).
LEARNER_CONSTRAINTS = {
    "max_points": Interval(2, None, "left", "the most training samples", integer=True),
    "check_samples": Interval(0, None, "left", "the states the check samples", integer=True),
    "speed_max": Interval(1, None, "left", "the bound on the speed factor σ", optional=True),
}


def subsystem_slices(layout: Layout, ts: TrainingSet) -> list[SubsystemData]:
    """Each subsystem's data: its own coordinates x (M, n_i), those it reads w (M, p_i), its velocities
    x_dot (M, n_i), and error weights scale² / mean(scale²) (n_i,) so that every fit is measured in data units."""
    w = ts.scaling.scale ** 2 / np.mean(ts.scaling.scale ** 2)
    return [SubsystemData(ts.x[:, s.owns], ts.x[:, s.reads], ts.x_dot[:, s.owns], w[list(s.owns)])
            for s in layout.subsystems]


#: a subsystem whose own velocities hold at most this fraction of the training set's velocity energy never
#: moves (round-off: coordinates constant over all demos, or modes along them)
STILL_ENERGY = 1e-20


def join_still(layout: Layout, ts: TrainingSet) -> tuple[Layout, tuple[int, ...]]:
    """The layout with every subsystem that owns only coordinates that never move (their velocities are 0 in
    every sample: a joint constant over all demos) joined to the first subsystem that moves, which owns them
    then (and no longer reads them): such a subsystem alone has nothing to fit (its fit is exactly 0), and its
    coordinates stay where they are (ẋ = 0 at x = 0) as part of the other. Returns (layout, the indices of the
    subsystems joined); the layout itself when none is still, or when none moves."""
    total = float(np.sum(ts.x_dot ** 2))
    energy = [float(np.sum(ts.x_dot[:, list(s.owns)] ** 2)) for s in layout.subsystems]
    still = [i for i, e in enumerate(energy) if e <= STILL_ENERGY * total]
    moving = [i for i in range(len(layout.subsystems)) if i not in still]
    if not still or not moving or len(layout.subsystems) == 1:
        return layout, ()
    into = moving[0]
    owns = layout.subsystems[into].owns + tuple(c for i in still for c in layout.subsystems[i].owns)
    subs = []
    for i, sub in enumerate(layout.subsystems):
        if i == into:
            subs.append(Subsystem(owns, tuple(c for c in sub.reads if c not in owns)))
        elif i not in still:
            subs.append(sub)
    return Layout(layout.n, tuple(subs), f"{layout.name} (still subsystems {', '.join(map(str, still))} "
                                         f"joined to {into})"), tuple(still)


@dataclass(frozen=True)
class SolveProgress:
    """How far a backend's call is, reported while it lasts: ``phase`` "setup" (mixtures and Gram
    factors) or "round" (negotiation round ``round``); ``done`` of ``total`` subsystems answered
    after ``elapsed_s`` [s]; ``busy``: what each worker still holding work reports (remote workers)."""

    phase: str
    round: int | None
    done: int
    total: int
    elapsed_s: float
    busy: tuple = ()

    def describe(self) -> str:
        """One line for a progress display, e.g. "round  3: 5/7 subsystems done after 12 s"."""
        what = "setup" if self.phase == "setup" else f"round {self.round:2d}"
        busy = f" ({'; '.join(self.busy)})" if self.busy else ""
        return f"{what}: {self.done}/{self.total} subsystems done after {self.elapsed_s:.0f} s{busy}"


class LocalSubsystems:
    """Solves subsystems in this process; solves run on a small thread pool (Clarabel releases the GIL).
    on_progress(SolveProgress) hears every progress_every [s] of a setup or round that lasts longer."""

    def __init__(self, threads: int = 2, *, on_progress: Callable[[SolveProgress], None] | None = None,
                 progress_every: float = 2.0):
        self._pool = ThreadPoolExecutor(max(1, threads))
        self.solvers: list[SubsystemSolver] = []
        self.on_progress, self.progress_every = on_progress, progress_every

    def start(self, slices: Sequence[SubsystemData], settings: SolverSettings, layout: Layout | None = None,
              numbers=None) -> None:
        """Fit every subsystem's mixture and Gram factor (one SubsystemSolver per slice); setup_s [s] per subsystem.
        (numbers: the subsystems' numbers in a remote backend's messages; unused here.)"""
        # serially: the mixture fits hold the GIL, threads would only add contention. Subsystems
        # gated on the same coordinates (per-joint, gating "inputs": all of them) share one fit.
        cache: dict = {}
        t0 = last = time.monotonic()
        self.solvers = []
        for d in slices:
            self.solvers.append(SubsystemSolver(d, settings, mixture_cache=cache))
            if self.on_progress is not None and time.monotonic() - last >= self.progress_every:
                last = time.monotonic()
                self.on_progress(SolveProgress("setup", None, len(self.solvers), len(slices), last - t0))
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
        futures = {self._pool.submit(run, indices): indices for indices in by_subsystem.values()}
        t0 = last = time.monotonic()
        left = set(futures)
        while left:
            _, left = wait(left, timeout=None if self.on_progress is None
                           else max(0.0, self.progress_every - (time.monotonic() - last)), return_when=FIRST_COMPLETED)
            if left and self.on_progress is not None and time.monotonic() - last >= self.progress_every:
                last = time.monotonic()
                self.on_progress(SolveProgress("round", min(r.round for r in requests), len(futures) - len(left),
                                               len(futures), last - t0))
        for fut, indices in futures.items():
            for k, sol in zip(indices, fut.result()):   # raises what a solve raised
                answers[k] = sol
        return answers

    def close(self) -> None:
        """Shut the thread pool down (waits for running solves)."""
        self._pool.shutdown()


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
        """The fit's stages together [s], without imports_s."""
        return self.data_s + self.mixtures_s + self.solves_s + self.composition_s + self.check_s


class NotFittedError(errors.NotFittedError, _SklearnNotFittedError):
    """A learner used before ``fit``: both the project's error (an LPVDSError) and scikit-learn's
    :class:`sklearn.exceptions.NotFittedError` (hence a ValueError and an AttributeError)."""


class LPVDS(RegressorMixin, BaseEstimator):
    """Certified LPV-DS learner, a scikit-learn estimator (multi-output regression of the velocities
    X_dot (n_samples, n_features) from the positions X (n_samples, n_features)).

    ``get_params`` / ``set_params`` / :func:`sklearn.base.clone` work on the settings below, which
    the constructor stores unchanged (they are checked by ``fit``). ``fit(X, X_dot)`` learns from
    samples, ``fit_demos(demos)`` from demonstrations; ``predict(X)`` is f(X); ``score(X, X_dot)`` is
    1 − the relative velocity error Σ‖Ẋ − f(X)‖² / Σ‖Ẋ‖² (1: perfect; 0: no better than the zero field,
    which is what a DS at rest at its target predicts; it is not sklearn's R², whose baseline, the
    mean velocity, is not a dynamical system).

    layout: "default" (:func:`lpvds.layout.default_layout`: "auto" from 4 demonstrations on; one
    subsystem, or one per arm, with fewer), "per-joint", "per-arm", "monolithic", "groups=[[0,1,2],[3,4],[5,6]]", a layout file, a Layout,
    or "auto" (proposed from the demos by :mod:`lpvds.autolayout`; the proposal is kept in auto_layout_),
    or "principal" / "principal=M" (subsystems of the demos' principal directions, :mod:`lpvds.principal`;
    kept in principal_; the model's scaling then carries the basis).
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
    speed_max: its bound (None, the default: S_MAX = 10, raised to S_MAX_RAISED = 100 where 10 cannot bring
    the rollouts within 1.1× the demos' time; a number: that bound, never raised; either way, where the
    bound cannot, the rollouts may then run up to PEAK_RELAXED = 1.2× the demonstrated peak speed). gating: what each subsystem's mixture activations γ_k read, "inputs"
    (its own coordinates and those it reads, z_i = (x_i, w_i)) or "own" (x_i alone); the
    certificate holds either way (:func:`lpvds.subsystem.gate_input`). mixture ("position" or
    "direction": γ fitted on the positions alone or also on the direction of motion), k_max (the
    largest K that n_components "auto" tries; None: defaults.K_MAX, or defaults.K_MAX_CHAIN on a closed
    chain's free joints) and p_init ("lyapunov", "data" or "best": how the
    fixed P of each subsystem with n_i > 1 is chosen) are :class:`lpvds.subsystem.SolverSettings`'
    (their defaults keep the learner as it was; the 2-D benchmark, bench/bench_lasa.py, shows what
    "direction", 10 and "best" buy); the certificate holds whatever they are.

    After ``fit``: model_, certificate_, exact_ (the exact proof, :class:`lpvds.exact.ExactResult`, recorded in
    model_), resolved_subsystems_ (those solved: all of them; an update's, :meth:`update`), rounds_, timings_, fit_rel_error_, mse_, layout_,
    solutions_ and subsystem_fit_ (per subsystem), setup_s_, speed_fit_ (a :class:`lpvds.speed.SpeedFit`
    or None), fit_rel_error_lpv_ (the relative error of f alone, σ ≡ 1; fit_rel_error_ is that of σ f;
    on the training samples fit_rel_error_ = 1 − score), n_features_in_.
    """

    def __init__(self, layout: str | Layout = "default", method: str = "compositional", *,
                 n_components: int | str = SolverSettings.n_components, xi: float = SolverSettings.xi,
                 max_points: int = MAX_POINTS, max_rounds: int = NegotiationSettings.max_rounds,
                 seed: int = SolverSettings.seed, backend=None,
                 on_round: Callable[[RoundReport], None] | None = None, check_samples: int = CHECK_SAMPLES,
                 refine_p: bool = NegotiationSettings.refine_p, xi_terminal: float | None = SolverSettings.xi_terminal,
                 terminal_radius: float = SolverSettings.terminal_radius,
                 speed: bool = True, speed_max: float | None = None, gating: str = SolverSettings.gating,
                 mixture: str = "auto", k_max: int | None = None,
                 p_init: str = SolverSettings.p_init):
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
        self.mixture = mixture
        self.k_max = k_max
        self.p_init = p_init

    # -- fitting -------------------------------------------------------------------------------
    def fit(self, X: np.ndarray, X_dot: np.ndarray, target: np.ndarray | None = None) -> "LPVDS":
        """Learn from samples.

        Parameters
        ----------
        X : array of shape (n_samples, n_features)
            Positions of one or more demos [data unit], at least two samples.
        X_dot : array of shape (n_samples, n_features)
            Velocities at X [unit/s] (shape (n_samples,) when n_features is 1).
        target : array of shape (n_features,), optional
            The attractor; the origin by default.

        The samples are validated like demonstrations (:func:`lpvds.data.validate`: finite values, at
        least two samples, no coordinate constant over all of them) except for the check that a demo
        ends at the target, since samples carry no order. Raises DataError (a ValueError) naming the
        field and the widths expected and given.
        """
        if X_dot is None:
            raise DataError("LPVDS requires y to be passed, but the target y is None: fit(X, X_dot) needs the "
                            "velocities X_dot, an array of X's shape (n_samples, n_features)")
        X, X_dot = self._validate(X, X_dot, reset=True)
        target = np.zeros(X.shape[1]) if target is None else np.asarray(target, dtype=float)
        demos = Demos((X,), (X_dot,), (np.arange(len(X), dtype=float),), target, source="fit(X, X_dot)")
        validate(demos, end_tolerance=np.inf)
        return self._fit(demos, time.perf_counter())

    def fit_demos(self, demos: Demos) -> "LPVDS":
        """Learn from validated demonstrations (see :mod:`lpvds.data`)."""
        self.n_features_in_ = demos.n
        return self._fit(demos, time.perf_counter())

    def update(self, parent: Model, added: Demos | None = None, *, drop: Sequence[str] = (),
               tol: float = UPDATE_TOL) -> "LPVDS":
        """Learn ``parent`` again from its own demos (:attr:`Model.demos`) with ``added``'s joined (those it
        already has are not added twice) and those labelled ``drop`` removed, in its scaling and layout:
        only the subsystems the change touches beyond ``tol`` (:mod:`lpvds.update`) are solved again
        (through this learner's backend, warm-started from the parent: its supply rate as their budget,
        its P where subsystems read one another); the others keep their (A, B, P, D). The μ-LMI, the speed
        factor and the check are redone. Construct the learner with ``LPVDS(**LPVDS.settings_of(parent))``
        to learn as the parent did. After it: what ``fit`` sets, and ``update_`` (the
        :class:`lpvds.update.UpdatePlan`), ``resolved_subsystems_``. DataError (a ValueError) when the
        data do not match the parent (coordinates, joints, robot, attractor) or it records no demos."""
        t_start = time.perf_counter()
        if self.method not in ("compositional", "monolithic"):
            raise SettingsError(f"an update solves subsystems one by one: method {self.method!r} solves them all "
                                f"at once; learn again instead", "method", self.method)
        self.solver_settings()
        t_imports = import_solvers()
        t_start += t_imports
        plan = plan_update(parent, added, drop, tol=tol)
        settings, negotiation = self.solver_settings()
        self.selection_ = self.auto_layout_ = self.principal_ = None
        self.still_subsystems_ = ()
        demos = plan.record.to_demos(parent.target, parent.names, robot=(parent.provenance or {}).get("robot", ""))
        # the record is already thinned (each demo's last sample kept on top): thinned again only beyond that
        stride = training_stride(demos.n_samples - demos.n_demos, self.max_points)
        ts = training_set(demos, scaling=parent.scaling, stride=stride)
        layout = parent.layout
        resolved = plan.resolved
        from lpvds.signing import digest
        lineage = {"parent_sha256": digest(parent.to_arrays()).hex(), "parent_source": (parent.provenance or {}).get("source"),
                   "generation": int(((parent.provenance or {}).get("lineage") or {}).get("generation", 0)) + 1,
                   "added": list(plan.added), "dropped": list(plan.dropped), "resolved_subsystems": resolved,
                   "changes": [c.change for c in plan.changes], "tol": tol}
        prov = {"source": plan.record.source, "lineage": lineage,
                "notes": [f"updated from a model of {lineage['parent_source']}"]}
        for k in ("chain", "load"):
            if k in (parent.provenance or {}):
                prov[k] = parent.provenance[k]
        proposed = ((parent.provenance or {}).get("settings") or {}).get("layout") in ("default", "auto")
        if proposed and len(resolved) == len(layout.subsystems) > 1 and self.method == "compositional":
            # every subsystem touched, the layout proposed from the demos: learned in full, the layout proposed again
            # (one subsystem is solved again in place: that is a whole learn of it already)
            lineage.update(learned_in_full="every subsystem is touched: the layout is proposed again from the demos")
            own = self.layout
            self.layout = ((parent.provenance or {}).get("settings") or {}).get("layout")
            try:
                self._fit(demos, t_start - t_imports, record=plan.record.thinned(stride), stride=stride, provenance=prov)
            finally:
                self.layout = own
            self.update_ = plan
            self.resolved_subsystems_ = lineage["resolved_subsystems"] = list(range(len(self.layout_.subsystems)))
            return self
        slices = subsystem_slices(layout, ts)
        t_data = time.perf_counter()
        self.fallback_ = None
        sols: list = [None] * len(slices)
        for i, (part, d) in enumerate(zip(parent.parts, slices)):   # kept: their fit on the new training set
            if i not in resolved:
                sols[i] = SubsystemSolution(part.A, part.B, part.P, part.D,
                                            subsystem_fit(d, part.mixture, part.A, part.B, settings.ridge),
                                            lmi_max_eig(part.A, part.B, part.P, part.D, decay_rates(part.mixture, settings)),
                                            0.0, part.mixture)
        setup_s = [0.0] * len(slices)
        t_mix = time.perf_counter()
        coupled = self.method == "compositional" and len(slices) > 1 and any(sub.reads for sub in layout.subsystems)
        rounds: list = []
        if coupled and len(resolved) == len(slices):   # every subsystem touched: negotiated as a fit does
            sols, rounds, t_mix, setup_s = self._solve(layout, slices, ts, settings, negotiation)
        elif resolved:
            try:
                answers, t_mix, sub_setup = self._resolve(parent, layout, [slices[i] for i in resolved], resolved,
                                                          settings, negotiation)
                for i, sol, st in zip(resolved, answers, sub_setup or [0.0] * len(resolved)):
                    sols[i], setup_s[i] = sol, st
            except SolverError as e:   # the parent's budgets do not fit the new data: negotiate all of them
                self.fallback_ = (f"{e}: under the model's supply rates; every subsystem negotiated again instead")
                sols, rounds, t_mix, setup_s = self._solve(layout, slices, ts, settings, negotiation)
                resolved = list(range(len(slices)))
        t_solve = time.perf_counter()
        self.update_, self.resolved_subsystems_ = plan, resolved
        lineage["resolved_subsystems"] = resolved
        return self._finish(demos, ts, layout, slices, sols, rounds, settings, setup_s,
                            (t_start, t_imports, t_data, t_mix, t_solve),
                            plan.record.thinned(stride), prov,
                            warm_speed=None if parent.speed is None else (
                                parent.speed, float(((parent.provenance or {}).get("speed") or {}).get("peak_ratio", 1.0)),
                                ((parent.provenance or {}).get("speed") or {}).get("gate")))

    def partial_fit_demos(self, demos: Demos, *, drop: Sequence[str] = ()) -> "LPVDS":
        """:meth:`update` of this learner's own model by ``demos`` (scikit-learn's partial_fit, for demos)."""
        self._check_fitted()
        return self.update(self.model_, demos, drop=drop)

    def _resolve(self, parent: Model, layout: Layout, slices, indices, settings: SolverSettings,
                 negotiation: NegotiationSettings):
        """Solve the subsystems ``indices`` of ``layout`` again (their ``slices``) under the parent's composing
        supply rates: (answers, when their mixtures were done [perf_counter s], their set-up times [s])."""
        own_backend = self.backend is None
        backend = LocalSubsystems() if own_backend else self.backend
        whole = self.method == "monolithic" or len(layout.subsystems) == 1
        coupled = any(s.reads for s in layout.subsystems)
        requests = []
        for j, i in enumerate(indices):
            sub, part = layout.subsystems[i], parent.parts[i]
            if whole or not coupled:   # as a fit solves them: −eps I composes whatever the others are
                cap = -negotiation.eps * np.eye(sub.n + sub.p)
                requests.append(SolveRequest(j, 0, cap, cap, None, self.refine_p))
            else:                      # D_i ⪯ the parent's D_i: the parent's μ still composes them
                requests.append(SolveRequest(j, 0, part.D, part.D, part.P, self.refine_p))
        try:
            backend.start(slices, settings, None, numbers=list(indices))
            t_mix = time.perf_counter()
            answers = list(backend(requests))
        finally:
            if own_backend:
                backend.close()
        return answers, t_mix, list(getattr(backend, "setup_s", []))

    def _validate(self, X, X_dot=None, *, reset: bool):
        """X (and X_dot) as float arrays, through scikit-learn's checks (dense, 2-D, finite, width =
        n_features_in_ unless reset); its ValueErrors become DataErrors that name the widths."""
        what = "X" if X_dot is None else "X, X_dot"
        if not reset:
            self._check_fitted()
        try:
            if X_dot is None:
                return validate_data(self, X, reset=False, dtype=np.float64)
            X, X_dot = validate_data(self, X, X_dot, reset=reset, multi_output=True, y_numeric=True,
                                     dtype=np.float64)
        except ValueError as e:
            if "features" in str(e) and not reset:   # "X has 2 features, but LPVDS is expecting 3 ..."
                raise DataError(f"{e} Give X of shape (n_samples, {self.n_features_in_}).") from None
            raise DataError(f"{what}: {e}") from None
        if len(X) < 2:
            raise DataError(f"X has {len(X)} sample(s), need at least 2")
        if X_dot.ndim == 1 and X.shape[1] == 1:
            X_dot = X_dot[:, None]
        if X_dot.shape != X.shape:
            raise DataError(f"X_dot has shape {X_dot.shape}, expected {X.shape} like X: one velocity of "
                            f"width {X.shape[1]} per sample of X (given width "
                            f"{X_dot.shape[1] if X_dot.ndim == 2 else 1})")
        return X, X_dot

    def _check_fitted(self) -> None:
        try:
            check_is_fitted(self, "model_")
        except _SklearnNotFittedError:
            raise NotFittedError("this LPVDS is not fitted yet: call fit or fit_demos first") from None

    def solver_settings(self, chosen: dict | None = None) -> tuple[SolverSettings, NegotiationSettings]:
        """The solver's and the negotiation's settings made from this learner's (``chosen``: what the
        selection set, :meth:`_select`); raises SettingsError (a ValueError) naming the first setting
        outside its range (``fit`` calls it before any work). mixture "auto" checks as "position"."""
        if self.method not in METHODS:
            raise SettingsError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}", "method", self.method)
        if self.mixture not in ("auto", "position", "direction"):
            raise SettingsError(f"mixture must be auto, position or direction, got {self.mixture!r}", "mixture",
                                self.mixture, "mixture must be auto, position or direction")
        check_settings(self, LEARNER_CONSTRAINTS)
        chosen = {"mixture": "position" if self.mixture == "auto" else self.mixture,
                  "k_max": defaults.K_MAX if self.k_max is None else self.k_max,
                  "p_init": self.p_init, **{k: v for k, v in (chosen or {}).items() if k != "layout"}}
        chosen.setdefault("seed", self.seed)   # the selection's restarts may choose another mixture seed
        settings = SolverSettings(xi=self.xi, n_components=self.n_components, xi_terminal=self.xi_terminal,
                                  terminal_radius=self.terminal_radius, gating=self.gating, **chosen)
        return settings, NegotiationSettings(max_rounds=self.max_rounds, rho=settings.rho, refine_p=self.refine_p)

    def _select(self, demos: Demos):
        """The held-out selection of mixture, P and layout (:mod:`lpvds.selection`) when ``mixture`` is
        "auto" and the data are small enough; None otherwise (the position mixture)."""
        from lpvds.selection import SELECT_MAX_N, select
        if self.mixture != "auto" or demos.n > SELECT_MAX_N or demos.n_demos < 3 or self.method not in (
                "compositional", "monolithic"):
            return None
        layout_default = (self.method == "compositional" and isinstance(self.layout, str)
                          and self.layout.strip() in ("auto", "default"))
        base = {**self.get_params(deep=False), "backend": None, "on_round": None, "speed": False,
                "check_samples": min(self.check_samples, 2000)}

        def make(params):
            return LPVDS(**{**base, "mixture": params["mixture"], "k_max": params.get("k_max", self.k_max),
                            "p_init": params["p_init"], "layout": params.get("layout", self.layout),
                            "seed": params.get("seed", self.seed)})
        return select(make, demos, layout_default, seed=self.seed)

    def _solve(self, layout: Layout, slices, ts: TrainingSet, settings: SolverSettings,
               negotiation: NegotiationSettings) -> tuple[list, list, float, list]:
        """The subsystems' solutions for ``layout`` (its slices of ``ts``) by this learner's method and
        backend: (solutions, the rounds' reports, when the mixtures were done [perf_counter s], each
        subsystem's set-up time [s])."""
        # coupled (one SDP over every subsystem) and lstsq (no constraint) are whole-problem methods: they
        # need every subsystem's Gram factor in this process, so they never go through a remote backend
        whole_problem = self.method in ("coupled", "lstsq")
        own_backend = self.backend is None or whole_problem
        backend = LocalSubsystems() if own_backend else self.backend
        try:
            backend.start(slices, settings, layout)
            t_mix = time.perf_counter()
            rounds: list[RoundReport] = []
            # fits reported as relative errors Σ‖ẋ−f‖²/Σ‖ẋ‖² (data units)
            norm = float(sum(np.sum(d.x_dot ** 2 * d.weight) for d in slices) / len(ts.x))
            # one subsystem has nobody to negotiate with: it is solved once under the composing budget
            whole = self.method == "monolithic" or (self.method == "compositional" and len(layout.subsystems) == 1)
            if self.method == "compositional" and not whole:
                rate = float(np.sqrt(np.mean(ts.x_dot ** 2)))

                def relative(r: RoundReport) -> RoundReport:
                    r = replace(r, fit=r.fit / norm, subsystem_fit=tuple(f / norm for f in r.subsystem_fit),
                                certified_fit=None if r.certified_fit is None else r.certified_fit / norm)
                    rounds.append(r)
                    if self.on_round:
                        self.on_round(r)
                    return r

                result = negotiate(layout, backend, rate=rate,
                                   settings=negotiation,
                                   on_round=relative)
                sols = result.solutions
            elif self.method == "coupled":
                sols = solve_coupled(layout, backend.solvers)
            elif whole:
                m = layout.n
                cap = -NegotiationSettings().eps * np.eye(m)  # the same composition margin as the others
                sols = list(backend([SolveRequest(0, 0, cap, cap, None, self.refine_p)]))
            else:
                sols = [sv.least_squares() for sv in backend.solvers]
        finally:
            if own_backend:
                backend.close()
        return sols, rounds, t_mix, list(getattr(backend, "setup_s", []))

    def _fit(self, demos: Demos, t_start: float, *, record: DemoRecord | None = None, stride: int | None = None,
             provenance: dict | None = None) -> "LPVDS":
        """The whole fit; an update that learns in full passes its demo ``record``, the training ``stride``
        on it and its ``provenance`` (the lineage)."""
        self.solver_settings()   # every setting in its range before any work
        t_imports = import_solvers()
        t_start += t_imports
        self.selection_ = self._select(demos)
        chosen = {} if self.selection_ is None else self.selection_.chosen
        if self.k_max is None and demos.chain is not None:   # a closed chain's free joints: more components
            chosen = {"k_max": defaults.K_MAX_CHAIN, **chosen}
        settings, negotiation = self.solver_settings(chosen)
        n = demos.n
        self.auto_layout_ = self.principal_ = None
        spec = chosen.get("layout") or (default_layout(n, demos.n_demos, demos.chain is not None, synergy_modes(demos))
                                        if isinstance(self.layout, str) and self.layout.strip() == "default"
                                        else self.layout)
        if isinstance(spec, str) and spec.strip() == "auto":
            self.auto_layout_ = (propose_chain_layout(demos) if demos.chain is not None and demos.joints
                                 else propose_layout(demos))
            layout = self.auto_layout_.layout
        elif isinstance(spec, str) and is_principal(spec):   # subsystems of modes: the state turns onto U
            self.principal_ = principal_layout(demos, modes=requested_modes(spec))
            layout = self.principal_.layout
        else:
            layout = spec if isinstance(spec, Layout) else parse_layout(spec, n)
        ts = training_set(demos, max_points=self.max_points,
                          basis=None if self.principal_ is None else self.principal_.basis, stride=stride)
        if layout.n != n:
            raise DataError(f"layout is for {layout.n} coordinates, the data has {n}")
        if self.method in ("monolithic", "lstsq"):
            layout = monolithic(n)
        layout, self.still_subsystems_ = join_still(layout, ts)   # coordinates no demo moves: nothing to fit alone
        slices = subsystem_slices(layout, ts)
        t_data = time.perf_counter()

        self.fallback_ = None
        try:
            sols, rounds, t_mix, setup_s = self._solve(layout, slices, ts, settings, negotiation)
        except SolverError as e:   # a stalled subsystem: the whole problem as one subsystem instead
            if self.method != "compositional" or len(layout.subsystems) == 1:
                raise
            self.fallback_ = (f"{e} (after the retries); learned as one subsystem instead (the monolithic "
                              f"layout), which certifies the same way")
            layout = monolithic(n)
            slices = subsystem_slices(layout, ts)
            sols, rounds, t_mix, setup_s = self._solve(layout, slices, ts, settings, negotiation)
        t_solve = time.perf_counter()
        self.update_, self.resolved_subsystems_ = None, list(range(len(layout.subsystems)))   # a fit solves them all
        return self._finish(demos, ts, layout, slices, sols, rounds, settings, setup_s,
                            (t_start, t_imports, t_data, t_mix, t_solve),
                            record or DemoRecord.of(demos, training_stride(demos.n_samples, self.max_points)),
                            {"source": demos.source, "notes": list(demos.notes),
                             "selection": None if self.selection_ is None else self.selection_.describe(),
                             **(provenance or {})})

    def recorded_settings(self, settings: SolverSettings) -> dict:
        """The settings a model records (``provenance["settings"]``) so that an update learns as this fit
        did: the learner's own, with the mixture, K bound and P the selection chose."""
        keep = ("method", "n_components", "xi", "max_points", "max_rounds", "check_samples", "refine_p",
                "xi_terminal", "terminal_radius", "speed", "speed_max", "gating")
        return {**{k: getattr(self, k) for k in keep}, "mixture": settings.mixture, "k_max": settings.k_max,
                "p_init": settings.p_init, "seed": settings.seed, "layout": self.layout if isinstance(self.layout, str) else "custom"}

    @staticmethod
    def settings_of(model: Model) -> dict:
        """The learner settings (constructor keywords) ``model`` was learned with, as it records them
        (files written before the record: what their provenance says, defaults for the rest)."""
        prov = model.provenance or {}
        recorded = dict(prov.get("settings") or {})
        if not recorded:
            recorded = {k: prov[k] for k in ("method", "xi_terminal", "terminal_radius", "gating", "mixture", "k_max",
                                              "p_init", "max_points") if k in prov}
            recorded["xi"] = model.xi
        params = LPVDS().get_params(deep=False)
        return {k: v for k, v in recorded.items() if k in params and k != "layout"}

    def _finish(self, demos: Demos, ts: TrainingSet, layout: Layout, slices, sols, rounds, settings: SolverSettings,
                setup_s, times, record: DemoRecord, provenance: dict, warm_speed=None) -> "LPVDS":
        """The model from the subsystems' solutions: μ-LMI, the speed factor, the independent check, and
        every attribute ``fit`` sets. times: (start, imports [s], data, mixtures, solves done) [perf_counter s];
        warm_speed: (a parent's SpeedFactor, the peak ratio it was fitted under, its kind of gate), kept when it
        still holds (:func:`lpvds.speed.keep_speed`), else σ is fitted anew with that kind of gate alone."""
        t_start, t_imports, t_data, t_mix, t_solve = times
        Ds = [s.D for s in sols]
        mu = solve_mu(layout, Ds)[0] if self.method != "lstsq" else np.ones(len(sols))

        parts = [SubsystemModel(s.mixture, s.A, s.B, s.P, s.D) for s in sols]
        model = Model(ts.scaling, layout, parts, mu, self.xi, tuple(demos.names),
                      provenance={"source": demos.source, "method": self.method, "layout": layout.name,
                                  "n_components": [p.mixture.n_components for p in parts],
                                  "rounds": len(rounds), "samples": len(ts.x), "notes": [],
                                  "xi_terminal": self.xi_terminal, "terminal_radius": self.terminal_radius,
                                  "gating": settings.gating, "mixture": settings.mixture,
                                  "k_max": settings.k_max, "p_init": settings.p_init,
                                  "selection": None, "settings": self.recorded_settings(settings), **provenance},
                      demos=record)
        # the assembled model's fit on the full training set must be the sum the subsystems reported
        self.model_fit_ = check_model_fit(model, ts, sols, settings.ridge)
        x_all = np.concatenate(demos.x)
        model.provenance.update(data_sha256=data_digest(demos), max_points=self.max_points,
                                box=[x_all.min(0).tolist(), x_all.max(0).tolist()],  # where `lpvds check` samples V̇
                                starts=[x[0].tolist() for x in demos.x])   # where simulate and runtime start
        if getattr(demos, "robot", ""):   # the robot the data declare (lpvds demos): simulate drives it
            model.provenance["robot"] = demos.robot
        if getattr(demos, "chain", None) is not None:   # the grasp's coordinates: simulate maps them to all joints
            model.provenance["chain"] = demos.chain.to_dict()
        self.speed_fit_ = None
        t_speed0 = time.perf_counter()
        kept = None
        if self.speed and self.method != "lstsq":   # the unconstrained floor is left as it is
            sc = ts.scaling
            problem = (model.f_lpv_scaled, model.V_scaled, [sc.to_scaled(x) for x in demos.x], list(demos.t), sc.scale,
                       SpeedSettings() if self.speed_max is None else SpeedSettings(
                           s_max=self.speed_max, relaxed=((self.speed_max, PEAK_RELAXED),)),
                       [sc.velocity_to_scaled(v) for v in demos.x_dot])
            if warm_speed is not None:   # an update: the parent's σ, where it still does what a fit asks
                kept = keep_speed(warm_speed[0], *problem, peak_ratio=warm_speed[1], rate=model.decay_rate_scaled)
                if kept is not None and limit_speed(kept[1], model, ts) is not kept[1]:
                    kept = None
                if kept is None and warm_speed[2] in problem[5].gates:   # refitted with the parent's kind of gate alone
                    problem = problem[:5] + (replace(problem[5], gates=(warm_speed[2],)),) + problem[6:]
            self.speed_fit_, model.speed = kept or fit_speed(
                *problem, limit=lambda speed: limit_speed(speed, model, ts), rate=model.decay_rate_scaled)
        model.provenance["speed"] = ({**self.speed_fit_.summary(),
                                      "limited_by_fit": model.speed is not self.speed_fit_.speed,
                                      "kept_from_parent": kept is not None}
                                     if self.speed_fit_ is not None else None)
        if self.speed_fit_ is not None and model.speed is not self.speed_fit_.speed:   # the range σ kept
            model.provenance["speed"].update(s_min=1.0 if model.speed is None else model.speed.s_min,
                                             s_max=1.0 if model.speed is None else model.speed.s_max,
                                             ratio_after=self.speed_fit_.ratio(model.speed))
        t_speed = time.perf_counter()
        q = ts.scaling.from_scaled(ts.x)
        q_dot = ts.scaling.velocity_from_scaled(ts.x_dot)
        cert = check(model, q, n_samples=self.check_samples, seed=self.seed)
        model.certificate = cert.to_dict()
        t_check = time.perf_counter()
        from lpvds.exact import prove    # the proof in rational arithmetic, recorded in the model (its own time)
        self.exact_ = prove(model)
        model.exact = self.exact_.to_dict()

        f_q = model.f(q)
        self.layout_, self.model_, self.certificate_, self.rounds_ = layout, model, cert, rounds
        self.fit_rel_error_ = relative_error(q_dot, f_q)
        self.fit_rel_error_lpv_ = (self.fit_rel_error_ if model.speed is None else
                                   relative_error(q_dot, ts.scaling.velocity_from_scaled(model.f_lpv_scaled(ts.x))))
        self.mse_ = mse(q_dot, f_q)
        self.timings_ = Timings(t_imports, t_data - t_start, t_mix - t_data, t_solve - t_mix, t_speed - t_solve,
                                t_check - t_speed, t_speed - t_speed0)
        self.solutions_ = sols
        norm = float(sum(np.sum(d.x_dot ** 2 * d.weight) for d in slices) / len(ts.x))
        self.subsystem_fit_ = [s.fit / norm for s in sols]  # each subsystem's share of the relative error
        self.setup_s_ = setup_s  # each subsystem's mixture + Gram factor [s]
        model.provenance.update(fit_rel_error=self.fit_rel_error_, mse=self.mse_, fit_rel_error_lpv=self.fit_rel_error_lpv_)
        return self

    # -- using ------------------------------------------------------------------------------------
    def predict(self, X: np.ndarray) -> np.ndarray:
        """Ẋ = f(X): array of shape (n_samples, n_features) [unit/s] for X of shape
        (n_samples, n_features) [data unit], n_features = n_features_in_."""
        X = self._validate(X, reset=False)
        return self.model_.f(X)

    def score(self, X: np.ndarray, X_dot: np.ndarray, sample_weight=None) -> float:
        """1 − Σ‖Ẋ − f(X)‖² / Σ‖Ẋ‖² (dimensionless, at most 1): one minus the relative velocity
        error that fit reports as fit_rel_error_ (the sums weighted by sample_weight, of shape
        (n_samples,), when given)."""
        X = self._validate(X, reset=False)
        _, X_dot = self._validate(X, X_dot, reset=False)
        w = np.ones(len(X)) if sample_weight is None else np.asarray(sample_weight, dtype=float).reshape(-1)
        if w.shape != (len(X),):
            raise DataError(f"sample_weight has {w.size} values, X has {len(X)} samples")
        num = float(np.sum(w[:, None] * (X_dot - self.model_.f(X)) ** 2))
        den = float(np.sum(w[:, None] * X_dot ** 2))
        return 1.0 - (num / den if den > 0 else (np.inf if num > 0 else 0.0))

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True     # X_dot has the width of X
        tags.target_tags.required = True
        return tags


def limit_speed(speed, model: Model, ts: TrainingSet, *, ratio: float = 3.0, slack: float = 0.2):
    """The speed factor, pulled toward σ ≡ 1 (pace 1 − α(1 − pace), α = 1, 1/2, 1/4, ..., 0) until the
    velocity error of σf on the training set is at most max(ratio × that of f, that of f + slack),
    and never above 1 (the zero field's). σ is fitted to the time the rollouts take; where they stray
    from the demos it can also speed f up at the demo states, and this keeps that from making the
    field worse than useless there. Every pace stays in (0, 1], so σ ≥ 1 still holds."""
    if speed is None:
        return None
    to_q = ts.scaling.velocity_from_scaled
    q_dot = to_q(ts.x_dot)
    f = model.f_lpv_scaled(ts.x)
    base = relative_error(q_dot, to_q(f))
    bound = min(1.0, max(ratio * base, base + slack))
    V = model.V_scaled(ts.x)
    r = None if speed.rate is None else model.decay_rate_scaled(ts.x)
    for alpha in (1.0, 0.5, 0.25, 0.125, 0.0625):
        trial = speed if alpha == 1.0 else replace(speed, pace=1.0 - alpha * (1.0 - speed.pace))
        if relative_error(q_dot, to_q(trial(V, ts.x, r)[:, None] * f)) <= bound:
            return trial
    return None
