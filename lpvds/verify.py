"""Checks that take no one's word: a subsystem's answer against the data slice that was sent,
and a model against the data it claims to be learned from. Plain numpy (no solver, no zenoh).

``verify_solution`` is what the coordinator runs on every reply from a worker before using it:

  * shapes against the subsystem (n, p from the slice the coordinator sent; K from the worker's
    ready message and earlier replies of the same setup; the mixture on n coordinates, or on
    n + p under ``settings.gating`` "inputs"), every array finite;
  * the mixture (positive weights summing to 1, nonsingular precision factors) and, within one
    setup, the same mixture and initial P as the earlier replies;
  * P symmetric and ≻ 0, D symmetric; every Theorem-2 LMI L_k(ξ_k) ≺ 0 by its eigenvalues
    (ξ_k: ξ, or ``xi_terminal`` for the components near the target, as the solver imposes them);
  * the budget the request imposed: D ⪯ cap (a certified answer), ‖D‖ ⪯ d_max I (a proposal);
    the request's P kept when it gave one (and asked for no refinement);
  * the fit recomputed from the slice with the reply's mixture, A and B equals the reported fit.

It cannot prove that an answer is optimal: a worker that solves another convex problem
honestly (another mixture, say) returns a valid, truthfully scored, but worse answer. Keeping
such workers out is the job of identities (TLS and the router's access control).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from lpvds.errors import LPVDSError
from lpvds.mixture import Mixture, gate_input
from lpvds.subsystem import SolverSettings, SubsystemData, SubsystemSolution, lmi_stack

#: Relative tolerance between a reported fit and the coordinator's recomputation, relative to
#: the slice's scale Σw‖ẋ‖²/M (the fit of f ≡ 0). Honest replies differ only by round-off between
#: the worker's Gram-factor form (‖RᵀΘ − C‖² + c0, which cancels Σ‖ẋ‖² against its projection)
#: and the direct sum Σ‖ẋ − f‖²: measured ≤ 7e-15 of that scale on openbox and pouring (per-joint,
#: groups, ξ_terminal 2) and on stacked 28-D data (per-arm, auto). 1e-8 leaves six orders of
#: magnitude; a forged answer that moves A by a visible amount (5 I) changes the fit by O(1).
FIT_RTOL = 1e-8
#: Round-off allowed in D ⪯ cap and in symmetry, relative to the matrices' scale (the solver's
#: feasibility tolerance is 1e-8; budgets compose with a 1e-3 margin).
BUDGET_TOL = 1e-6
SYMMETRY_TOL = 1e-9


class ReplyRejected(LPVDSError):
    """A worker's answer that fails verification (its message says which check)."""


@dataclass
class SetupReference:
    """What the first verified reply of one setup (one worker's solver for a subsystem) fixed:
    later replies of the same setup must agree. K: from the ready message(s)."""

    K: set
    mixture: Mixture | None = None
    P_init: np.ndarray | None = None
    gamma: np.ndarray | None = None     # the mixture's activations on the slice (M, K), computed once


def decay_rates(mixture: Mixture, settings: SolverSettings) -> np.ndarray:
    """ξ_k (K,) as :meth:`lpvds.subsystem.SubsystemSolver.decay_rates` computes them."""
    xis = np.full(mixture.n_components, settings.xi)
    if settings.xi_terminal is not None:
        dist = np.linalg.norm(mixture.means, axis=1)
        xis[(dist <= settings.terminal_radius) | (dist == dist.min())] = max(settings.xi_terminal, settings.xi)
    return xis


def slice_scale(data: SubsystemData) -> float:
    """Σ_j w_j ẋ_j² / M of a slice: the fit of f ≡ 0, the scale of every fit on it."""
    w = np.ones(data.x.shape[1]) if data.weight is None else np.asarray(data.weight, float)
    return float(np.sum(data.x_dot ** 2 * w) / len(data.x))


def subsystem_fit(data: SubsystemData, mixture: Mixture, A: np.ndarray, B: np.ndarray, ridge: float,
                  gamma: np.ndarray | None = None) -> float:
    """Σ_m Σ_j w_j (ẋ_mj − f_mj)² / M + ridge Σ_k Σ_j w_j (‖A_k[j]‖² + ‖B_k[j]‖²): the solver's
    objective (``SubsystemSolver.fit_residual``) evaluated directly from the slice, for A (K, n, n),
    B (K, n, p). gamma (M, K):
    the mixture's activations on the slice, when already computed."""
    w = np.ones(data.x.shape[1]) if data.weight is None else np.asarray(data.weight, float)
    if gamma is None:
        gamma = mixture.gamma(gate_input(mixture, data.x, data.w))  # (M, K)
    z = np.hstack([data.x, data.w])                                 # (M, n + p)
    zk = z @ np.concatenate([A, B], axis=2).transpose(0, 2, 1)      # (K, M, n): A_k x + B_k w
    f = np.einsum("mk,kmi->mi", gamma, zk)
    r = data.x_dot - f
    ridge_term = ridge * float(np.sum((np.sum(A ** 2, axis=2) + np.sum(B ** 2, axis=2)) * w))
    return float(np.sum(r ** 2 * w) / len(data.x)) + ridge_term


def _finite(name: str, a) -> None:
    a = np.asarray(a, dtype=float)
    if not np.isfinite(a).all():
        raise ReplyRejected(f"{name} has {int((~np.isfinite(a)).sum())} non-finite values")


def _symmetric(name: str, M: np.ndarray) -> None:
    if np.abs(M - M.T).max(initial=0.0) > SYMMETRY_TOL * max(1.0, np.abs(M).max(initial=0.0)):
        raise ReplyRejected(f"{name} is not symmetric")


def verify_solution(sol: SubsystemSolution, data: SubsystemData, settings: SolverSettings, request,
                    reference: SetupReference | None = None) -> float:
    """Raise ReplyRejected unless ``sol`` is a valid answer to ``request`` (a SolveRequest) on the
    slice ``data``; returns the recomputed max_k λ_max(L_k). ``reference`` (updated on success)
    holds what earlier replies of the same setup fixed."""
    with np.errstate(all="ignore"):   # huge values overflow to inf/NaN, and are then refused
        return _verify(sol, data, settings, request, reference)


def _verify(sol, data, settings, request, reference) -> float:
    n, p = data.x.shape[1], data.w.shape[1]
    A, B, P, D, mx = sol.A, sol.B, sol.P, sol.D, sol.mixture
    if mx is None:
        raise ReplyRejected("no mixture")
    K = len(A)
    g = n + p if settings.gating == "inputs" else n        # the coordinates γ reads
    shapes = {"A": (A.shape, (K, n, n)), "B": (B.shape, (K, n, p)), "P": (P.shape, (n, n)),
              "D": (D.shape, (n + p, n + p)), "weights": (mx.weights.shape, (K,)), "means": (mx.means.shape, (K, g)),
              "precisions_cholesky": (mx.precisions_cholesky.shape, (K, g, g))}
    for name, (got, want) in shapes.items():
        if tuple(got) != want:
            raise ReplyRejected(f"{name} has shape {tuple(got)}, subsystem (n={n}, p={p}, K={K}, "
                                f"gating {settings.gating}) needs {want}")
    if not 1 <= K <= max_components(settings, len(data.x)):
        raise ReplyRejected(f"K = {K} components, more than the settings allow")
    if reference is not None and reference.K and K not in reference.K:
        raise ReplyRejected(f"K = {K} components, the worker's ready message said {sorted(reference.K)}")
    for name, a in (("A", A), ("B", B), ("P", P), ("D", D), ("weights", mx.weights), ("means", mx.means),
                    ("precisions_cholesky", mx.precisions_cholesky), ("fit", sol.fit), ("lmi_max", sol.lmi_max),
                    ("solve_s", sol.solve_s)):
        _finite(name, a)
    if not (mx.weights > 0).all() or abs(float(mx.weights.sum()) - 1.0) > 1e-6:
        raise ReplyRejected("mixture weights are not positive with sum 1")
    if not (np.abs(np.diagonal(mx.precisions_cholesky, axis1=1, axis2=2)) > 0).all():
        raise ReplyRejected("a mixture precision factor is singular")
    if reference is not None and reference.mixture is not None:
        same = all(np.array_equal(a, b) for a, b in zip(
            (mx.weights, mx.means, mx.precisions_cholesky),
            (reference.mixture.weights, reference.mixture.means, reference.mixture.precisions_cholesky)))
        if not same:
            raise ReplyRejected("the mixture differs from the one of earlier replies")
    _symmetric("P", P)
    _symmetric("D", D)
    p_min = float(np.linalg.eigvalsh(P).min())
    if not p_min > 0:
        raise ReplyRejected(f"P has eigenvalue {p_min:.3g} ≤ 0")
    if request.P is not None and not request.refine_p:
        asked = (np.asarray(request.P, float) + np.asarray(request.P, float).T) / 2
        if not np.array_equal(P, asked):
            raise ReplyRejected("P is not the one the request gave")
    if request.P is None and not request.refine_p and reference is not None and reference.P_init is not None:
        if not np.array_equal(P, reference.P_init):
            raise ReplyRejected("P differs from the initial P of earlier replies")
    xis = decay_rates(mx, settings)
    lmi = float(np.linalg.eigvalsh(lmi_stack(A, B, P, D, xis)).max())
    if not lmi < 0:
        raise ReplyRejected(f"a Theorem-2 LMI has eigenvalue {lmi:.3g} ≥ 0")
    cap = settings.d_max * np.eye(n + p) if request.cap is None else np.asarray(request.cap, float)
    excess = float(np.linalg.eigvalsh((D - cap + (D - cap).T) / 2).max())
    if not excess <= BUDGET_TOL * max(1.0, float(np.abs(cap).max())):
        what = "the certified budget" if request.cap is not None else f"d_max = {settings.d_max:g}"
        raise ReplyRejected(f"D exceeds {what} (λ_max(D − cap) = {excess:.3g})")
    if reference is not None and reference.mixture is not None:   # the same mixture (checked above)
        if reference.gamma is None:
            reference.gamma = mx.gamma(gate_input(mx, data.x, data.w))
        fit = subsystem_fit(data, mx, A, B, settings.ridge, reference.gamma)
    else:
        fit = subsystem_fit(data, mx, A, B, settings.ridge)
    scale = slice_scale(data)
    if not abs(fit - sol.fit) <= FIT_RTOL * max(scale, abs(fit)):   # (a NaN fails too)
        raise ReplyRejected(f"reported fit {sol.fit:.6g}, but its A, B and mixture fit the slice to {fit:.6g}")
    if reference is not None:
        if reference.mixture is None:
            reference.mixture = mx
        if request.P is None and not request.refine_p and reference.P_init is None:
            reference.P_init = P.copy()
    return lmi


def max_components(settings: SolverSettings, samples: int) -> int:
    """The most mixture components a worker may fit: n_components, or the top of the BIC range
    for "auto" (``settings.k_max``, what ``subsystem.fit_gating`` passes to
    :func:`lpvds.mixture.fit_mixture`); never more than the samples."""
    k = settings.k_max if settings.n_components == "auto" else int(settings.n_components)
    return max(1, min(k, samples))


def verify_ready(msg: dict, settings: SolverSettings, samples: int) -> None:
    """A worker's ready message: 1 ≤ K ≤ max_components, a finite set-up time."""
    top = max_components(settings, samples)
    if not 1 <= msg["K"] <= top:
        raise ReplyRejected(f"ready message with K = {msg['K']} (these settings allow 1..{top})")
    if not (np.isfinite(msg["setup_s"]) and msg["setup_s"] >= 0):
        raise ReplyRejected(f"ready message with set-up time {msg['setup_s']!r}")


# -- provenance: which data a model was learned from ----------------------------------------------
def data_digest(demos) -> str:
    """sha256 (hex) of the demonstrations as loaded (a :class:`lpvds.data.Demos`, after the
    loader's repairs): the target, then each demo's positions and velocities, as little-endian
    float64 in C order, each array preceded by its shape. Times and names are not included (the
    learner does not use them)."""
    h = hashlib.sha256(b"lpvds-demos-v1\0")

    def put(a):
        a = np.ascontiguousarray(np.asarray(a, dtype="<f8"))
        h.update(np.asarray(a.shape, dtype="<i8").tobytes() + b"|")
        h.update(a.tobytes())

    put(demos.target)
    h.update(np.asarray([len(demos.x)], dtype="<i8").tobytes())
    for x, v in zip(demos.x, demos.x_dot):
        put(x)
        put(v)
    return h.hexdigest()


def training_fit(model, ts) -> float:
    """The model's relative error Σ‖q̇ − f(q)‖²/Σ‖q̇‖² on a training set ``ts`` (data units),
    as the learner reports it (``fit_rel_error``)."""
    from lpvds.metrics import relative_error
    q = ts.scaling.from_scaled(ts.x)
    return relative_error(ts.scaling.velocity_from_scaled(ts.x_dot), model.f(q))


def provenance_check(model, demos) -> tuple[dict, list[str]]:
    """Compare ``model`` with the demonstrations it claims to be learned from (its provenance:
    ``data_sha256``, ``max_points``, ``fit_rel_error``). Returns (facts, causes): facts for JSON
    (``data_sha256``, ``data_matches``, ``fit_on_data``, ``fit_recorded``, ``scaling_matches``),
    causes a list of sentences, empty when the model is the one learned from these data. A model file
    that records no digest or no fit (data_matches None) cannot be matched with any data: that is a
    cause too, never a pass. A model taught again (``lpvds learn --update``) is learned from these data when
    its demo record names exactly their demos (:func:`_record_check`)."""
    from lpvds.preprocessing import training_set
    prov = model.provenance or {}
    record = getattr(model, "demos", None)
    if record is not None and (prov.get("lineage") or {}).get("parent_sha256"):   # an update: its own record
        from lpvds.lineage import demo_digest
        if [demo_digest(x, v) for x, v in zip(demos.x, demos.x_dot)] == list(record.digests):
            return _record_check(model, demos, record, prov)
    digest = data_digest(demos)
    recorded = prov.get("data_sha256")
    causes = []
    facts = {"data_sha256": digest, "data_matches": None if recorded is None else digest == recorded}
    missing = [k for k in ("data_sha256", "fit_rel_error") if prov.get(k) is None]
    if missing:
        causes.append(f"no provenance ({' and '.join(missing)} missing from the model file): cannot tell whether "
                      f"this model was learned from {demos.source}")
    if recorded is not None and digest != recorded:
        causes.append(f"the data's sha256 {digest[:16]}… differs from the recorded {str(recorded)[:16]}…")
    ts = training_set(demos, max_points=int(prov.get("max_points", 4000)), basis=model.scaling.basis)
    d_target = float(np.max(np.abs(model.scaling.target - ts.scaling.target)))
    rel_scale = float(np.max(np.abs(model.scaling.scale / ts.scaling.scale - 1.0)))
    facts["scaling_matches"] = bool(d_target <= 1e-9 * max(1.0, float(np.abs(ts.scaling.target).max()))
                                    and rel_scale <= 1e-9)
    if d_target > 1e-9 * max(1.0, float(np.abs(ts.scaling.target).max())):
        causes.append(f"the model's target is {d_target:.3g} away from the data's")
    if rel_scale > 1e-9:
        causes.append(f"the model's scaling differs from the data's by a factor up to {1 + rel_scale:.3g}")
    fit = training_fit(model, ts)
    fit_rec = prov.get("fit_rel_error")
    facts["fit_on_data"] = float(fit) if np.isfinite(fit) else None
    facts["fit_recorded"] = fit_rec
    if fit_rec is not None and not (np.isfinite(fit) and abs(fit - float(fit_rec)) <= 1e-8 * max(abs(float(fit_rec)), 1e-12)):
        causes.append(f"its fit on the data is {fit:.6g}, the recorded fit {float(fit_rec):.6g}")
    return facts, causes


def _thinned_from(record, demos) -> bool:
    """Whether every demo of ``record`` is samples of the matching demo of ``demos``: its times among the demo's, and
    its positions and velocities there exactly the demo's."""
    for xr, vr, tr, x, v, t in zip(record.x, record.x_dot, record.t, demos.x, demos.x_dot, demos.t):
        t = np.asarray(t, float)
        idx = np.searchsorted(t, tr)
        if not (np.all(idx < len(t)) and np.array_equal(t[np.minimum(idx, len(t) - 1)], tr)
                and np.array_equal(x[idx], xr) and np.array_equal(v[idx], vr)):
            return False
    return len(record.x) == len(demos.x)


def _record_check(model, demos, record, prov) -> tuple[dict, list[str]]:
    """provenance_check for an updated model whose record names exactly these demos (each demo's digest, in
    order): its fit on the record, in its scaling (the parent's), against the recorded fit."""
    from lpvds.preprocessing import training_set
    facts = {"data_sha256": data_digest(demos), "data_matches": True, "scaling_matches": True,
             "learned_by_update": True}
    ts = training_set(record.to_demos(model.target, model.names), scaling=model.scaling, stride=1)
    fit, fit_rec = training_fit(model, ts), prov.get("fit_rel_error")
    facts["fit_on_data"], facts["fit_recorded"] = (float(fit) if np.isfinite(fit) else None), fit_rec
    causes = [] if _thinned_from(record, demos) else [
        "the demonstrations it records are not samples of these data's (their digests match, their samples do not)"]
    if fit_rec is None:
        causes.append("no provenance (fit_rel_error missing from the model file)")
    elif not (np.isfinite(fit) and abs(fit - float(fit_rec)) <= 1e-8 * max(abs(float(fit_rec)), 1e-12)):
        causes.append(f"its fit on the demos it records is {fit:.6g}, the recorded fit {float(fit_rec):.6g}")
    return facts, causes


def check_model_fit(model, ts, solutions, ridge: float) -> float:
    """The assembled model's LPV field on the full training set ``ts`` (scaled units, weights
    scale²/mean(scale²) as the slices have them), plus the ridge terms, against the sum of the
    subsystems' reported fits. Raises LPVDSError when they differ; returns the recomputed sum.
    Call it before a speed factor is attached (it evaluates ``model.f_scaled``)."""
    w = ts.scaling.scale ** 2 / np.mean(ts.scaling.scale ** 2)
    r = ts.x_dot - model.f_scaled(ts.x)
    total = float(np.sum(r ** 2 * w) / len(ts.x))
    for sub, part in zip(model.layout.subsystems, model.parts):
        total += ridge * float(np.sum((np.sum(part.A ** 2, axis=2) + np.sum(part.B ** 2, axis=2)) * w[list(sub.owns)]))
    reported = float(sum(s.fit for s in solutions))
    scale = float(np.sum(ts.x_dot ** 2 * w) / len(ts.x))
    if not abs(total - reported) <= FIT_RTOL * max(scale, abs(total)):
        raise LPVDSError(f"the assembled model fits the training data to {total:.6g}, its subsystems reported "
                         f"{reported:.6g}: the model is not the one the answers describe")
    return total


#: Two verified answers to one request agree when their fits differ by at most AGREE_FIT_RTOL (relative)
#: and every matrix (A, B, P, D, the mixture) by at most AGREE_MATRIX_RTOL of its norm. An honest solve
#: is deterministic for one request (seeded mixture, the same SDP, Clarabel without warm start): on one
#: machine two workers' answers are bitwise equal; the tolerance leaves room for another BLAS.
AGREE_FIT_RTOL = 1e-6
AGREE_MATRIX_RTOL = 1e-4


def disagreement(a: SubsystemSolution, b: SubsystemSolution) -> str | None:
    """None when the verified answers ``a`` and ``b`` to one request agree (within AGREE_*_RTOL), else
    what differs first, e.g. "fit 0.085 vs 462" or "A differs by 3.1 (relative)"."""
    if abs(a.fit - b.fit) > AGREE_FIT_RTOL * max(abs(a.fit), abs(b.fit), 1e-12):
        return f"fit {a.fit:.6g} vs {b.fit:.6g}"
    pairs = [("A", a.A, b.A), ("B", a.B, b.B), ("P", a.P, b.P), ("D", a.D, b.D)]
    if a.mixture is not None and b.mixture is not None:
        pairs += [("mixture weights", a.mixture.weights, b.mixture.weights),
                  ("mixture means", a.mixture.means, b.mixture.means)]
    for name, x, y in pairs:
        x, y = np.asarray(x, float), np.asarray(y, float)
        if x.shape != y.shape:
            return f"{name} has shape {x.shape} vs {y.shape}"
        scale = max(float(np.linalg.norm(x)), float(np.linalg.norm(y)), 1e-12)
        gap = float(np.linalg.norm(x - y)) / scale
        if gap > AGREE_MATRIX_RTOL:
            return f"{name} differs by {gap:.3g} (relative)"
    return None
