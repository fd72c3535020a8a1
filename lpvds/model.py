"""The learned model: f(q), V(q), ∇V(q), and its file format (npz + JSON metadata, no pickle).

In scaled coordinates x = (q − q*) / s (``Scaling``), subsystem i evaluates
f_i = Σ_k γ_k(x_i)(A_k x_i + B_k w_i) and V_i = x_iᵀ P_i x_i; V = Σ μ_i V_i. Velocities come
back in data units (q̇ = s ⊙ ẋ); V is dimensionless (scaled units).

File layout (version 1): arrays ``target``, ``scale``, ``mu`` and for each subsystem i the arrays
``s{i}.owns``, ``s{i}.reads``, ``s{i}.weights``, ``s{i}.means``, ``s{i}.precisions_cholesky``,
``s{i}.A`` (K, n_i, n_i), ``s{i}.B`` (K, n_i, p_i), ``s{i}.P`` (n_i, n_i), ``s{i}.D``
(p_i + n_i, p_i + n_i; ordered (w_i, x_i)); and ``meta``, a JSON string with ``format``,
``version``, ``xi``, ``names``, ``layout`` (name), ``certificate`` (margins) and ``provenance``.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from lpvds.errors import ModelFileError
from lpvds.field import PaddedField
from lpvds.layout import Layout, Subsystem
from lpvds.mixture import Mixture
from lpvds.preprocessing import Scaling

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
        """ẋ_i (M, n) for scaled x_i (M, n) and w_i (M, p)."""
        K, n = self.A.shape[:2]
        z = (np.hstack([x_own, w]) @ self._W).reshape(-1, K, n)
        return np.einsum("mk,mki->mi", self.mixture.gamma(x_own), z)


@dataclass
class Model:
    """A learned LPV-DS and its Lyapunov function; ``certificate`` holds the independent check."""

    scaling: Scaling
    layout: Layout
    parts: list[SubsystemModel]
    mu: np.ndarray
    xi: float
    names: tuple[str, ...] = ()
    certificate: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.layout.n

    @property
    def target(self) -> np.ndarray:
        return self.scaling.target

    @property
    def certified(self) -> bool:
        return bool(self.certificate.get("certified", False))

    # -- evaluation (vectorised over rows) ---------------------------------------------------
    @cached_property
    def _padded(self) -> PaddedField:
        return PaddedField(self.layout, self.parts)

    def f_scaled(self, x: np.ndarray) -> np.ndarray:
        """ẋ for scaled states x (M, n), shape (M, n)."""
        if len(x) <= 64:   # a few states (a control loop): all subsystems at once
            return self._padded(x)
        out = np.empty_like(x)
        for sub, part in zip(self.layout.subsystems, self.parts):
            out[:, sub.owns] = part.f_scaled(x[:, sub.owns], x[:, sub.reads])
        return out

    def f(self, q: np.ndarray) -> np.ndarray:
        """q̇ = f(q) in data units/s, for q of shape (n,) or (M, n)."""
        q = np.asarray(q, dtype=float)
        x = self.scaling.to_scaled(np.atleast_2d(q))
        v = self.f_scaled(x) * self.scaling.scale
        return v[0] if q.ndim == 1 else v

    def V_scaled(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros(len(x))
        for sub, part, m in zip(self.layout.subsystems, self.parts, self.mu):
            xi = x[:, sub.owns]
            out += m * np.einsum("mi,ij,mj->m", xi, part.P, xi)
        return out

    def V(self, q: np.ndarray) -> np.ndarray:
        """V(q) = Σ μ_i x_iᵀ P_i x_i (dimensionless), shape (M,) or scalar."""
        q = np.asarray(q, dtype=float)
        v = self.V_scaled(self.scaling.to_scaled(np.atleast_2d(q)))
        return v[0] if q.ndim == 1 else v

    def dV(self, q: np.ndarray) -> np.ndarray:
        """∇V(q) [1/data unit], same shape as q."""
        q = np.asarray(q, dtype=float)
        x = self.scaling.to_scaled(np.atleast_2d(q))
        g = np.zeros_like(x)
        for sub, part, m in zip(self.layout.subsystems, self.parts, self.mu):
            g[:, sub.owns] = 2 * m * x[:, sub.owns] @ part.P
        g /= self.scaling.scale
        return g[0] if q.ndim == 1 else g

    def predict(self, q: np.ndarray) -> np.ndarray:
        return self.f(q)

    # -- file --------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write atomically (temporary file in the same folder, then rename)."""
        path = Path(path)
        arrays = {"target": self.scaling.target, "scale": self.scaling.scale, "mu": np.asarray(self.mu, float)}
        for i, (sub, part) in enumerate(zip(self.layout.subsystems, self.parts)):
            arrays.update({f"s{i}.owns": np.array(sub.owns, dtype=np.int64), f"s{i}.reads": np.array(sub.reads, dtype=np.int64),
                           f"s{i}.weights": part.mixture.weights, f"s{i}.means": part.mixture.means,
                           f"s{i}.precisions_cholesky": part.mixture.precisions_cholesky,
                           f"s{i}.A": part.A, f"s{i}.B": part.B, f"s{i}.P": part.P, f"s{i}.D": part.D})
        meta = {"format": FORMAT, "version": VERSION, "xi": self.xi, "names": list(self.names),
                "layout": self.layout.name, "n_subsystems": len(self.parts),
                "certificate": self.certificate, "provenance": self.provenance}
        arrays["meta"] = np.array(json.dumps(meta, default=_json_default))
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **arrays)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Model":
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
                shapes = {"A": (K, ni, ni), "B": (K, ni, pi), "P": (ni, ni), "D": (ni + pi, ni + pi)}
                for k, shape in shapes.items():
                    if g(k).shape != shape:
                        raise ModelFileError(f"{path}: subsystem {i} field {k} has shape {g(k).shape}, expected {shape}")
            layout = Layout(n, tuple(subs), meta.get("layout", "custom"))
        except ModelFileError:
            raise
        except KeyError as e:
            raise ModelFileError(f"{path}: model file lacks {e}") from None
        except (ValueError, TypeError) as e:
            raise ModelFileError(f"{path}: inconsistent model file ({e})") from None
        return cls(Scaling(a["target"], a["scale"]), layout, parts, a["mu"], float(meta["xi"]),
                   tuple(meta.get("names", ())), meta.get("certificate", {}), meta.get("provenance", {}))


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
