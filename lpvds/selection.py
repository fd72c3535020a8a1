"""The default's choice of mixture, P and layout, by a held-out criterion it computes itself.

``LPVDS(mixture="auto")`` (the default) learns each candidate with up to two demonstrations held out,
rolls it out from each held-out demo's start and measures how far the rollout strays from that demo
(DTW, :func:`lpvds.metrics.dtw_distance`); the candidate with the least mean held-out DTW is learned on
every demo. The candidates: the positions' mixture with the Lyapunov P (the classic LPV-DS), and the
direction-aware mixture (components follow the path's direction, K ≤ 15) with the better of the
Lyapunov and the data-fitted P (the physically-consistent recipe); on data of at most SELECT_MAX_N
coordinates whose layout is the default, each also as one subsystem (two coordinates split apart
stray more than they gain). Above SELECT_MAX_N coordinates the selection is skipped: the position
mixture keeps learn within its time target there (pass ``mixture="direction"`` to choose it).
The selection's fits leave out the speed factor and check few states: they only rank candidates; the
chosen one is then learned and checked in full.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from lpvds.errors import LPVDSError

#: the most coordinates for which the default runs the selection (planar tasks, LASA: cheap fits)
SELECT_MAX_N = 2
#: held-out demos per candidate (spread over the demos: the first and the middle one)
HELD_OUT = 2
#: what each candidate sets (the learner's other parameters stay as given)
POSITION = {"mixture": "position", "p_init": "lyapunov"}
DIRECTION = {"mixture": "direction", "k_max": 15, "p_init": "best"}


@dataclass(frozen=True)
class Selection:
    """chosen: the parameters set (mixture, k_max, p_init, layout); scores: (candidate label, mean held-out
    DTW [data unit]) per candidate, inf where it failed; held_out: the demos held out; seconds: its cost."""

    chosen: dict
    label: str
    scores: tuple
    held_out: tuple
    seconds: float

    def describe(self) -> str:
        """'mixture: direction, one subsystem (held-out rollout DTW 1.46 against 12.3 position ...; 8 fits, 2.1 s)'."""
        rest = ", ".join(f"{s:.3g} {label}" for label, s in self.scores if label != self.label)
        best = dict(self.scores)[self.label]
        return (f"chosen by held-out rollout DTW (demos {', '.join(map(str, self.held_out))} held out): {self.label} "
                f"({best:.3g}; {rest}; {len(self.scores) * len(self.held_out)} fits, {self.seconds:.1f} s; "
                f"--mixture position|direction chooses it yourself)")


def candidates(n: int, layout_is_default: bool) -> list[tuple[str, dict]]:
    """(label, parameters) of the candidates for n coordinates (module docstring)."""
    out = [("position mixture", dict(POSITION)), ("direction mixture", dict(DIRECTION))]
    if layout_is_default:
        out += [(f"{label}, one subsystem", {**p, "layout": "monolithic"}) for label, p in list(out)]
    return out


def without(demos, k: int):
    """``demos`` with demo k left out."""
    keep = [i for i in range(demos.n_demos) if i != k]
    pick = lambda seq: tuple(seq[i] for i in keep)  # noqa: E731
    return replace(demos, x=pick(demos.x), x_dot=pick(demos.x_dot), t=pick(demos.t),
                   kept=pick(demos.kept) if len(demos.kept) == demos.n_demos else ())


def held_out_dtw(make, demos, params: dict, held: tuple[int, ...]) -> float:
    """Mean DTW [data unit] of the rollouts of ``make(params)`` learned without each held-out demo."""
    from lpvds.evaluation import _until_converged
    from lpvds.metrics import dtw_distance
    from lpvds.rollout import rollout
    out = []
    for k in held:
        est = make(params).fit_demos(without(demos, k))
        if not est.certificate_.certified:
            return float("inf")
        x, t = demos.x[k], demos.t[k]
        run = rollout(est.model_.f, x[:1], est.model_.target, t_max=max(30.0, 5 * float(t[-1] - t[0])),
                      dt=float(np.median(np.diff(t))))[0]
        out.append(dtw_distance(_until_converged(run, est.model_.target, 1e-3), x))
    return float(np.mean(out))


def select(make, demos, layout_is_default: bool) -> Selection:
    """The candidate (module docstring) with the least held-out DTW; ``make(params)`` -> an unfitted LPVDS."""
    t0 = time.perf_counter()
    D = demos.n_demos
    held = tuple(sorted({0, D // 2})) if D >= 3 else ()
    scores = []
    for label, params in candidates(demos.n, layout_is_default):
        try:
            scores.append((label, held_out_dtw(make, demos, params, held)))
        except LPVDSError:   # a candidate that cannot be learned on a fold is not chosen
            scores.append((label, float("inf")))
    label, _ = min(scores, key=lambda s: s[1])   # ties: the first (the classic position mixture)
    chosen = dict(candidates(demos.n, layout_is_default))[label]
    return Selection(chosen, label, tuple(scores), held, time.perf_counter() - t0)
