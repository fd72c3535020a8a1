"""Composition (Theorem 1 of the paper): the coordinator's small problems, in D_i and μ only.

With T_i selecting (w_i, x_i) from x, the μ-LMI [M; I]ᵀ 𝐃(μ_1 D_1, …, μ_N D_N) [M; I] ⪯ 0 reads

    Σ_i μ_i T_iᵀ D_i T_i ⪯ 0,

an n × n LMI in μ alone. The supply-rate budgets that the coordinator hands out satisfy the
same inequality by construction (``BudgetProjection``), so every negotiated round composes.
None of these problems sees a subsystem's A, B or data.

When the interconnection is sparse (subsystems that read few others), both problems are posed in
clique form (:mod:`lpvds.chordal`): one LMI per maximal clique of the chordal extension of the
coordinate graph instead of one n × n LMI, so that their cost grows with the largest clique, not
with n. The feasible set is the same; the answers are checked on the assembled n × n matrix.
"""

from __future__ import annotations

import numpy as np

from lpvds.chordal import Decomposition, decompose, nsd_constraints
from lpvds.errors import SolverError
from lpvds.layout import Layout
from lpvds.sdp import solve as solve_sdp


def embed(layout: Layout, i: int, D: np.ndarray) -> np.ndarray:
    """T_iᵀ D T_i, shape (n, n): subsystem i's supply rate D (p_i + n_i, p_i + n_i) as a quadratic form in x."""
    T = layout.selection(i)
    return T.T @ D @ T


def composition_matrix(layout: Layout, Ds, mu) -> np.ndarray:
    """Σ_i μ_i T_iᵀ D_i T_i, shape (n, n); ⪯ 0 certifies V = Σ μ_i V_i.

    Ds: N arrays D_i (p_i + n_i, p_i + n_i) as (w, x); mu: (N,), dimensionless."""
    return sum(m * embed(layout, i, D) for i, (D, m) in enumerate(zip(Ds, mu)))


def use_chordal(layout: Layout, chordal: bool | None) -> Decomposition | None:
    """The decomposition to pose the coordinator's LMIs with, or None for the dense n × n form:
    ``chordal`` None decomposes when the coordinate graph has more than one maximal clique (True
    forces the clique form, also with one clique; False keeps the dense form)."""
    if chordal is False or len(layout.subsystems) == 1:
        return None
    dec = decompose(layout)
    return dec if chordal or not dec.dense else None


def solve_mu(layout: Layout, Ds, *, mu_min: float = 1e-2, chordal: bool | None = None) -> tuple[np.ndarray, float]:
    """μ (N,) with Σ μ_i = N, μ_i ≥ mu_min, maximising the margin t in Σ μ_i T_iᵀD_iT_i ⪯ −t I.

    Ds: N arrays D_i (p_i + n_i, p_i + n_i) as (w, x).
    Returns (μ, t); t ≥ 0 means the composition holds. A single subsystem gets μ = 1. ``chordal``:
    see :func:`use_chordal` (the clique form has the same optimum; t is always the margin of the
    assembled n × n matrix, by numpy eigenvalues)."""
    N = len(layout.subsystems)
    if N == 1:
        R0 = embed(layout, 0, Ds[0])
        return np.ones(1), float(-np.linalg.eigvalsh((R0 + R0.T) / 2).max())
    import cvxpy as cp
    mu, t = cp.Variable(N), cp.Variable()
    others = [mu >= mu_min, cp.sum(mu) == N, t <= 1e3]
    dec = use_chordal(layout, chordal)
    if dec is None:
        R = [embed(layout, i, D) for i, D in enumerate(Ds)]
        lhs = sum(mu[i] * R[i] for i in range(N))
        prob = cp.Problem(cp.Maximize(t), [(lhs + lhs.T) / 2 << -t * np.eye(layout.n), *others])
    else:   # Σ μ_i T_iᵀ D_i T_i + t I ⪯ 0, one LMI per clique
        terms = [(s.coords, (np.asarray(D, float) + np.asarray(D, float).T) / 2, mu[i])
                 for i, (s, D) in enumerate(zip(layout.subsystems, Ds))]
        prob = cp.Problem(cp.Maximize(t), [*nsd_constraints(dec, terms, t)[0], *others])
    try:
        solve_sdp(prob, "composition μ-LMI")
    except SolverError:
        # the budgets (and the coupled SDP) compose with μ ≡ 1 by construction; the μ-LMI only widens the
        # margin. Where the D_i nearly cancel (entries of 10², sum at −eps I) Clarabel can stall short of
        # optimal: then μ ≡ 1, if numpy's eigenvalues confirm that it composes
        uniform = np.ones(N)
        C = composition_matrix(layout, Ds, uniform)
        margin = float(-np.linalg.eigvalsh((C + C.T) / 2).max())
        if margin > 0:
            return uniform, margin
        raise
    mu = np.maximum(mu.value, mu_min)
    mu *= N / mu.sum()
    C = composition_matrix(layout, Ds, mu)
    return mu, float(-np.linalg.eigvalsh((C + C.T) / 2).max())


class BudgetProjection:
    """Nearest budgets (Frobenius) to proposals S̃_i that compose with margin ``eps``:

        min Σ ‖S_i − S̃_i‖²  s.t.  Σ T_iᵀ S_i T_i ⪯ −eps I,   S_i,11 ⪰ s_min I,

    the last keeping every subsystem's problem feasible (its LMI needs D11 ≻ 0). Built once.
    ``chordal``: the composition LMI in clique form (see :func:`use_chordal`); ``decomposition``
    records the one used (None: dense).
    """

    def __init__(self, layout: Layout, *, eps: float = 1e-3, s_min: float = 1e-3, chordal: bool | None = None):
        import cvxpy as cp
        self.layout = layout
        m = [s.n + s.p for s in layout.subsystems]
        self._S = [cp.Variable((k, k), symmetric=True) for k in m]
        self._target = [cp.Parameter((k, k), symmetric=True) for k in m]
        self.decomposition = use_chordal(layout, chordal)
        if self.decomposition is None:
            total = sum(layout.selection(i).T @ S @ layout.selection(i) for i, S in enumerate(self._S))
            cons = [total << -eps * np.eye(layout.n)]
        else:
            terms = [(s.coords, S) for s, S in zip(layout.subsystems, self._S)]
            cons = nsd_constraints(self.decomposition, terms, eps)[0]        # Σ T_iᵀ S_i T_i + eps I ⪯ 0
        cons += [S[:s.p, :s.p] >> s_min * np.eye(s.p) for S, s in zip(self._S, layout.subsystems) if s.p]
        cost = sum(cp.sum_squares(S - St) for S, St in zip(self._S, self._target))
        self._problem = cp.Problem(cp.Minimize(cost), cons)

    def __call__(self, proposals) -> list[np.ndarray]:
        """The budgets S_i, each (p_i + n_i, p_i + n_i), nearest to the proposals S̃_i (same shapes)."""
        for par, S in zip(self._target, proposals):
            par.value = (S + S.T) / 2
        solve_sdp(self._problem, "budget projection")
        return [(S.value + S.value.T) / 2 for S in self._S]


def small_gain_budgets(layout: Layout, scale: float = 1.0) -> list[np.ndarray]:
    """Starting proposals D_i = diag(α I_p, −scale I_n), each (p_i + n_i, p_i + n_i), α = scale / (most
    readers of a coordinate)."""
    readers = np.zeros(layout.n)
    for s in layout.subsystems:
        readers[list(s.reads)] += 1
    alpha = scale / max(1.0, readers.max())
    return [np.diag(np.r_[np.full(s.p, alpha), np.full(s.n, -scale)]) for s in layout.subsystems]
