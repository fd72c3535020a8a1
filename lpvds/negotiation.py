"""Supply-rate negotiation: the coordinator's loop, the same in one process or over Zenoh.

The coordinator owns the coupling Σ_i T_iᵀ D_i T_i ⪯ 0 (Theorem 1 with μ = 1); the
subsystems own their fits. The loop is ADMM on the supply rates D_i:

    propose   D_i ← argmin fit_i + ρ/2 ‖D_i − (Z_i − U_i)‖²   (each subsystem, its own data)
    compose   Z   ← nearest budgets to D̂ + U that compose      (coordinator, n × n LMI, in clique
                                                                form when the reads are sparse)
    price     U   ← U + D̂ − Z                                  (coordinator)

with D̂ = α D + (1 − α) Z_prev (over-relaxation, α = 1.8)

and every ``certify_every`` rounds (not the first), and at the end (a layout without reads: only
then, under the loosest composing budgets D_i = −eps I), each subsystem fits under the cap
D_i ⪯ Z_i: since the Z_i compose, those answers form a certifiable model whatever the round.
The best certified round is kept. A round is a list of :class:`SolveRequest` handed to
``solve_subsystems(requests) -> solutions``, so a coordinator can serve them from remote workers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from lpvds import defaults
from lpvds.composition import BudgetProjection, composition_matrix, small_gain_budgets
from lpvds.layout import Layout
from lpvds.constraints import Interval, check_settings
from lpvds.errors import SettingsError
from lpvds.subsystem import SubsystemSolution


@dataclass(frozen=True)
class SolveRequest:
    """Fit subsystem ``subsystem`` for fit + ρ/2‖D − center‖², D ⪯ cap (None: free, a proposal;
    a composing budget: a certified answer), with Lyapunov matrix P (None: its own initial P).
    center, cap: (p + n, p + n) as (w, x); P: (n, n)."""

    subsystem: int
    round: int
    center: np.ndarray
    cap: np.ndarray | None
    P: np.ndarray | None = None
    refine_p: bool = False   # alternate P-steps and re-fits after the solve (for n_i > 1)

    @property
    def certify(self) -> bool:
        """Whether this is a capped (certifying) solve."""
        return self.cap is not None


SolveSubsystems = Callable[[Sequence[SolveRequest]], Sequence[SubsystemSolution]]


@dataclass(frozen=True)
class RoundReport:
    """round: index; fit: Σ_i fit_i of the proposals [(data unit/s)²]; certified_fit: of the
    capped answers when this round certified (else None); primal/dual: ADMM residuals ‖D − Z‖,
    ρ‖Z − Z_prev‖; margin: −λ_max(Σ T_iᵀ Z_i T_i) of the budgets handed out (> 0 composes);
    wall_s: the round's wall time; solve_s, subsystem_fit: per subsystem; coordinator_s: the
    coordinator's own work in the round (budget projection, prices, margin check) [s]."""

    round: int
    fit: float
    certified_fit: float | None
    primal: float
    dual: float
    margin: float
    wall_s: float
    solve_s: tuple
    subsystem_fit: tuple
    coordinator_s: float = 0.0


@dataclass
class NegotiationResult:
    """The best certified round: its N capped solutions, their budgets Z_i (p_i + n_i, p_i + n_i) and
    every round's report."""

    solutions: list[SubsystemSolution]      # the best certified round's capped answers
    budgets: list[np.ndarray]               # their composing budgets Z_i
    rounds: list[RoundReport] = field(default_factory=list)

    @property
    def fit(self) -> float:
        """Σ_i fit_i of the kept solutions [(data unit/s)²]."""
        return float(sum(s.fit for s in self.solutions))


@dataclass(frozen=True)
class NegotiationSettings:
    """max_rounds: proposal rounds; rho: ADMM penalty (the subsystems' SolverSettings.rho; both default to lpvds.defaults.RHO);
    tol: stop when a certification improves the fit by less than this (relative);
    certify_every: rounds between certifications (default: only the last round; an intermediate
    one costs a round of solves and lets ``tol`` stop early); budget_scale: first small-gain budgets, relative
    to the data's rate ‖ẋ‖/‖x‖; eps: composition margin; s_min: least D11 eigenvalue handed out;
    relaxation: ADMM over-relaxation α in (0, 2) (1.8: the same fit in 6 rounds as 8 plain ones);
    refine_p: a last certified round that alternates P-steps and re-fits for subsystems with n_i > 1
    (off by default: on the Panda tasks it changed the fit by < 1e-8 and cost 0.3 s);
    chordal: the budget projection's LMI in clique form (None: when the coordinate graph has more
    than one maximal clique; :func:`lpvds.composition.use_chordal`)."""

    max_rounds: int = defaults.MAX_ROUNDS
    rho: float = defaults.RHO
    tol: float = 0.01
    certify_every: int = 6
    budget_scale: float = 0.1
    eps: float = 1e-3
    s_min: float = 1e-3
    relaxation: float = 1.8
    refine_p: bool = False
    chordal: bool | None = None

    def __post_init__(self):
        check_settings(self, NEGOTIATION_CONSTRAINTS)
        if not isinstance(self.tol, (int, float)) or self.tol != self.tol or self.tol == float("inf"):
            raise SettingsError(f"tol (the relative improvement that stops the negotiation) must be a number < inf "
                                f"(-inf: never stop early), got {self.tol!r}", "tol", self.tol,
                                "tol must be a number < inf")


#: The range of every numeric NegotiationSettings field.
NEGOTIATION_CONSTRAINTS = {
    "max_rounds": Interval(0, None, "left", "the most negotiation rounds (0: the first proposal, certified)",
                           integer=True),
    "rho": Interval(0, None, "neither", "the ADMM penalty ρ"),
    "certify_every": Interval(1, None, "left", "rounds between certifications", integer=True),
    "budget_scale": Interval(0, None, "neither", "the first budgets, relative to the data's rate"),
    "eps": Interval(0, None, "neither", "the composition margin"),
    "s_min": Interval(0, None, "neither", "the least D11 eigenvalue handed out"),
    "relaxation": Interval(0, 2, "neither", "the ADMM over-relaxation α"),
}


def negotiate(layout: Layout, solve_subsystems: SolveSubsystems, *, rate: float = 1.0,
              settings: NegotiationSettings = NegotiationSettings(),
              on_round: Callable[[RoundReport], None] | None = None) -> NegotiationResult:
    """Run the negotiation; ``rate`` is the data's typical ‖ẋ‖/‖x‖ [1/s] (scales the first budgets)."""
    N = len(layout.subsystems)
    project = BudgetProjection(layout, eps=settings.eps, s_min=settings.s_min, chordal=settings.chordal)
    Z = project(small_gain_budgets(layout, settings.budget_scale * rate))
    max_rounds = settings.max_rounds
    if not any(s.reads for s in layout.subsystems):
        # nothing couples the subsystems: the loosest budgets that compose, D_i = −eps I, are the
        # answer, and one certified round under them is the negotiation's optimum
        Z, max_rounds = [-settings.eps * np.eye(s.n) for s in layout.subsystems], 0
    U = [np.zeros_like(z) for z in Z]
    rounds: list[RoundReport] = []
    result: NegotiationResult | None = None
    best_fit = np.inf
    for r in range(max_rounds + 1):
        t0 = time.perf_counter()
        budgets_used = Z
        last = r == max_rounds
        certify = (r > 0 and r % settings.certify_every == 0) or last
        requests = [SolveRequest(i, r, Z[i], Z[i]) for i in range(N)] if certify else []
        if not last:
            requests += [SolveRequest(i, r, Z[i] - U[i], None) for i in range(N)]
        sols = list(solve_subsystems(requests))
        certified, proposals = (sols[:N], sols[N:]) if certify else (None, sols)
        cert_fit = float(sum(s.fit for s in certified)) if certified else None
        gain = np.inf
        if certified is not None and np.isfinite(best_fit):
            gain = (best_fit - cert_fit) / cert_fit
        if certified is not None and cert_fit < best_fit:
            result = NegotiationResult(certified, [z.copy() for z in Z], rounds)
            best_fit = cert_fit
        primal = dual = 0.0
        t_coord = time.perf_counter()
        if proposals:
            a = settings.relaxation  # over-relaxed ADMM: D̂ = a D + (1 − a) Z
            D_hat = [a * p.D + (1 - a) * z for p, z in zip(proposals, Z)]
            Z_new = project([d + u for d, u in zip(D_hat, U)])
            primal = float(np.sqrt(sum(np.sum((p.D - z) ** 2) for p, z in zip(proposals, Z_new))))
            dual = float(settings.rho * np.sqrt(sum(np.sum((a - b) ** 2) for a, b in zip(Z_new, Z))))
            U = [u + d - z for u, d, z in zip(U, D_hat, Z_new)]
            Z = Z_new
        shown = proposals or certified
        margin = -float(np.linalg.eigvalsh(composition_matrix(layout, budgets_used, np.ones(N))).max())
        t_end = time.perf_counter()
        rep = RoundReport(r, float(sum(s.fit for s in shown)), cert_fit, primal, dual, margin, t_end - t0,
                          tuple(s.solve_s for s in shown), tuple(s.fit for s in shown), t_end - t_coord)
        rounds.append(rep)
        if on_round:
            on_round(rep)
        if last or (certify and r > 0 and gain < settings.tol):
            break
    if settings.refine_p and any(s.n > 1 for s in layout.subsystems):  # a last round with P refined
        t0 = time.perf_counter()
        refined = list(solve_subsystems([SolveRequest(i, r + 1, result.budgets[i], result.budgets[i],
                                                      result.solutions[i].P, True) for i in range(N)]))
        fit = float(sum(s.fit for s in refined))
        margin = -float(np.linalg.eigvalsh(composition_matrix(layout, result.budgets, np.ones(N))).max())
        rep = RoundReport(r + 1, fit, fit, 0.0, 0.0, margin, time.perf_counter() - t0,
                          tuple(s.solve_s for s in refined), tuple(s.fit for s in refined))
        result.rounds.append(rep)
        if on_round:
            on_round(rep)
        if fit < result.fit:
            result.solutions = refined
    return result
