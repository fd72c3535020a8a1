"""Every subsystem's f_i at once, on arrays padded to the largest subsystem: the fast path for a
few states at a time (a control loop asks for one state every millisecond).

Evaluating subsystem by subsystem costs a dozen small numpy calls per subsystem; padding every
subsystem to K_max components, n_max owned and m_max = max(n_i + p_i) inputs makes it a dozen
calls in all. Padded components have log-weight −inf (γ = 0); padded coordinates read a zero slot.
For many states at once (10⁵ in the check) the padded arrays would be large: use ``Model.f_scaled``.
"""

from __future__ import annotations

import numpy as np


class PaddedField:
    """f for scaled states: ``PaddedField(layout, parts)(x)`` with x (M, n) gives ẋ (M, n)."""

    def __init__(self, layout, parts):
        n = layout.n
        N = len(parts)
        K = max(p.A.shape[0] for p in parts)
        n_max = max(s.n for s in layout.subsystems)
        m_max = max(s.n + s.p for s in layout.subsystems)
        self.n = n
        self.own = np.full((N, n_max), n)           # index n: a zero slot (inputs) / a dump slot (outputs)
        self.inputs = np.full((N, m_max), n)        # (x_i, w_i), the row order of SubsystemModel._W
        self.means = np.zeros((N, K, n_max))
        self.U = np.zeros((N, K, n_max, n_max))
        self.log_c = np.full((N, K), -np.inf)
        self.W = np.zeros((N, m_max, K, n_max))
        for i, (s, part) in enumerate(zip(layout.subsystems, parts)):
            k, ni, pi = part.A.shape[0], s.n, s.p
            mix = part.mixture
            self.own[i, :ni] = s.owns
            self.inputs[i, :ni + pi] = s.owns + s.reads
            self.means[i, :k, :ni] = mix.means
            self.U[i, :k, :ni, :ni] = mix.precisions_cholesky
            self.log_c[i, :k] = (np.log(mix.weights)
                                 + np.log(np.abs(np.diagonal(mix.precisions_cholesky, axis1=1, axis2=2))).sum(axis=1))
            self.W[i, :ni, :k, :ni] = part.A.transpose(2, 0, 1)      # W[x_j, k, out] = A_k[out, j]
            self.W[i, ni:ni + pi, :k, :ni] = part.B.transpose(2, 0, 1)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, dtype=float))
        xe = np.concatenate([x, np.zeros((len(x), 1))], axis=1)                  # (M, n + 1)
        d = xe[:, self.own][:, :, None, :] - self.means                         # (M, N, K, n_max)
        y = np.einsum("mikj,ikjl->mikl", d, self.U)
        log_p = self.log_c - 0.5 * np.einsum("mikl,mikl->mik", y, y)           # (M, N, K)
        gamma = np.exp(log_p - log_p.max(axis=2, keepdims=True))
        gamma /= gamma.sum(axis=2, keepdims=True)
        z = np.einsum("mia,iakj->mikj", xe[:, self.inputs], self.W)             # A_k x_i + B_k w_i
        f = np.einsum("mik,mikj->mij", gamma, z)                                # (M, N, n_max)
        out = np.zeros((len(x), self.n + 1))
        out[:, self.own.ravel()] = f.reshape(len(x), -1)   # padded outputs land in the dump slot n
        return out[:, :self.n]
