"""Every convex solve goes through here: Clarabel, named explicitly, and only "optimal" accepted."""

from __future__ import annotations

import warnings

from lpvds.errors import SolverError

#: Feasibility as tight as Clarabel's default; optimality gap 1e-7 (the default 1e-8 stalls at
#: 2e-8 on well-posed fits). Every LMI is re-checked in numpy afterwards anyway. One thread per
#: solve: subsystems are solved in parallel already (threads or worker processes).
CLARABEL_OPTIONS = {"tol_gap_abs": 1e-7, "tol_gap_rel": 1e-7, "tol_feas": 1e-8, "max_iter": 300, "max_threads": 1}


#: For inner steps whose answer is only a proposal (never part of a certificate): a looser gap.
PROPOSAL_OPTIONS = {**CLARABEL_OPTIONS, "tol_gap_abs": 1e-5, "tol_gap_rel": 1e-5}

#: The last try of a solve that stalls: a gap of 1e-4 (the fit within 1e-4 of its optimum), three times the
#: iterations, the same feasibility tolerance (the certificate's LMIs are re-checked in numpy regardless).
STALLED_OPTIONS = {**CLARABEL_OPTIONS, "tol_gap_abs": 1e-4, "tol_gap_rel": 1e-4, "max_iter": 900}


def solve(problem, what: str, options: dict = CLARABEL_OPTIONS) -> None:
    """Solve a cvxpy problem with Clarabel; raise SolverError unless the status is "optimal".

    When Clarabel stalls short of a tight optimality gap ("optimal_inaccurate"), the problem is
    solved once more with the proposal gap (1e-5) and the same feasibility tolerance: the gap only
    bounds how far the fit is from its optimum, and every LMI of the answer is re-checked in numpy.
    A solve that still stalls (or runs out of iterations) gets one last try with STALLED_OPTIONS."""
    import cvxpy as cp

    def attempt(opts):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "solution may be inaccurate": we raise below
                problem.solve(solver=cp.CLARABEL, **opts)
        except cp.SolverError as e:
            raise SolverError(f"{what}: Clarabel failed ({e})", "solver_error", problem) from None
        except BaseException as e:   # a Rust panic inside Clarabel (pyo3's PanicException is a BaseException)
            if type(e).__name__ != "PanicException":
                raise
            raise SolverError(f"{what}: Clarabel panicked ({str(e).splitlines()[0] if str(e) else 'no message'})",
                              "solver_error", problem) from None

    attempt(options)
    if problem.status == cp.OPTIMAL_INACCURATE and options["tol_gap_rel"] < PROPOSAL_OPTIONS["tol_gap_rel"]:
        attempt({**options, "tol_gap_abs": PROPOSAL_OPTIONS["tol_gap_abs"], "tol_gap_rel": PROPOSAL_OPTIONS["tol_gap_rel"]})
    if problem.status in (cp.OPTIMAL_INACCURATE, "user_limit") or problem.status is None:
        attempt({**options, **{k: STALLED_OPTIONS[k] for k in ("tol_gap_abs", "tol_gap_rel", "max_iter")}})
    if problem.status != cp.OPTIMAL:
        raise SolverError(f"{what}: solver status {problem.status!r} is not a certificate", problem.status, problem)
