"""The centralised reference: every subsystem in one SDP, with the coupling constraint inside.

    min Σ_i fit_i(A_i, B_i)  s.t.  L_ki(A, B, P_i, D_i) ≺ 0,   Σ_i T_iᵀ D_i T_i ⪯ −eps I,

with D_i free and P_i fixed per solve (then refined by the same P-step as the subsystems).
It is the optimum that the distributed negotiation approaches; it is one big SDP, so it does
not scale (DESIGN.md: ∝ n^3.6), which is why it is a reference and not the default.
"""

from __future__ import annotations

import numpy as np

from lpvds.layout import Layout
from lpvds.sdp import solve as solve_sdp
from lpvds.subsystem import SubsystemSolution, SubsystemSolver, dissipativity_lmi, lmi_max_eig, split_theta


def solve_coupled(layout: Layout, solvers: list[SubsystemSolver], *, eps: float = 1e-3,
                  alternations: int = 0) -> list[SubsystemSolution]:
    """Joint fit of all subsystems (their Gram factors and mixtures taken from ``solvers``); one
    :class:`SubsystemSolution` per subsystem (A (K, n_i, n_i), B (K, n_i, p_i), D (p_i + n_i, p_i + n_i))."""
    import cvxpy as cp
    Ps = [sv.P_init for sv in solvers]
    for it in range(alternations + 1):
        thetas, Ds, cons, cost, P_pars = [], [], [], 0, []
        for i, (sub, sv) in enumerate(zip(layout.subsystems, solvers)):
            n, p, K, m = sub.n, sub.p, sv.K, sub.n + sub.p
            theta = cp.Variable((K * m, n))
            D = cp.Variable((m, m), symmetric=True)
            P = cp.Parameter((n, n), symmetric=True, value=(Ps[i] + Ps[i].T) / 2)
            for k, xi_k in enumerate(sv.decay_rates()):
                blk = theta[k * m:(k + 1) * m]
                cons.append(dissipativity_lmi(blk[:n].T, blk[n:].T, P, D, xi_k, p)
                            << -sv.settings.eps * np.eye(m))
            cost = cost + cp.sum_squares(sv.R.T @ theta @ np.diag(sv.sqrt_w) - sv.C)
            thetas.append(theta); Ds.append(D); P_pars.append(P)
        total = sum(layout.selection(i).T @ D @ layout.selection(i) for i, D in enumerate(Ds))
        cons.append((total + total.T) / 2 << -eps * np.eye(layout.n))
        solve_sdp(cp.Problem(cp.Minimize(cost), cons), "coupled fit")
        sols = []
        for i, sv in enumerate(solvers):
            A, B = split_theta(thetas[i].value, sv.K, sv.n)
            D = (Ds[i].value + Ds[i].value.T) / 2
            sols.append(SubsystemSolution(A, B, Ps[i], D, sv.fit_residual(thetas[i].value),
                                          lmi_max_eig(A, B, Ps[i], D, sv.decay_rates()), mixture=sv.mixture))
        if it < alternations:
            Ps = [sv.refine_p(s.A, s.B, s.D, s.P) if sv.n > 1 else s.P for sv, s in zip(solvers, sols)]
    return sols
