"""Gaussian mixture activations γ_k(x), fitted with scikit-learn and evaluated in log space."""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Mixture:
    """K Gaussian components on d coordinates.

    weights: (K,), means: (K, d), precisions_cholesky: (K, d, d) with precision = U Uᵀ
    (scikit-learn's convention, full covariance); on scaled coordinates (dimensionless).
    """

    weights: np.ndarray
    means: np.ndarray
    precisions_cholesky: np.ndarray

    @property
    def n_components(self) -> int:
        """K, the number of components."""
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
        """log γ_k(x), shape (M, K), for x (M, d), by log-sum-exp."""
        log_p = self._log_p(x)
        return (log_p - np.log(np.exp(log_p).sum(axis=0))).T

    def gamma(self, x: np.ndarray) -> np.ndarray:
        """γ_k(x), shape (M, K) (a transposed view), for x (M, d); finite and summing to one even far from the data."""
        p = np.exp(self._log_p(x))
        p /= p.sum(axis=0)
        return p.T


def gate_input(mixture: Mixture, x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The coordinates γ_k reads, for x (M, n) and w (M, p): x when the mixture is on n
    coordinates (gating "own"), [x, w] (M, n + p) when it is on n + p (gating "inputs").

    Why gating on the inputs keeps the certificate: with V_i = x_iᵀ P x_i and every L_k ≺ 0,
    V̇_i = 2 x_iᵀ P f_i = Σ_k γ_k 2 x_iᵀ P (A_k x_i + B_k w_i), so (Σ_k γ_k = 1)
    V̇_i + ξ V_i − [w; x]ᵀ D [w; x] = Σ_k γ_k [w; x]ᵀ L_k [w; x] (L_k: the quadratic form of
    component k alone, Theorem 2) ≤ 0 for any weights γ_k ≥ 0 that sum to one, whatever
    they are functions of. The proof never differentiates γ, so γ(x_i, w_i) is as good as γ(x_i);
    the composition (Σ_i μ_i [w; x]ᵀ D_i [w; x] ≤ 0 by the μ-LMI) then gives V̇ ≤ −ξ V as before."""
    d = mixture.means.shape[1]
    if d == x.shape[1]:
        return x
    if d != x.shape[1] + w.shape[1]:
        raise ValueError(f"a mixture on {d} coordinates gates neither x ({x.shape[1]}) nor [x, w] ({x.shape[1] + w.shape[1]})")
    return np.hstack([x, w])


def fit_mixture(x: np.ndarray, n_components: int | str = "auto", *, k_range: tuple[int, int] = (2, 6),
                reg_covar: float = 1e-4, seed: int = 0, max_points: int = 600, tol: float = 1e-2,
                x_dot: np.ndarray | None = None, patience: int | None = None) -> Mixture:
    """Fit γ on scaled data x of shape (M, d), on at most ``max_points`` evenly spaced samples.

    n_components: an int, or "auto" for the lowest BIC over k_range (inclusive). tol: EM stops
    when the mean log-likelihood gains less (1e-2 is ample for gating and halves the EM time).
    x_dot (M, e), optional: direction-aware components. The mixture is fitted on [x, ẋ/‖ẋ‖]
    (the unit direction of motion appended to the position, so that two stretches of one path
    that pass close by in opposite directions, or turn, fall into different components) and γ is
    its marginal on x: every component keeps its weight, its mean's and its covariance's x-block.
    patience: with "auto", stop the scan up k_range once the BIC has not improved on its best for
    that many K in a row (None, the default: the whole range; on LASA's S, N and Z shapes the
    direction-aware BIC has local minima at K = 5 to 7 and its best at 13 to 15).
    """
    x = np.asarray(x, dtype=float)
    if x_dot is not None:
        v = np.asarray(x_dot, dtype=float).reshape(len(x), -1)
        speed = np.linalg.norm(v, axis=1, keepdims=True)
        u = np.divide(v, speed, out=np.zeros_like(v), where=speed > 1e-9 * max(float(speed.max()), 1e-300))
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1):   # K up to 15 small fits: BLAS threads only contend on a busy machine
            joint = fit_mixture(np.hstack([x, u]), n_components, k_range=k_range, reg_covar=reg_covar, seed=seed,
                                max_points=max_points, tol=tol, patience=patience)
        d = x.shape[1]
        Lam = np.einsum("kij,klj->kil", joint.precisions_cholesky, joint.precisions_cholesky)
        cov = np.linalg.inv(Lam)[:, :d, :d]
        # U with U Uᵀ = Σ_xx⁻¹, upper triangular (scikit-learn's convention): the reversed Cholesky factor
        L = np.linalg.cholesky(np.linalg.inv(cov)[:, ::-1, ::-1])
        return Mixture(joint.weights.copy(), joint.means[:, :d].copy(), L[:, ::-1, ::-1].copy())
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    def gmm(k, data):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            return GaussianMixture(k, covariance_type="full", reg_covar=reg_covar, random_state=seed,
                                   init_params="k-means++", max_iter=200, tol=tol).fit(data)

    sub = x[:: max(1, len(x) // max_points)]
    if n_components == "auto":
        g, best, worse = None, np.inf, 0
        for k in range(k_range[0], min(k_range[1], len(sub)) + 1):
            trial = gmm(k, sub)
            bic = trial.bic(sub)
            if bic < best:
                g, best, worse = trial, bic, 0
            else:
                worse += 1
                if patience is not None and worse >= patience:
                    break
        if g is None:
            raise ValueError(f"no K of {k_range} fits {len(sub)} samples")
    else:
        k = int(n_components)
        if not 1 <= k <= len(sub):
            raise ValueError(f"n_components must be between 1 and the number of samples ({len(sub)}), got {k}")
        g = gmm(k, sub)
    return Mixture(g.weights_.copy(), g.means_.copy(), g.precisions_cholesky_.copy())


def permuted(mixture: Mixture, order) -> Mixture:
    """The same γ on permuted coordinates: component densities of x[order] for a mixture on x.

    means (K, d) → means[:, order]; precision Λ → Λ[order][:, order], refactored as U Uᵀ with U
    upper triangular (the convention ``_log_p`` relies on for log det U = Σ log |U_jj|)."""
    order = np.asarray(order, dtype=int)
    L = np.linalg.cholesky(np.einsum("kij,klj->kil", mixture.precisions_cholesky, mixture.precisions_cholesky)
                           [:, order[::-1]][:, :, order[::-1]])
    U = L[:, ::-1, ::-1].copy()                     # J L J: upper triangular, (JLJ)(JLJ)ᵀ = Λ[order][:, order]
    return Mixture(mixture.weights.copy(), mixture.means[:, order].copy(), U)


def canonical_order(x: np.ndarray) -> np.ndarray:
    """A column order of x (M, d) that depends only on the columns' values, not on their order:
    any permutation of the same columns gives the same x[:, canonical_order(x)] (byte for byte)."""
    x = np.ascontiguousarray(np.asarray(x, dtype=float).T)
    return np.array(sorted(range(len(x)), key=lambda j: x[j].tobytes()), dtype=int)


def fit_mixture_canonical(x: np.ndarray, n_components: int | str = "auto", *, seed: int = 0,
                          cache: dict | None = None, k_range: tuple[int, int] = (2, 6)) -> Mixture:
    """``fit_mixture`` on x (M, d) with its columns in :func:`canonical_order`, returned for the
    columns as given. Two inputs that hold the same columns in another order (every subsystem of a
    per-joint layout gated on its inputs sees the full state) get the same γ up to round-off, and a
    ``cache`` (a dict, kept by the caller) fits it once for all of them."""
    order = canonical_order(x)
    xc = np.ascontiguousarray(np.asarray(x, dtype=float)[:, order])
    key = (xc.shape, hashlib.sha256(xc.tobytes()).hexdigest(), str(n_components), int(seed), tuple(k_range))
    mix = None if cache is None else cache.get(key)
    if mix is None:
        mix = fit_mixture(xc, n_components, seed=seed, k_range=k_range)
        if cache is not None:
            cache[key] = mix
    return permuted(mix, np.argsort(order))
