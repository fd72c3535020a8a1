"""Gaussian mixture activations γ_k(x), fitted with scikit-learn and evaluated in log space."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp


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

    def log_gamma(self, x: np.ndarray) -> np.ndarray:
        """log γ_k(x), shape (M, K), for x of shape (M, d); rows sum to one after exp."""
        x = np.asarray(x, dtype=float)
        U = self.precisions_cholesky
        # (M, K, d): (x - μ_k) U_k
        y = np.einsum("md,kde->mke", x, U) - np.einsum("kd,kde->ke", self.means, U)[None]
        log_det = np.log(np.abs(np.diagonal(U, axis1=1, axis2=2))).sum(axis=1)
        log_p = np.log(self.weights) + log_det - 0.5 * np.einsum("mke,mke->mk", y, y)
        return log_p - logsumexp(log_p, axis=1, keepdims=True)

    def gamma(self, x: np.ndarray) -> np.ndarray:
        """γ_k(x), shape (M, K); finite and summing to one even far from the data."""
        return np.exp(self.log_gamma(x))


def fit_mixture(x: np.ndarray, n_components: int | str = "auto", *, k_range: tuple[int, int] = (2, 7),
                reg_covar: float = 1e-4, seed: int = 0, max_points: int = 1500) -> Mixture:
    """Fit γ on scaled data x of shape (M, d).

    n_components: an int, or "auto" for the lowest BIC over k_range (inclusive), judged on at
    most ``max_points`` evenly spaced samples (the chosen K is then refitted on all of x).
    """
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    x = np.asarray(x, dtype=float)

    def gmm(k, data):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            return GaussianMixture(k, covariance_type="full", reg_covar=reg_covar, random_state=seed,
                                   init_params="k-means++", max_iter=200).fit(data)

    if n_components == "auto":
        sub = x[:: max(1, len(x) // max_points)]
        ks = [k for k in range(k_range[0], k_range[1] + 1) if k <= len(sub)]
        k = min(ks, key=lambda k: gmm(k, sub).bic(sub))
    else:
        k = int(n_components)
        if not 1 <= k <= len(x):
            raise ValueError(f"n_components must be between 1 and the number of samples ({len(x)}), got {k}")
    g = gmm(k, x)
    return Mixture(g.weights_.copy(), g.means_.copy(), g.precisions_cholesky_.copy())
