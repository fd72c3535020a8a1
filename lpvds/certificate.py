"""The independent stability check, in plain numpy: no solver's word is taken.

A model is certified only when all of these hold:
  * the decay rate ξ > 0 (finite);
  * every Theorem-2 LMI: λ_max(L_ki) < 0 for every subsystem i and component k;
  * the μ-LMI: λ_max(Σ μ_i T_iᵀ D_i T_i) ≤ 0, with every μ_i > 0;
  * every P_i ≻ 0;
  * with a speed factor σ (ẋ = σ(x) f, :mod:`lpvds.speed`): every stored pace coefficient in
    (0, 1], hence σ ≥ 1 at every state (σ is 1 over a convex combination of them), so that the
    LMIs' ∇V·f ≤ −ξV gives σ ∇V·f ≤ −ξV;
  * V̇ + ξV ≤ 0 on the training data and on sampled states in the data's bounding box,
    evaluated through the model's own f (σ included) and ∇V (so it also checks the assembly).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from lpvds import defaults
from lpvds.composition import composition_matrix
from lpvds.preprocessing import basis_problem
from lpvds.subsystem import SOLVER_CONSTRAINTS, dissipativity_lmi

#: Relative round-off allowance for V̇ + ξV ≤ 0 (ratio to V) and for λ_max of the μ-LMI.
TOLERANCE = 1e-9


@dataclass(frozen=True)
class Certificate:
    """lmi_max: per subsystem, max_k λ_max(L_ki); composition_max: λ_max of the μ-LMI;
    p_min: per subsystem λ_min(P_i); mu_min: min μ_i; vdot_data_max, vdot_sample_max:
    max of (V̇ + ξV)/V over data / samples; margin: the smallest slack of all (> 0 holds);
    speed_min: the least value the speed factor can take, 1 / max pace (1.0 without one; not in
    the margin: it must be ≥ 1)."""

    certified: bool
    margin: float
    lmi_max: tuple
    composition_max: float
    p_min: tuple
    mu_min: float
    vdot_data_max: float
    vdot_sample_max: float
    n_samples: int
    failures: tuple
    speed_min: float = 1.0

    def to_dict(self) -> dict:
        """Every field, as a plain dict (for JSON)."""
        return asdict(self)


def vdot_ratio(model, q: np.ndarray) -> np.ndarray:
    """(V̇ + ξV)/V, shape (M,) [1/s], at states q (M, n) in data units; ≤ 0 where the decrease
    condition holds (nan at q*)."""
    v = model.V(q)
    vdot = np.einsum("mi,mi->m", model.dV(q), model.f(q))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(v > 1e-12, (vdot + model.xi * v) / v, np.nan)


#: states sampled by default for the V̇ check (`lpvds check --samples`, the learner's own check)
CHECK_SAMPLES = defaults.CHECK_SAMPLES


def check(model, data_q: np.ndarray | None = None, *, n_samples: int = CHECK_SAMPLES, seed: int = 0,
          box: tuple[np.ndarray, np.ndarray] | None = None) -> Certificate:
    """Check ``model`` (a :class:`lpvds.model.Model`). data_q: (M, n) states in data units;
    samples are drawn uniformly in ``box`` (lo, hi), each (n,) in data units, by default the bounding
    box of data_q."""
    failures = []
    if not SOLVER_CONSTRAINTS["xi"].holds(model.xi):   # with ξ ≤ 0 the LMIs below prove no decrease of V
        failures.append(f"decay rate ξ ≤ 0 (ξ = {model.xi!r}; the certificate needs ξ > 0)")
    lmi_max = []
    for i, (sub, part) in enumerate(zip(model.layout.subsystems, model.parts)):
        worst = max(float(np.linalg.eigvalsh(dissipativity_lmi(part.A[k], part.B[k], part.P, part.D, model.xi, sub.p)).max())
                    for k in range(len(part.A)))
        lmi_max.append(worst)
        if not worst < 0:
            failures.append(f"subsystem {i}: Theorem-2 LMI has eigenvalue {worst:.3g} ≥ 0")
    p_min = [float(np.linalg.eigvalsh(part.P).min()) for part in model.parts]
    failures += [f"subsystem {i}: P has eigenvalue {p:.3g} ≤ 0" for i, p in enumerate(p_min) if not p > 0]
    mu = np.asarray(model.mu, dtype=float)
    if not (mu > 0).all():
        failures.append(f"μ has a non-positive entry ({mu.min():.3g})")
    comp = composition_matrix(model.layout, [p.D for p in model.parts], mu)
    comp_max = float(np.linalg.eigvalsh((comp + comp.T) / 2).max())
    scale = max(1.0, float(np.abs(comp).max()))
    if not comp_max <= TOLERANCE * scale:
        failures.append(f"composition μ-LMI has eigenvalue {comp_max:.3g} > 0")
    basis = getattr(model.scaling, "basis", None)
    if basis is not None and (problem := basis_problem(basis, model.n)):   # else V̇ in data units is not V̇ in scaled
        failures.append(f"the scaling's basis {problem}")
    speed_min = 1.0
    speed = getattr(model, "speed", None)
    if speed is not None:
        pace = np.asarray(speed.pace, dtype=float)
        if not (np.isfinite(pace).all() and pace.min() > 0):
            failures.append(f"speed factor: pace coefficient {np.nanmin(pace):.3g} ≤ 0 or not finite")
            speed_min = 0.0
        else:
            speed_min = float(1.0 / pace.max())
            if not pace.max() <= 1.0:
                failures.append(f"speed factor: pace coefficient {pace.max():.6g} > 1 (σ ≥ {speed_min:.6g}, "
                                f"not ≥ 1)")

    def worst_ratio(q):
        r = vdot_ratio(model, q)
        return float(np.nanmax(r)) if np.isfinite(r).any() else -np.inf

    vd_data = worst_ratio(np.asarray(data_q, float)) if data_q is not None and len(data_q) else -np.inf
    if vd_data > TOLERANCE:
        failures.append(f"V̇ + ξV > 0 on the data (worst ratio {vd_data:.3g})")
    if box is None and data_q is not None and len(data_q):
        box = (np.min(data_q, axis=0), np.max(data_q, axis=0))
    vd_samp, m = -np.inf, 0
    if box is not None and n_samples:
        rng = np.random.default_rng(seed)
        lo, hi = (np.asarray(b, float) for b in box)
        for start in range(0, n_samples, 20_000):
            m_chunk = min(20_000, n_samples - start)
            vd_samp = max(vd_samp, worst_ratio(lo + (hi - lo) * rng.random((m_chunk, model.n))))
        m = n_samples
        if vd_samp > TOLERANCE:
            failures.append(f"V̇ + ξV > 0 at sampled states (worst ratio {vd_samp:.3g})")
    margin = min(-max(lmi_max), -comp_max, min(p_min), float(mu.min()),
                 -vd_data if np.isfinite(vd_data) else np.inf, -vd_samp if np.isfinite(vd_samp) else np.inf)
    return Certificate(not failures, float(margin), tuple(lmi_max), comp_max, tuple(p_min), float(mu.min()),
                       vd_data, vd_samp, m, tuple(failures), speed_min)


def mixture_box(model, n_sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """A sampling box (lo, hi), each (n,) in data units, for a model that records none: the union,
    over every subsystem's mixture components, of mean ± n_sigma σ per coordinate (σ² the diagonal
    of the component's covariance, on the coordinates its γ_k reads), and the attractor."""
    lo, hi = np.zeros(model.n), np.zeros(model.n)    # the attractor is the origin of the scaled state
    for sub, part in zip(model.layout.subsystems, model.parts):
        mix = part.mixture
        cols = list(sub.owns) + (list(sub.reads) if mix.means.shape[1] > len(sub.owns) else [])
        U = np.asarray(mix.precisions_cholesky, float)
        sd = np.sqrt(np.stack([np.diag(np.linalg.inv(u @ u.T)) for u in U]))    # (K, d)
        lo[cols] = np.minimum(lo[cols], (mix.means - n_sigma * sd).min(axis=0))
        hi[cols] = np.maximum(hi[cols], (mix.means + n_sigma * sd).max(axis=0))
    return model.scaling.box_from_scaled(lo, hi)


def sampling_box(model, q: np.ndarray | None = None) -> tuple[tuple[np.ndarray, np.ndarray], str]:
    """Where the V̇ check samples states, and why ("data", "recorded" or "mixtures"): the data's bounding box,
    else the one learn recorded, else the box of the model's own mixtures: never nowhere.
    q: data states (M, n) or None; the box is (lo, hi), each (n,) in data units."""
    if q is not None and len(q):
        return (np.min(q, axis=0), np.max(q, axis=0)), "data"
    box = (model.provenance or {}).get("box")
    if box:
        return (np.asarray(box[0], float), np.asarray(box[1], float)), "recorded"
    return mixture_box(model), "mixtures"


def require_certified(model, *, n_samples: int = CHECK_SAMPLES, exact: bool = False) -> Certificate:
    """The gate before a model moves a robot: its certificate checked again here (:func:`check`, on
    ``sampling_box``'s states) and, with ``exact``, proved in rational arithmetic (:func:`lpvds.exact.prove`).
    Returns the Certificate; raises NotCertifiedError (exit 3) naming every failure otherwise."""
    from lpvds.errors import NotCertifiedError
    box, _ = sampling_box(model)
    cert = check(model, n_samples=n_samples, box=box)
    failures = list(cert.failures)
    if cert.certified and exact:
        from lpvds.exact import prove
        proof = prove(model)
        failures += [f"exact proof: {f}" for f in proof.failures] if not proof.proved else []
    if failures or not cert.certified:
        why = "; ".join(failures) or "its certificate does not hold"
        raise NotCertifiedError(f"NOT certified: {why}", failures)
    return cert
