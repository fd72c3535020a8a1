"""From demonstrations to the scaled training set: target at the origin, unit spread per coordinate."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lpvds import defaults


@dataclass(frozen=True)
class Scaling:
    """x = Uᵀ(q − target) / scale, and ẋ = Uᵀq̇ / scale (time keeps its unit, seconds).

    target: (n,) in data units; scale: (n,) data units per scaled unit; basis U: (n, n) orthonormal
    columns, the directions the scaled coordinates run along (None: the data's own coordinates, U = I;
    :mod:`lpvds.principal`'s directions for the "principal" layout). U is orthogonal, so distances and
    velocity errors in data units are those of x ⊙ scale.
    """

    target: np.ndarray
    scale: np.ndarray
    basis: np.ndarray | None = None

    def to_scaled(self, q: np.ndarray) -> np.ndarray:
        """x (dimensionless), same shape as q: (n,) or (M, n) in data units."""
        d = np.asarray(q, dtype=float) - self.target
        return (d if self.basis is None else d @ self.basis) / self.scale

    def from_scaled(self, x: np.ndarray) -> np.ndarray:
        """q in data units, same shape as the scaled x: (n,) or (M, n)."""
        return self.velocity_from_scaled(x) + self.target

    def velocity_to_scaled(self, q_dot: np.ndarray) -> np.ndarray:
        """ẋ [1/s], same shape as q̇: (n,) or (M, n) [data unit/s]."""
        v = np.asarray(q_dot, dtype=float)
        return (v if self.basis is None else v @ self.basis) / self.scale

    def velocity_from_scaled(self, x_dot: np.ndarray) -> np.ndarray:
        """q̇ [data unit/s], same shape as ẋ: (n,) or (M, n) [1/s]."""
        v = np.asarray(x_dot, dtype=float) * self.scale
        return v if self.basis is None else v @ self.basis.T

    def gradient_from_scaled(self, g: np.ndarray) -> np.ndarray:
        """∂V/∂q [1/data unit] from ∂V/∂x, same shape: (n,) or (M, n)."""
        g = np.asarray(g, dtype=float) / self.scale
        return g if self.basis is None else g @ self.basis.T

    def box_from_scaled(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The smallest box (lo, hi) in data units, each (n,), that holds the scaled box [lo, hi]."""
        c, h = self.from_scaled((lo + hi) / 2), (np.asarray(hi) - lo) / 2 * self.scale
        h = h if self.basis is None else np.abs(self.basis) @ h
        return c - h, c + h


#: how far UᵀU may be from I (largest entry) for a basis to count as orthonormal
ORTHONORMAL_TOL = 1e-10


def basis_problem(basis: np.ndarray, n: int) -> str | None:
    """What is wrong with ``basis`` as a Scaling's U for n coordinates (shape, finiteness, orthonormal
    columns: the certificate in scaled units carries over to data units only then), or None."""
    basis = np.asarray(basis)
    if basis.shape != (n, n):
        return f"has shape {basis.shape}, expected ({n}, {n})"
    if not np.all(np.isfinite(basis)):
        return "has non-finite values"
    err = float(np.abs(basis.T @ basis - np.eye(n)).max())
    if not err <= ORTHONORMAL_TOL:
        return f"is not orthonormal (|UᵀU − I| up to {err:.3g} > {ORTHONORMAL_TOL:g})"
    return None


@dataclass(frozen=True)
class TrainingSet:
    """Scaled samples: x, x_dot of shape (M, n); demo (M,) gives each sample's demo index."""

    x: np.ndarray
    x_dot: np.ndarray
    demo: np.ndarray
    scaling: Scaling


#: the least spread of a basis direction, relative to the largest: a direction the demos barely leave is
#: scaled as if it spread that much, so that its small motion is magnified at most 1/MODE_SPREAD_FLOOR
#: into the field's gains (G1 reach with 16 leading modes: 1e-6 fitted f to 0.0014, but f asked 1.8 rad/s
#: 0.06 rad from the target, and the reactive loop did not converge; 0.05: 0.0020, converged; README)
MODE_SPREAD_FLOOR = 0.05

#: training samples kept by default (every s-th sample of each demo)
MAX_POINTS = defaults.MAX_POINTS


def safe_scale(scale: np.ndarray, target: np.ndarray | None = None) -> np.ndarray:
    """``scale`` with every zero (or round-off) spread — a coordinate no demo moves, held at the target —
    replaced by the mean of the others (1 when none spreads), so that nothing divides by zero: such a
    coordinate is 0 in scaled units, its velocity 0. Round-off: at most 1e-12 × (1 + |target|) (or × the
    largest spread, without a target)."""
    scale = np.asarray(scale, dtype=float).copy()
    floor = 1e-12 * (1.0 + (np.abs(target) if target is not None else scale.max(initial=0.0)))
    still = ~(scale > floor)
    if still.any():
        scale[still] = float(np.mean(scale[~still])) if (~still).any() else 1.0
    return scale


def training_stride(n_samples: int, max_points: int = MAX_POINTS) -> int:
    """s: a training set keeps every s-th sample of each demo (and its last) of ``n_samples`` in all."""
    return max(1, int(np.ceil(n_samples / max_points)))


def training_set(demos, *, max_points: int = MAX_POINTS, basis: np.ndarray | None = None,
                 scaling: Scaling | None = None, stride: int | None = None) -> TrainingSet:
    """Shift, turn onto ``basis`` (:class:`Scaling`; None: none) and scale ``demos`` (a :class:`lpvds.data.Demos`);
    with a basis, each direction's spread is floored at MODE_SPREAD_FLOOR × the largest; a coordinate that never
    moves gets a safe scale (:func:`safe_scale`). Keeps at most ``max_points``
    samples by taking every s-th sample of each demo (the final sample of each demo is kept). ``scaling``: use
    this one (a model's, for an update) instead of the demos' own (``basis`` is then the scaling's); ``stride``:
    every stride-th sample instead (max_points unused)."""
    stride = training_stride(demos.n_samples, max_points) if stride is None else int(stride)
    xs, vs, ids = [], [], []
    for d, (x, v) in enumerate(zip(demos.x, demos.x_dot)):
        keep = np.unique(np.r_[np.arange(0, len(x), stride), len(x) - 1])
        xs.append(x[keep]); vs.append(v[keep]); ids.append(np.full(len(keep), d))
    q, q_dot = np.concatenate(xs), np.concatenate(vs)
    if scaling is not None:
        return TrainingSet(scaling.to_scaled(q), scaling.velocity_to_scaled(q_dot), np.concatenate(ids), scaling)
    target = np.asarray(demos.target, dtype=float)
    d = q - target if basis is None else (q - target) @ basis
    scale = np.sqrt(np.mean(d ** 2, axis=0))  # spread about the target
    scale = safe_scale(scale, target if basis is None else None)
    if basis is not None:   # directions the demos barely or never leave (validate checks only the data's own coordinates)
        scale = np.maximum(scale, MODE_SPREAD_FLOOR * scale.max())
    scaling = Scaling(target, scale, basis)
    return TrainingSet(scaling.to_scaled(q), scaling.velocity_to_scaled(q_dot), np.concatenate(ids), scaling)
