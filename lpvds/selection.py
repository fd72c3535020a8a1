"""The default's choice of mixture, P and layout, by a held-out criterion it computes itself.

``LPVDS(mixture="auto")`` (the default) learns each candidate with up to two demonstrations held out,
rolls it out from each held-out demo's start and measures how far the rollout strays from that demo
(DTW, :func:`lpvds.metrics.dtw_distance`); the candidate with the least mean held-out DTW is learned on
every demo. The candidates: the positions' mixture (the classic LPV-DS) and the direction-aware
mixture (components follow the path's direction, K ≤ 15: the physically-consistent recipe), each
with the better of the Lyapunov and the data-fitted P (on LASA the data-fitted P halves Sshape's and
PShape's rollout DTW under the positions' mixture); on data of at most SELECT_MAX_N
coordinates whose layout is the default, each also as one subsystem (two coordinates split apart
stray more than they gain). Above SELECT_MAX_N coordinates the selection is skipped: the position
mixture keeps learn within its time target there (pass ``mixture="direction"`` to choose it).
The chosen candidate is then learned on every demo from RESTARTS mixture seeds (EM's start is
arbitrary and moves the paths: on LASA the rollout DTW of one shape varies up to 2× between seeds),
and the seed whose rollouts from the demo starts stray least from their demos is kept.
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
POSITION = {"mixture": "position", "p_init": "best"}
DIRECTION = {"mixture": "direction", "k_max": 15, "p_init": "best"}
#: mixture seeds the chosen candidate is learned from on every demo (seed, seed + 1, ...)
RESTARTS = 3


@dataclass(frozen=True)
class Selection:
    """chosen: the parameters set (mixture, k_max, p_init, layout, seed); scores: (candidate label, mean
    held-out DTW [data unit]) per candidate, inf where it failed; held_out: the demos held out; restarts:
    (seed, mean rollout DTW on every demo [data unit]) of the chosen candidate; seconds: its cost."""

    chosen: dict
    label: str
    scores: tuple
    held_out: tuple
    seconds: float
    restarts: tuple = ()

    def describe(self) -> str:
        """'chosen by held-out rollout DTW (...): direction mixture (1.46; 12.3 position mixture, ...); mixture
        seed 1 of 0, 1, 2 (rollout DTW 0.61; 1.65, 0.83); 11 fits, 2.1 s; ...'."""
        rest = ", ".join(f"{s:.3g} {label}" for label, s in self.scores if label != self.label)
        best = dict(self.scores)[self.label]
        fits = len(self.scores) * len(self.held_out) + len(self.restarts)
        seeds = ""
        if len(self.restarts) > 1:
            kept = dict(self.restarts)[self.chosen["seed"]]
            others = ", ".join(f"{d:.3g}" for s, d in self.restarts if s != self.chosen["seed"])
            seeds = (f"; mixture seed {self.chosen['seed']} of {', '.join(str(s) for s, _ in self.restarts)} "
                     f"(rollout DTW {kept:.3g}; {others})")
        return (f"chosen by held-out rollout DTW (demos {', '.join(map(str, self.held_out))} held out): {self.label} "
                f"({best:.3g}; {rest}){seeds}; {fits} fits, {self.seconds:.1f} s; "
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


def rollout_dtw(model, x: np.ndarray, t: np.ndarray) -> float:
    """DTW [data unit] of ``model``'s rollout from demo x's start (x (T, n), times t (T,) [s]) to that demo."""
    from lpvds.evaluation import _until_converged
    from lpvds.metrics import dtw_distance
    from lpvds.rollout import rollout
    run = rollout(model.f, x[:1], model.target, t_max=max(30.0, 5 * float(t[-1] - t[0])),
                  dt=float(np.median(np.diff(t))))[0]
    return dtw_distance(_until_converged(run, model.target, 1e-3), x)


def held_out_dtw(make, demos, params: dict, held: tuple[int, ...]) -> float:
    """Mean DTW [data unit] of the rollouts of ``make(params)`` learned without each held-out demo."""
    out = []
    for k in held:
        est = make(params).fit_demos(without(demos, k))
        if not est.certificate_.certified:
            return float("inf")
        out.append(rollout_dtw(est.model_, demos.x[k], demos.t[k]))
    return float(np.mean(out))


def restart_dtw(make, demos, params: dict) -> float:
    """Mean DTW [data unit] of the rollouts of ``make(params)`` learned on every demo, from each demo's start (inf
    when it is not certified or cannot be learned)."""
    try:
        est = make(params).fit_demos(demos)
    except LPVDSError:
        return float("inf")
    if not est.certificate_.certified:
        return float("inf")
    return float(np.mean([rollout_dtw(est.model_, x, t) for x, t in zip(demos.x, demos.t)]))


def select(make, demos, layout_is_default: bool, seed: int = 0) -> Selection:
    """The candidate (module docstring) with the least held-out DTW, and of its RESTARTS mixture seeds from
    ``seed`` on the one whose rollouts stray least; ``make(params)`` -> an unfitted LPVDS."""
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
    restarts = tuple((s, restart_dtw(make, demos, {**chosen, "seed": s})) for s in range(seed, seed + RESTARTS))
    best_seed, best = min(restarts, key=lambda r: r[1])   # ties: the first (the given seed)
    chosen = {**chosen, "seed": best_seed if np.isfinite(best) else seed}
    return Selection(chosen, label, tuple(scores), held, time.perf_counter() - t0, restarts)
