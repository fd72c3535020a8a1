"""Error measures for learned dynamics and reproduced trajectories (pure numpy).

Velocity errors compare demonstrated ẋ with the model's f(x) at the same states, arrays of shape
(T, n); path errors compare two trajectories of shape (T, n) in the data's unit.
"""

from __future__ import annotations

import numpy as np

TINY = 1e-12  # norms at or below this are treated as zero (no direction)


def _pair(a, b) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {a.shape} and {b.shape}")
    return a, b


def _path(a) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return a[:, None] if a.ndim == 1 else a


def mse(x_dot, f_x) -> float:
    """Mean squared error over samples and coordinates.

    x_dot, f_x : arrays of shape (T, n) [unit/s]. Returns [unit²/s²].
    """
    x_dot, f_x = _pair(x_dot, f_x)
    return float(np.mean((x_dot - f_x) ** 2))


def relative_error(x_dot, f_x) -> float:
    """Σ‖ẋ − f‖² / Σ‖ẋ‖² (dimensionless); inf when ẋ ≡ 0 ≠ f, 0 when both are zero.

    x_dot, f_x : arrays of shape (T, n) [unit/s].
    """
    x_dot, f_x = _pair(x_dot, f_x)
    num, den = float(np.sum((x_dot - f_x) ** 2)), float(np.sum(x_dot ** 2))
    return num / den if den > 0 else (np.inf if num > 0 else 0.0)


def cosine_error(x_dot, f_x) -> float:
    """Mean of 1 − cos∠(ẋ, f) over samples where both norms exceed TINY; in [0, 2].

    x_dot, f_x : arrays of shape (T, n). NaN when no sample has both vectors non-zero.
    """
    x_dot, f_x = _pair(x_dot, f_x)
    x_dot, f_x = x_dot.reshape(len(x_dot), -1), f_x.reshape(len(f_x), -1)
    na, nf = np.linalg.norm(x_dot, axis=1), np.linalg.norm(f_x, axis=1)
    keep = (na > TINY) & (nf > TINY)
    if not keep.any():
        return float("nan")
    cos = np.sum(x_dot[keep] * f_x[keep], axis=1) / (na[keep] * nf[keep])
    return float(np.mean(1.0 - np.clip(cos, -1.0, 1.0)))


def rmse(a, b) -> float:
    """sqrt of the mean squared Euclidean distance between time-aligned samples.

    a, b : arrays of shape (T, n) [unit]. Returns [unit].
    """
    a, b = _pair(_path(a), _path(b))
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def _subsample(a: np.ndarray, m: int) -> np.ndarray:
    """At most m rows of a, uniformly spaced, keeping the first and the last."""
    if len(a) <= m:
        return a
    return a[np.round(np.linspace(0, len(a) - 1, m)).astype(int)]


def dtw_distance(a, b, max_points: int = 250) -> float:
    """Dynamic time warping distance: mean Euclidean distance along the optimal alignment.

    Parameters
    ----------
    a : array of shape (T_a, n)
    b : array of shape (T_b, n)
        Paths [unit]; lengths may differ. Each is first subsampled uniformly to at most
        `max_points` samples (first and last kept).
    max_points : int

    Returns
    -------
    float
        Accumulated step cost of the optimal warping path divided by that path's number of
        steps [unit]. Among equal-cost paths the shortest is taken, which keeps it symmetric.
    """
    a, b = _subsample(_path(a), max_points), _subsample(_path(b), max_points)
    if len(a) == 0 or len(b) == 0 or a.shape[1] != b.shape[1]:
        raise ValueError(f"need two non-empty paths of one dimension, got {a.shape}, {b.shape}")
    na, nb = len(a), len(b)
    cost = np.sqrt(np.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=2))
    # Anti-diagonal s holds the cells (i, s - i), 1-based, stored at index i; inf where invalid.
    i = np.arange(na + 1)
    j = np.arange(na + nb + 1)[:, None] - i[None, :]
    valid = (i >= 1) & (j >= 1) & (j <= nb)
    skewed = np.where(valid, cost[np.clip(i - 1, 0, na - 1), np.clip(j - 1, 0, nb - 1)], np.inf)
    acc2, acc1 = np.full(na + 1, np.inf), np.full(na + 1, np.inf)  # diagonals s-2, s-1
    len2, len1 = np.zeros(na + 1), np.zeros(na + 1)  # number of cells on the chosen paths
    acc2[0] = 0.0  # cell (0, 0): the start
    for s in range(2, na + nb + 1):
        lo, hi = max(1, s - nb), min(na, s - 1) + 1
        diag, up, left = acc2[lo - 1:hi - 1], acc1[lo - 1:hi - 1], acc1[lo:hi]
        best = np.minimum(np.minimum(diag, up), left)
        steps = np.minimum(np.minimum(np.where(diag == best, len2[lo - 1:hi - 1], np.inf),
                                      np.where(up == best, len1[lo - 1:hi - 1], np.inf)),
                           np.where(left == best, len1[lo:hi], np.inf))
        acc, length = np.full(na + 1, np.inf), np.zeros(na + 1)
        acc[lo:hi], length[lo:hi] = skewed[s, lo:hi] + best, steps + 1
        acc2, acc1, len2, len1 = acc1, acc, len1, length
    return float(acc1[na] / len1[na])


def time_to_converge(t, x, target, tol: float = 1e-3) -> float:
    """First time after which ‖x − target‖ ≤ tol for the rest of the trajectory.

    Parameters
    ----------
    t : array of shape (T,)
        Time [s], increasing.
    x : array of shape (T, n)
        Trajectory [unit].
    target : array of shape (n,)
        [unit].
    tol : float
        Radius [unit].

    Returns
    -------
    float
        t of the first sample of the final stretch inside the ball [s]; np.inf if the last
        sample is outside.
    """
    t, x = np.asarray(t, dtype=float), _path(x)
    outside = np.linalg.norm(x - np.asarray(target, dtype=float), axis=1) > tol
    if len(t) == 0 or outside[-1]:
        return float(np.inf)
    last_out = np.flatnonzero(outside)
    return float(t[last_out[-1] + 1] if last_out.size else t[0])
