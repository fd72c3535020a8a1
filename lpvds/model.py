"""The learned model: f(q), V(q), ∇V(q), and its file format (npz + JSON metadata, no pickle).

In scaled coordinates x = Uᵀ(q − q*) / s (``Scaling``; U = I unless the layout is "principal"), subsystem i evaluates
f_i = Σ_k γ_k(x_i)(A_k x_i + B_k w_i) and V_i = x_iᵀ P_i x_i; V = Σ μ_i V_i. Velocities come
back in data units (q̇ = U(s ⊙ ẋ)); V is dimensionless (scaled units). With a speed factor
(:mod:`lpvds.speed`, ``Model.speed``) the model's field is σ(x) f(x), σ ≥ 1: ``f``, ``f_scaled``
and everything that rolls out use it; ``f_lpv_scaled`` is the LPV-DS alone.

File layout (version 1): arrays ``target``, ``scale``, ``mu`` and for each subsystem i the arrays
``s{i}.owns``, ``s{i}.reads``, ``s{i}.weights``, ``s{i}.means``, ``s{i}.precisions_cholesky``,
``s{i}.A`` (K, n_i, n_i), ``s{i}.B`` (K, n_i, p_i), ``s{i}.P`` (n_i, n_i), ``s{i}.D``
(p_i + n_i, p_i + n_i; ordered (w_i, x_i)); the mixture's ``means`` (K, d_i) and
``precisions_cholesky`` (K, d_i, d_i) with d_i = n_i (γ of x_i, gating "own", every file written
before gating existed) or d_i = n_i + p_i (γ of (x_i, w_i), gating "inputs"); and ``meta``, a JSON string with ``format``,
``version``, ``xi``, ``names``, ``layout`` (name), ``certificate`` (margins) and ``provenance``.
Optional: ``basis`` (n, n), U, orthonormal columns (a file without it has U = I). Optional (a file without them has σ ≡ 1): ``speed.range`` (2,) and ``speed.pace`` (m + 2,) or (K, m + 2),
the speed factor's log-V range and coefficients, with, for K > 1, its gate: either ``speed.rate`` (2,),
the range of log r (r = −V̇/V of f, 1/s) its K splines span, or ``speed.gate.weights`` (K,),
``speed.gate.means`` (K, n) and ``speed.gate.precisions_cholesky`` (K, n, n), a mixture on the scaled
state (:class:`lpvds.speed.SpeedFactor`); ``speed.peak`` (1,), the demonstrations' peak speed it was fitted
against [data unit/s]. Optional in ``meta``:
``exact``, the exact proof ``lpvds learn`` ran (:class:`lpvds.exact.ExactResult`, ``proved`` true or
false; files without it: not run). Optional: ``demos.*`` and ``demos`` in ``meta``, the demonstrations it
was learned from (:mod:`lpvds.lineage`; a file without them cannot be updated). Optional: ``signature`` and ``signer``, a coordinator's signature of every
other field and its certificate (:mod:`lpvds.signing`).
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from lpvds.atomic import atomic_file
from lpvds.errors import ModelFileError
from lpvds.field import PaddedField
from lpvds.layout import Layout, Subsystem
from lpvds.lineage import DemoRecord
from lpvds.mixture import Mixture, gate_input
from lpvds.preprocessing import Scaling, basis_problem
from lpvds.speed import SpeedFactor, decay_rate

FORMAT = "lpvds-model"
VERSION = 1


@dataclass(frozen=True)
class SubsystemModel:
    """A (K, n, n), B (K, n, p), P (n, n), D (p+n, p+n) of one subsystem, with its γ_k."""

    mixture: Mixture
    A: np.ndarray
    B: np.ndarray
    P: np.ndarray
    D: np.ndarray

    def __post_init__(self):
        # W (n + p, K n): [x, w] @ W gives every component's A_k x + B_k w at once
        K, n = self.A.shape[:2]
        W = np.concatenate([self.A, self.B], axis=2).transpose(2, 0, 1).reshape(-1, K * n)
        object.__setattr__(self, "_W", W)

    def f_scaled(self, x_own: np.ndarray, w: np.ndarray) -> np.ndarray:
        """ẋ_i (M, n) for scaled x_i (M, n) and w_i (M, p); γ_k of x_i, or of (x_i, w_i) when the
        mixture is on n + p coordinates (gating "inputs")."""
        return self.f_gamma(x_own, w, self.mixture.gamma(gate_input(self.mixture, x_own, w)))

    def f_gamma(self, x_own: np.ndarray, w: np.ndarray, gamma: np.ndarray) -> np.ndarray:
        """Σ_k γ_k (A_k x_i + B_k w_i), shape (M, n), for x_i (M, n), w_i (M, p) and activations gamma (M, K)."""
        K, n = self.A.shape[:2]
        z = (np.hstack([x_own, w]) @ self._W).reshape(-1, K, n)
        return np.einsum("mk,mki->mi", gamma, z)

    @property
    def gating(self) -> str:
        """"inputs" when γ_k reads (x_i, w_i) (a mixture on n + p > n coordinates), else "own"."""
        return "inputs" if self.mixture.means.shape[1] > self.A.shape[1] else "own"


@dataclass
class Model:
    """A learned LPV-DS and its Lyapunov function; ``certificate`` holds the independent check.

    mu: (N,) weights of V = Σ μ_i V_i (dimensionless); xi: the certified decay rate ξ [1/s]."""

    scaling: Scaling
    layout: Layout
    parts: list[SubsystemModel]
    mu: np.ndarray
    xi: float
    names: tuple[str, ...] = ()
    certificate: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    speed: SpeedFactor | None = None      # σ(V) of ẋ = σ f; None: σ ≡ 1
    exact: dict | None = None             # lpvds.exact.ExactResult.to_dict() of `lpvds learn`; None: not run
    demos: DemoRecord | None = None       # the demos it was learned from (lpvds.lineage); None: not recorded

    @property
    def n(self) -> int:
        """The state's dimension."""
        return self.layout.n

    @property
    def target(self) -> np.ndarray:
        """The attractor q*, shape (n,), in data units (e.g. [rad])."""
        return self.scaling.target

    @property
    def certified(self) -> bool:
        """Whether the recorded independent check certified the model."""
        return bool(self.certificate.get("certified", False))

    # -- evaluation (vectorised over rows) ---------------------------------------------------
    @cached_property
    def _padded(self) -> PaddedField:
        return PaddedField(self.layout, self.parts, self.mu, self._same_gamma)

    def f_scaled(self, x: np.ndarray) -> np.ndarray:
        """ẋ = σ(V(x)) f(x) for scaled states x (M, n), shape (M, n)."""
        if len(x) <= 64:   # a few states (a control loop): all subsystems at once
            return self._padded(x, self.speed)
        out = self.f_lpv_scaled(x)
        if self.speed is not None:
            out *= self.speed(self.V_scaled(x), x, self._rate(x, out))[:, None]
        return out

    def _rate(self, x: np.ndarray, f: np.ndarray) -> np.ndarray | None:
        """f's decay rate r = −V̇/V (M,) [1/s] at scaled x (M, n) where the LPV-DS is f (M, n), when the
        speed factor is gated on it; None otherwise."""
        if self.speed is None or self.speed.rate is None:
            return None
        return decay_rate(self.V_scaled(x), np.sum(self.dV_scaled(x) * f, axis=1))

    def decay_rate_scaled(self, x: np.ndarray) -> np.ndarray:
        """r = −V̇/V (M,) [1/s] of the LPV-DS f (σ ≡ 1) at scaled states x (M, n): how fast f alone
        brings V down there (:func:`lpvds.speed.decay_rate`)."""
        return decay_rate(self.V_scaled(x), np.sum(self.dV_scaled(x) * self.f_lpv_scaled(x), axis=1))

    def f_lpv_scaled(self, x: np.ndarray) -> np.ndarray:
        """The LPV-DS f alone (σ ≡ 1) for scaled states x (M, n), shape (M, n)."""
        if len(x) <= 64:
            return self._padded(x)
        out = np.empty_like(x)
        gammas: dict[int, np.ndarray] = {}
        for i, (sub, part, same) in enumerate(zip(self.layout.subsystems, self.parts, self._same_gamma)):
            xo, w = x[:, sub.owns], x[:, sub.reads]
            g = gammas[same] if same is not None else part.mixture.gamma(gate_input(part.mixture, xo, w))
            gammas[i] = g
            out[:, sub.owns] = part.f_gamma(xo, w, g)
        return out

    @cached_property
    def _same_gamma(self) -> list[int | None]:
        """For each subsystem, an earlier one whose γ is the same function of the state, or None.

        Under gating "inputs" every subsystem of a per-joint layout gates on the full state (in
        another order) with one shared fit: its mixture, put in the state's order, has the same
        weights and means (exactly: a permutation) and the same precisions (to round-off: each is
        refactored after its permutation). γ is then evaluated once, not once per subsystem."""
        seen: list[tuple] = []
        out: list[int | None] = []
        for i, (sub, part) in enumerate(zip(self.layout.subsystems, self.parts)):
            mx = part.mixture
            coords = np.array((sub.owns + sub.reads)[:mx.means.shape[1]])
            order = np.argsort(coords)
            U = mx.precisions_cholesky
            lam = np.einsum("kij,klj->kil", U, U)[:, order][:, :, order]
            key = (tuple(coords[order]), mx.weights, mx.means[:, order], lam)
            out.append(next((j for j, k in seen if k[0] == key[0] and np.array_equal(k[1], key[1])
                             and np.array_equal(k[2], key[2])
                             and np.allclose(k[3], key[3], rtol=1e-13, atol=1e-13 * np.abs(key[3]).max())), None))
            if out[-1] is None:
                seen.append((i, key))
        return out

    def speed_factor(self, q: np.ndarray) -> np.ndarray:
        """σ(q) ≥ 1 (dimensionless) for q (M, n) in data units, shape (M,); ones without a speed factor."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if self.speed is None:
            return np.ones(len(q))
        x = self.scaling.to_scaled(q)
        return self.speed(self.V_scaled(x), x, self._rate(x, self.f_lpv_scaled(x)))

    def f(self, q: np.ndarray) -> np.ndarray:
        """q̇ = f(q) in data units/s, for q of shape (n,) or (M, n)."""
        q = np.asarray(q, dtype=float)
        x = self.scaling.to_scaled(np.atleast_2d(q))
        v = self.scaling.velocity_from_scaled(self.f_scaled(x))
        return v[0] if q.ndim == 1 else v

    def V_scaled(self, x: np.ndarray) -> np.ndarray:
        """V = Σ μ_i x_iᵀ P_i x_i (dimensionless), shape (M,), for scaled states x (M, n)."""
        out = np.zeros(len(x))
        for sub, part, m in zip(self.layout.subsystems, self.parts, self.mu):
            xi = x[:, sub.owns]
            out += m * np.einsum("mi,ij,mj->m", xi, part.P, xi)
        return out

    def V(self, q: np.ndarray) -> np.ndarray:
        """V(q) = Σ μ_i x_iᵀ P_i x_i (dimensionless), shape (M,) for q (M, n), a scalar for q (n,) (data units)."""
        q = np.asarray(q, dtype=float)
        v = self.V_scaled(self.scaling.to_scaled(np.atleast_2d(q)))
        return v[0] if q.ndim == 1 else v

    def dV_scaled(self, x: np.ndarray) -> np.ndarray:
        """∇V (M, n) with respect to the scaled state x (M, n)."""
        g = np.zeros_like(x)
        for sub, part, m in zip(self.layout.subsystems, self.parts, self.mu):
            g[:, sub.owns] = 2 * m * x[:, sub.owns] @ part.P
        return g

    def dV(self, q: np.ndarray) -> np.ndarray:
        """∇V(q) [1/data unit], same shape as q."""
        q = np.asarray(q, dtype=float)
        g = self.scaling.gradient_from_scaled(self.dV_scaled(self.scaling.to_scaled(np.atleast_2d(q))))
        return g[0] if q.ndim == 1 else g

    def predict(self, q: np.ndarray) -> np.ndarray:
        """q̇ = f(q) [data unit/s] for q (n,) or (M, n) in data units (:meth:`f`; scikit-learn's name)."""
        return self.f(q)

    # -- file --------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike, signer=None) -> Path:
        """Write atomically (temporary file in the same folder, then rename); with ``signer`` (a
        :class:`lpvds.signing.Signer`) signed: ``lpvds check --trust CA`` then refuses any edit."""
        arrays = self.to_arrays()
        if signer is not None:
            arrays.update(signer.sign(arrays))
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(path) as fh:   # a file object: np.savez adds no ".npz"
            np.savez(fh, **arrays)
        return path

    def to_arrays(self) -> dict:
        """The model file's fields (module docstring), unsigned: name → array."""
        arrays = {"target": self.scaling.target, "scale": self.scaling.scale, "mu": np.asarray(self.mu, float)}
        if self.scaling.basis is not None:
            arrays["basis"] = self.scaling.basis
        for i, (sub, part) in enumerate(zip(self.layout.subsystems, self.parts)):
            arrays.update({f"s{i}.owns": np.array(sub.owns, dtype=np.int64), f"s{i}.reads": np.array(sub.reads, dtype=np.int64),
                           f"s{i}.weights": part.mixture.weights, f"s{i}.means": part.mixture.means,
                           f"s{i}.precisions_cholesky": part.mixture.precisions_cholesky,
                           f"s{i}.A": part.A, f"s{i}.B": part.B, f"s{i}.P": part.P, f"s{i}.D": part.D})
        if self.speed is not None:
            arrays.update(self.speed.to_arrays())
        meta = {"format": FORMAT, "version": VERSION, "xi": self.xi, "names": list(self.names),
                "layout": self.layout.name, "n_subsystems": len(self.parts),
                "certificate": self.certificate, "provenance": self.provenance}
        if self.exact is not None:
            meta["exact"] = self.exact
        if self.demos is not None:
            demo_arrays, meta["demos"] = self.demos.to_arrays()
            arrays.update(demo_arrays)
        arrays["meta"] = np.array(json.dumps(meta, default=_json_default))
        return arrays

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Model":
        """Read a model file (see the module docstring); every shape and value checked (ModelFileError)."""
        path = Path(path)
        if not path.is_file():
            raise ModelFileError(f"{path}: no such model file")
        try:
            z = np.load(path, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("a plain .npy array, not an .npz archive")
            with z:
                a = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            raise ModelFileError(f"{path}: not an lpvds model file ({e})") from None
        try:
            meta = json.loads(str(a["meta"]))
            if not isinstance(meta, dict):
                raise ModelFileError(f"{path}: metadata is not a JSON object")
            if meta.get("format") != FORMAT:
                raise ModelFileError(f"{path}: not an lpvds model file (format {meta.get('format')!r})")
            if meta.get("version") != VERSION:
                raise ModelFileError(f"{path}: model file version {meta.get('version')} (this lpvds reads {VERSION})")
            n = len(a["target"])
            N = int(meta["n_subsystems"])
            for k, size in (("scale", n), ("mu", N)):
                if a[k].shape != (size,):
                    raise ModelFileError(f"{path}: field {k} has shape {a[k].shape}, expected ({size},)")
            subs, parts = [], []
            for i in range(N):
                g = lambda k: a[f"s{i}.{k}"]
                subs.append(Subsystem(tuple(int(c) for c in g("owns")), tuple(int(c) for c in g("reads"))))
                parts.append(SubsystemModel(Mixture(g("weights"), g("means"), g("precisions_cholesky")),
                                            g("A"), g("B"), g("P"), g("D")))
                K, ni, pi = len(g("weights")), subs[-1].n, subs[-1].p
                d = g("means").shape[1] if g("means").ndim == 2 and g("means").shape[1] in (ni, ni + pi) else ni
                shapes = {"A": (K, ni, ni), "B": (K, ni, pi), "P": (ni, ni), "D": (ni + pi, ni + pi),
                          "weights": (K,), "means": (K, d), "precisions_cholesky": (K, d, d)}
                for k, shape in shapes.items():
                    if g(k).shape != shape:
                        want = (f"{(K, ni)} (gating own) or {(K, ni + pi)} (gating inputs)" if k == "means" and pi
                                else str(shape))
                        raise ModelFileError(f"{path}: subsystem {i} field {k} has shape {g(k).shape}, expected {want}")
            layout = Layout(n, tuple(subs), meta.get("layout", "custom"))
            _check_finite(path, a, meta)
            basis = a.get("basis")
            if basis is not None and (problem := basis_problem(basis, n)):
                raise ModelFileError(f"{path}: field basis {problem}")
            # optional: files without a speed factor (older ones) run with σ ≡ 1
            speed = SpeedFactor.from_arrays(a) if ("speed.pace" in a or "speed.range" in a) else None
            demos = DemoRecord.from_arrays(a, meta.get("demos") or {}, n) if "demos.lengths" in a else None
        except ModelFileError:
            raise
        except KeyError as e:
            raise ModelFileError(f"{path}: model file lacks {e}") from None
        except (ValueError, TypeError) as e:
            raise ModelFileError(f"{path}: inconsistent model file ({e})") from None
        return cls(Scaling(a["target"], a["scale"], basis), layout, parts, a["mu"], float(meta["xi"]),
                   tuple(meta.get("names", ())), meta.get("certificate", {}), meta.get("provenance", {}), speed,
                   _exact_record(path, meta.get("exact")), demos)


def _exact_record(path, rec):
    """The optional ``exact`` metadata (files written before it existed have none: None)."""
    if rec is None:
        return None
    if not (isinstance(rec, dict) and isinstance(rec.get("proved"), bool)):
        raise ModelFileError(f"{path}: metadata exact must be an object with a boolean 'proved', got {rec!r:.80}")
    return rec


class NonFiniteModelError(ModelFileError):
    """A model file with NaN or inf in a field (or a non-positive scale or mixture weight)."""


def _check_finite(path, a: dict, meta: dict) -> None:
    """Every numeric array of the file finite, scales and mixture weights positive, ξ finite."""
    for k, v in a.items():
        if k != "meta" and v.dtype.kind in "fc" and not np.isfinite(v).all():
            raise NonFiniteModelError(f"{path}: field {k} has {int((~np.isfinite(v)).sum())} NaN or inf values")
    for k in ["scale"] + [k for k in a if k.endswith(".weights")]:
        if not (a[k] > 0).all():
            raise NonFiniteModelError(f"{path}: field {k} has non-positive values")
    if not np.isfinite(float(meta["xi"])):
        raise NonFiniteModelError(f"{path}: metadata xi is {meta['xi']!r}")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
