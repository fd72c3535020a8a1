"""The "principal" layout: subsystems of the demonstrations' principal directions (postural synergies).

A whole body reaching, or two hands carrying one box, moves many joints in a few fixed proportions:
the demos' deviations from the target, q − q*, span few directions of joint space. In the coordinates
along those directions (x = Uᵀ(q − q*), U orthogonal: :class:`lpvds.preprocessing.Scaling`'s basis)
the motion is a few leading modes, and the rest barely moves. So:

1. U: the eigenvectors of Σ (q − q*)(q − q*)ᵀ over every demo sample, in decreasing variance (data
   units: use it on coordinates of one unit, joint angles), each column's largest entry positive;
2. the leading subsystem owns the first m modes, m the fewest that leave at most ``tol`` of the demos'
   velocity energy Σ‖q̇‖² to the others (2e-6 by default: what the modes left out can cost the fit,
   under 1/500 of the relative errors this learner reaches, 1e-3 on G1 reach; there m = 19 of 29);
3. the other modes form subsystems of at most ``block`` (7) modes, and no subsystem reads another:
   in these coordinates the leading modes need no input to fit the demos (G1 reach: within 1.2x of
   the monolithic fit, measured in the README), and without reads the composition needs no
   negotiation (:func:`lpvds.negotiation.negotiate`: one round).

The certificate is the usual one, in the scaled modes; U is orthonormal to 1e-10 (checked wherever a
model is read), so V(q) = V(x(q)) decreases along q̇ = U(s ⊙ ẋ) as V(x) does along ẋ. numpy only.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from lpvds.errors import LayoutError
from lpvds.layout import Layout, Subsystem, coordinate_runs

#: velocity energy the modes outside the leading subsystem may carry (a fraction of Σ‖q̇‖²)
TOL = 2e-6
#: the most modes in one of the other subsystems
BLOCK = 7


@dataclass(frozen=True)
class PrincipalLayout:
    """The basis U (n, n) (columns: directions in data units), each mode's share of the demos'
    velocity energy (n,), and the layout of the modes."""

    basis: np.ndarray
    velocity_share: np.ndarray
    layout: Layout

    def describe(self) -> str:
        """One line per subsystem: the modes it owns (numbered from 1) and their share of the velocity."""
        N = len(self.layout.subsystems)
        lines = [f"principal layout: the demos' {self.layout.n} principal directions, in "
                 f"{N} subsystem{'s' if N > 1 else ''}, no reads"]
        lines += [f"  {i}: owns modes {coordinate_runs(s.owns)} "
                  f"({100 * self.velocity_share[list(s.owns)].sum():.4g} % of the velocity energy)"
                  for i, s in enumerate(self.layout.subsystems)]
        return "\n".join(lines)


def principal_directions(demos) -> tuple[np.ndarray, np.ndarray]:
    """(U (n, n), velocity share (n,)) of ``demos`` (:class:`lpvds.data.Demos`): U's columns the
    eigenvectors of the positions' second moment about the target, by decreasing eigenvalue, signs
    fixed (largest entry positive); share_j = Σ (u_jᵀq̇)² / Σ‖q̇‖² over every sample."""
    d = np.concatenate(demos.x) - np.asarray(demos.target, float)
    v = np.concatenate(demos.x_dot)
    lam, U = np.linalg.eigh(d.T @ d)
    U = U[:, np.argsort(lam)[::-1]]
    U *= np.where(U[np.abs(U).argmax(axis=0), np.arange(U.shape[1])] < 0, -1.0, 1.0)
    energy = np.sum((v @ U) ** 2, axis=0)
    return U, energy / max(float(energy.sum()), np.finfo(float).tiny)


def leading_modes(velocity_share: np.ndarray, tol: float = TOL) -> int:
    """The fewest leading modes m ≥ 1 whose complement carries at most ``tol`` of the velocity energy."""
    rest = np.r_[np.cumsum(velocity_share[::-1])[::-1], 0.0]    # rest[m]: the share of modes m, m+1, ...
    return int(max(1, np.flatnonzero(rest <= tol)[0]))


def synergy_modes(demos, tol: float = TOL) -> int:
    """The leading principal directions of ``demos`` (:func:`leading_modes`): n when the demos move in every
    direction, fewer when a few synergies carry their motion."""
    return leading_modes(principal_directions(demos)[1], tol)


def principal_layout(demos, *, modes: int | None = None, tol: float = TOL, block: int = BLOCK) -> PrincipalLayout:
    """The layout of the module docstring for ``demos``; ``modes``: the leading subsystem's size m
    (None: from ``tol``)."""
    U, share = principal_directions(demos)
    n = len(share)
    m = leading_modes(share, tol) if modes is None else int(modes)
    if not 1 <= m <= n:
        raise LayoutError(f"principal={m}: the leading subsystem needs 1 to {n} modes")
    rest = list(range(m, n))
    subs = [Subsystem(tuple(range(m)))] + [Subsystem(tuple(rest[a:a + block])) for a in range(0, len(rest), block)]
    return PrincipalLayout(U, share, Layout(n, tuple(subs), "principal" if modes is None else f"principal={m}"))


def is_principal(spec: str) -> bool:
    """Whether a ``--layout`` spec asks for this layout: "principal" or "principal=M"."""
    return re.fullmatch(r"principal(=.*)?", spec.strip()) is not None


def requested_modes(spec: str) -> int | None:
    """M of "principal=M" (the leading subsystem's modes), None for "principal"."""
    value = spec.strip().partition("=")[2]
    if not value:
        return None
    if not value.strip().isdigit():
        raise LayoutError(f"layout {spec!r}: principal=M takes the number of leading modes, an integer M ≥ 1")
    return int(value)
