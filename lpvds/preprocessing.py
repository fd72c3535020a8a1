"""From demonstrations to the scaled training set: target at the origin, unit spread per coordinate."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Scaling:
    """x = (q − target) / scale, and ẋ = q̇ / scale (time keeps its unit, seconds).

    target: (n,) in data units; scale: (n,) data units per scaled unit.
    """

    target: np.ndarray
    scale: np.ndarray

    def to_scaled(self, q: np.ndarray) -> np.ndarray:
        """x (dimensionless), same shape as q: (n,) or (M, n) in data units."""
        return (np.asarray(q, dtype=float) - self.target) / self.scale

    def from_scaled(self, x: np.ndarray) -> np.ndarray:
        """q in data units, same shape as the scaled x: (n,) or (M, n)."""
        return np.asarray(x, dtype=float) * self.scale + self.target


@dataclass(frozen=True)
class TrainingSet:
    """Scaled samples: x, x_dot of shape (M, n); demo (M,) gives each sample's demo index."""

    x: np.ndarray
    x_dot: np.ndarray
    demo: np.ndarray
    scaling: Scaling


#: training samples kept by default (every s-th sample of each demo)
MAX_POINTS = 4000


def training_set(demos, *, max_points: int = MAX_POINTS) -> TrainingSet:
    """Shift and scale ``demos`` (a :class:`lpvds.data.Demos`), keeping at most ``max_points``
    samples by taking every s-th sample of each demo (the final sample of each demo is kept)."""
    total = demos.n_samples
    stride = max(1, int(np.ceil(total / max_points)))
    xs, vs, ids = [], [], []
    for d, (x, v) in enumerate(zip(demos.x, demos.x_dot)):
        keep = np.unique(np.r_[np.arange(0, len(x), stride), len(x) - 1])
        xs.append(x[keep]); vs.append(v[keep]); ids.append(np.full(len(keep), d))
    q, q_dot = np.concatenate(xs), np.concatenate(vs)
    target = np.asarray(demos.target, dtype=float)
    scale = np.sqrt(np.mean((q - target) ** 2, axis=0))  # spread about the target
    scaling = Scaling(target, scale)
    return TrainingSet(scaling.to_scaled(q), q_dot / scale, np.concatenate(ids), scaling)
