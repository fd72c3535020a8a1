"""Rollouts of a learned DS from given starts (scipy's solve_ivp), all starts in one batch."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp


@dataclass(frozen=True)
class Rollout:
    """t: (T,) s; q: (T, n) states in data units, sampled every ``dt`` until all converged or t_max, and
    at that end (the last interval can be shorter)."""

    t: np.ndarray
    q: np.ndarray


def rollout(f, starts: np.ndarray, target: np.ndarray, *, t_max: float = 120.0, dt: float = 0.01,
            tol: float = 1e-3, escape: float | None = None) -> list[Rollout]:
    """Integrate q̇ = f(q) (f vectorised over rows, (D, n) → (D, n)) from each row of ``starts`` (D, n).

    target (n,); tol, escape [data unit]; dt, t_max [s]. One :class:`Rollout` per start.
    Stops when every rollout is within tol/2 of ``target``, when one is farther than ``escape``
    from it (default 10× the farthest start: an unstable model), or at t_max [s]."""
    starts = np.atleast_2d(np.asarray(starts, dtype=float))
    D, n = starts.shape

    def rhs(_, y):
        return f(y.reshape(D, n)).ravel()

    def all_in(_, y):
        return np.linalg.norm(y.reshape(D, n) - target, axis=1).max() - tol / 2

    if escape is None:
        escape = 10 * max(1e-3, float(np.linalg.norm(starts - target, axis=1).max()))

    def one_out(_, y):
        return escape - np.linalg.norm(y.reshape(D, n) - target, axis=1).max()

    all_in.terminal = one_out.terminal = True
    sol = solve_ivp(rhs, (0.0, t_max), starts.ravel(), method="RK45", rtol=1e-7, atol=1e-9,
                    dense_output=True, events=[all_in, one_out])
    t_end = float(sol.t[-1])
    # every dt, and the end itself: a fast final approach (a speed factor near the target) can cross
    # from outside tol to tol/2 within one dt, and the last state is the one that converged
    t = np.arange(0.0, t_end, dt)
    t = np.append(t, t_end) if not len(t) or t_end - t[-1] > 1e-12 else t
    y = sol.sol(t).T.reshape(len(t), D, n)
    return [Rollout(t, y[:, d]) for d in range(D)]
