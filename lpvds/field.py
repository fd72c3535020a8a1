"""Every subsystem's f_i at once, on arrays padded to the largest subsystem: the fast path for a
few states at a time (a control loop asks for one state every millisecond).

Evaluating subsystem by subsystem costs a dozen small numpy calls per subsystem; padding every
subsystem to K_max components, n_max owned and m_max = max(n_i + p_i) inputs makes it a dozen
calls in all. Padded components have log-weight −inf (γ = 0); padded coordinates read a zero slot.
γ_k reads each subsystem's gating coordinates (x_i, or (x_i, w_i) under gating "inputs"), padded to
g_max the same way: a padded coordinate reads the zero slot at mean 0, so it adds nothing.
Subsystems whose γ is the same function of the state (``same``: per-joint under gating "inputs",
see ``Model._same_gamma``) share one evaluation of it.
For many states at once (10⁵ in the check) the padded arrays would be large: use ``Model.f_scaled``.

With a speed factor (:mod:`lpvds.speed`) the field is s(x) f(x), s a function of V(x) and of x (its gate: the
state, or f's decay rate −V̇/V); V = Σ μ_i x_iᵀ P_i x_i and V̇ = Σ 2 x_iᵀ μ_i P_i f_i come from the same gathered x_i
and f_i (padded coordinates read the zero slot, so they add nothing).
"""

from __future__ import annotations

import numpy as np

from lpvds.speed import decay_rate


class PaddedField:
    """f for scaled states: ``PaddedField(layout, parts)(x)`` with x (M, n) gives ẋ (M, n)."""

    def __init__(self, layout, parts, mu=None, same=None):
        n = layout.n
        N = len(parts)
        K = max(p.A.shape[0] for p in parts)
        n_max = max(s.n for s in layout.subsystems)
        m_max = max(s.n + s.p for s in layout.subsystems)
        self.n = n
        self.own = np.full((N, n_max), n)           # index n: a zero slot (inputs) / a dump slot (outputs)
        self.inputs = np.full((N, m_max), n)        # (x_i, w_i), the row order of SubsystemModel._W
        same = [None] * N if same is None else list(same)
        reps = [i for i in range(N) if same[i] is None]            # the subsystems that evaluate γ
        row = {i: r for r, i in enumerate(reps)}
        self.rep = None if len(reps) == N else np.array([row[i if same[i] is None else same[i]] for i in range(N)])
        Nr = len(reps)
        g_max = max(p.mixture.means.shape[1] for p in parts)
        self.gate = np.full((Nr, g_max), n)         # the coordinates γ reads: x_i, or (x_i, w_i)
        self.means = np.zeros((Nr, K, g_max))
        self.U = np.zeros((Nr, K, g_max, g_max))
        self.log_c = np.full((Nr, K), -np.inf)
        self.W = np.zeros((N, m_max, K, n_max))
        self.P = np.zeros((N, n_max, n_max))        # μ_i P_i, for V (only with a speed factor)
        for i, (s, part) in enumerate(zip(layout.subsystems, parts)):
            k, ni, pi = part.A.shape[0], s.n, s.p
            mix = part.mixture
            self.own[i, :ni] = s.owns
            self.inputs[i, :ni + pi] = s.owns + s.reads
            if i in row:
                r, gi = row[i], mix.means.shape[1]     # gi: ni, or ni + pi (gating "inputs")
                self.gate[r, :gi] = (s.owns + s.reads)[:gi]
                self.means[r, :k, :gi] = mix.means
                self.U[r, :k, :gi, :gi] = mix.precisions_cholesky
                self.log_c[r, :k] = (np.log(mix.weights)
                                     + np.log(np.abs(np.diagonal(mix.precisions_cholesky, axis1=1, axis2=2))).sum(axis=1))
            self.W[i, :ni, :k, :ni] = part.A.transpose(2, 0, 1)      # W[x_j, k, out] = A_k[out, j]
            self.W[i, ni:ni + pi, :k, :ni] = part.B.transpose(2, 0, 1)
            self.P[i, :ni, :ni] = (1.0 if mu is None else float(mu[i])) * part.P

    def __call__(self, x: np.ndarray, speed=None) -> np.ndarray:
        """ẋ (M, n) for scaled x (M, n); speed: a :class:`lpvds.speed.SpeedFactor` (s(V, x) f) or None (f)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        xe = np.concatenate([x, np.zeros((len(x), 1))], axis=1)                  # (M, n + 1)
        xo = xe[:, self.own]                                                    # (M, N, n_max)
        d = xe[:, self.gate][:, :, None, :] - self.means                       # (M, N_r, K, g_max)
        y = np.einsum("mikj,ikjl->mikl", d, self.U)
        log_p = self.log_c - 0.5 * np.einsum("mikl,mikl->mik", y, y)           # (M, N_r, K)
        gamma = np.exp(log_p - log_p.max(axis=2, keepdims=True))
        gamma /= gamma.sum(axis=2, keepdims=True)
        if self.rep is not None:                                                # shared γ → (M, N, K)
            gamma = gamma[:, self.rep]
        z = np.einsum("mia,iakj->mikj", xe[:, self.inputs], self.W)             # A_k x_i + B_k w_i
        f = np.einsum("mik,mikj->mij", gamma, z)                                # (M, N, n_max)
        if speed is not None:
            V = np.einsum("mia,iab,mib->m", xo, self.P, xo)
            r = None if speed.rate is None else decay_rate(V, 2.0 * np.einsum("mia,iab,mib->m", xo, self.P, f))
            f *= speed(V, x, r)[:, None, None]
        out = np.zeros((len(x), self.n + 1))
        out[:, self.own.ravel()] = f.reshape(len(x), -1)   # padded outputs land in the dump slot n
        return out[:, :self.n]
