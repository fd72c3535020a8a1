"""Composition (Theorem 1 of the paper): the coordinator's small problems, in D_i and μ only.

With T_i selecting (w_i, x_i) from x, the μ-LMI [M; I]ᵀ 𝐃(μ_1 D_1, …, μ_N D_N) [M; I] ⪯ 0 reads

    Σ_i μ_i T_iᵀ D_i T_i ⪯ 0,

an n × n LMI in μ alone. The supply-rate budgets that the coordinator hands out satisfy the
same inequality by construction (``BudgetProjection``), so every negotiated round composes.
None of these problems sees a subsystem's A, B or data.
"""

from __future__ import annotations

import numpy as np

from lpvds.layout import Layout
from lpvds.sdp import solve as solve_sdp


def embed(layout: Layout, i: int, D: np.ndarray) -> np.ndarray:
    """T_iᵀ D T_i, shape (n, n): subsystem i's supply rate as a quadratic form in x."""
    T = layout.selection(i)
    return T.T @ D @ T


def composition_matrix(layout: Layout, Ds, mu) -> np.ndarray:
    """Σ_i μ_i T_iᵀ D_i T_i, shape (n, n); ⪯ 0 certifies V = Σ μ_i V_i."""
    return sum(m * embed(layout, i, D) for i, (D, m) in enumerate(zip(Ds, mu)))


def solve_mu(layout: Layout, Ds, *, mu_min: float = 1e-2) -> tuple[np.ndarray, float]:
    """μ (N,) with Σ μ_i = N, μ_i ≥ mu_min, maximising the margin t in Σ μ_i T_iᵀD_iT_i ⪯ −t I.

    Returns (μ, t); t ≥ 0 means the composition holds. A single subsystem gets μ = 1."""
    N = len(layout.subsystems)
    R = [embed(layout, i, D) for i, D in enumerate(Ds)]
    if N == 1:
        return np.ones(1), float(-np.linalg.eigvalsh(R[0]).max())
    import cvxpy as cp
    mu, t = cp.Variable(N), cp.Variable()
    lhs = sum(mu[i] * R[i] for i in range(N))
    prob = cp.Problem(cp.Maximize(t), [(lhs + lhs.T) / 2 << -t * np.eye(layout.n), mu >= mu_min,
                                       cp.sum(mu) == N, t <= 1e3])
    solve_sdp(prob, "composition μ-LMI")
    mu = np.maximum(mu.value, mu_min)
    mu *= N / mu.sum()
    return mu, float(-np.linalg.eigvalsh(composition_matrix(layout, Ds, mu)).max())


class BudgetProjection:
    """Nearest budgets (Frobenius) to proposals S̃_i that compose with margin ``eps``:

        min Σ ‖S_i − S̃_i‖²  s.t.  Σ T_iᵀ S_i T_i ⪯ −eps I,   S_i,11 ⪰ s_min I,

    the last keeping every subsystem's problem feasible (its LMI needs D11 ≻ 0). Built once.
    """

    def __init__(self, layout: Layout, *, eps: float = 1e-3, s_min: float = 1e-3):
        import cvxpy as cp
        self.layout = layout
        m = [s.n + s.p for s in layout.subsystems]
        self._S = [cp.Variable((k, k), symmetric=True) for k in m]
        self._target = [cp.Parameter((k, k), symmetric=True) for k in m]
        total = sum(layout.selection(i).T @ S @ layout.selection(i) for i, S in enumerate(self._S))
        cons = [total << -eps * np.eye(layout.n)]
        cons += [S[:s.p, :s.p] >> s_min * np.eye(s.p) for S, s in zip(self._S, layout.subsystems) if s.p]
        cost = sum(cp.sum_squares(S - St) for S, St in zip(self._S, self._target))
        self._problem = cp.Problem(cp.Minimize(cost), cons)

    def __call__(self, proposals) -> list[np.ndarray]:
        for par, S in zip(self._target, proposals):
            par.value = (S + S.T) / 2
        solve_sdp(self._problem, "budget projection")
        return [(S.value + S.value.T) / 2 for S in self._S]


def small_gain_budgets(layout: Layout, scale: float = 1.0) -> list[np.ndarray]:
    """Starting proposals D_i = diag(α I_p, −scale I_n), α = scale / (most readers of a coordinate)."""
    readers = np.zeros(layout.n)
    for s in layout.subsystems:
        readers[list(s.reads)] += 1
    alpha = scale / max(1.0, readers.max())
    return [np.diag(np.r_[np.full(s.p, alpha), np.full(s.n, -scale)]) for s in layout.subsystems]
