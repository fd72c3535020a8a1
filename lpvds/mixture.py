"""Gaussian mixture activations γ_k(x), fitted with scikit-learn and evaluated in log space."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Mixture:
    """K Gaussian components on d coordinates.

    weights: (K,), means: (K, d), precisions_cholesky: (K, d, d) with precision = U Uᵀ
    (scikit-learn's convention, full covariance).
    """

    weights: np.ndarray
    means: np.ndarray
    precisions_cholesky: np.ndarray

    @property
    def n_components(self) -> int:
        return len(self.weights)

    def _log_p(self, x: np.ndarray) -> np.ndarray:
        """log(π_k N(x | μ_k, Σ_k)) up to a constant, shifted so that each sample's max is 0.

        Shape (K, M): components along the short first axis keep every reduction over k a
        pass over long contiguous rows (3× faster than reducing the last axis of (M, K))."""
        x = np.asarray(x, dtype=float)
        U = self.precisions_cholesky
        const = np.log(self.weights) + np.log(np.abs(np.diagonal(U, axis1=1, axis2=2))).sum(axis=1)
        log_p = np.empty((len(self.weights), len(x)))
        for k in range(len(self.weights)):
            y = (x - self.means[k]) @ U[k]
            log_p[k] = const[k] - 0.5 * np.einsum("md,md->m", y, y)
        log_p -= log_p.max(axis=0)
        return log_p

    def log_gamma(self, x: np.ndarray) -> np.ndarray:
        """log γ_k(x), shape (M, K), by log-sum-exp."""
        log_p = self._log_p(x)
        return (log_p - np.log(np.exp(log_p).sum(axis=0))).T

    def gamma(self, x: np.ndarray) -> np.ndarray:
        """γ_k(x), shape (M, K) (a transposed view); finite and summing to one even far from the data."""
        p = np.exp(self._log_p(x))
        p /= p.sum(axis=0)
        return p.T


def fit_mixture(x: np.ndarray, n_components: int | str = "auto", *, k_range: tuple[int, int] = (2, 6),
                reg_covar: float = 1e-4, seed: int = 0, max_points: int = 600, tol: float = 1e-2) -> Mixture:
    """Fit γ on scaled data x of shape (M, d), on at most ``max_points`` evenly spaced samples.

    n_components: an int, or "auto" for the lowest BIC over k_range (inclusive). tol: EM stops
    when the mean log-likelihood gains less (1e-2 is ample for gating and halves the EM time).
    """
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    x = np.asarray(x, dtype=float)

    def gmm(k, data):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            return GaussianMixture(k, covariance_type="full", reg_covar=reg_covar, random_state=seed,
                                   init_params="k-means++", max_iter=200, tol=tol).fit(data)

    sub = x[:: max(1, len(x) // max_points)]
    if n_components == "auto":
        fits = [gmm(k, sub) for k in range(k_range[0], k_range[1] + 1) if k <= len(sub)]
        g = min(fits, key=lambda g: g.bic(sub))
    else:
        k = int(n_components)
        if not 1 <= k <= len(sub):
            raise ValueError(f"n_components must be between 1 and the number of samples ({len(sub)}), got {k}")
        g = gmm(k, sub)
    return Mixture(g.weights_.copy(), g.means_.copy(), g.precisions_cholesky_.copy())
