"""Rollouts from every demo start, scored against the demos (converged, RMSE, DTW, time) and checked
against a box (the demos' own range, a robot's joint limits)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lpvds.metrics import dtw_distance, rmse, time_to_converge
from lpvds.rollout import Rollout, rollout


@dataclass(frozen=True)
class RolloutScores:
    """converged: fraction of rollouts within ``tol`` of the target at their end; rmse [data unit]:
    time-aligned over each demo's duration; dtw [data unit]: mean distance along the alignment;
    time_to_converge [s] per rollout (inf when never): when it comes within ``tol`` of the attractor
    for good; time_to_target_ratio per rollout: that time over its demo's duration (a demo that stops
    short: over its duration all the same); peak_speed_ratio per rollout: its peak speed ‖q̇‖ over the
    demonstrated peak (the fastest sample of any demo) [dimensionless]."""

    converged: float
    rmse: float
    dtw: float
    time_to_converge: tuple
    rollouts: tuple
    time_to_target_ratio: tuple = ()
    peak_speed_ratio: tuple = ()

    def to_dict(self) -> dict:
        """JSON form: converged is a boolean (every rollout converged), converged_fraction the fraction;
        time_to_target_ratio_max and peak_speed_ratio_max the worst rollout's."""
        finite = lambda v: [float(t) if np.isfinite(t) else None for t in v]  # noqa: E731
        worst = lambda v: (None if not v else float(max(v)) if np.all(np.isfinite(v)) else None)  # noqa: E731
        return {"converged": bool(self.converged == 1.0), "converged_fraction": self.converged,
                "rmse": self.rmse, "dtw": self.dtw,
                "time_to_converge": finite(self.time_to_converge),
                "time_to_target_ratio": finite(self.time_to_target_ratio),
                "time_to_target_ratio_max": worst(self.time_to_target_ratio),
                "peak_speed_ratio": finite(self.peak_speed_ratio),
                "peak_speed_ratio_max": worst(self.peak_speed_ratio)}


def demo_rollouts(model, demos, *, tol: float = 1e-3, t_max: float | None = None) -> list[Rollout]:
    """``model`` rolled out from each demo's first sample, sampled at the demos' step; tol [data unit],
    t_max [s] (default: the longer of 120 s and 10× the longest demo)."""
    duration = max(float(t[-1] - t[0]) for t in demos.t)
    dt = float(np.median(np.diff(demos.t[0])))
    t_max = t_max if t_max is not None else max(120.0, 10 * duration)
    return rollout(model.f, np.array([x[0] for x in demos.x]), model.target, t_max=t_max, dt=dt, tol=tol)


def score_rollouts(model, demos, *, tol: float = 1e-3, t_max: float | None = None) -> RolloutScores:
    """Roll ``model`` out from each demo's first sample (``demo_rollouts``) and compare with that demo."""
    runs = demo_rollouts(model, demos, tol=tol, t_max=t_max)
    err, dtws, ttc, conv = [], [], [], []
    for run, x, t in zip(runs, demos.x, demos.t):
        t_rel = t - t[0]
        q_at = np.array([np.interp(t_rel, run.t, run.q[:, j]) for j in range(x.shape[1])]).T
        err.append(rmse(q_at, x))
        dtws.append(dtw_distance(_until_converged(run, model.target, tol), x))
        ttc.append(time_to_converge(run.t, run.q, model.target, tol))
        conv.append(np.linalg.norm(run.q[-1] - model.target) <= tol)
    ratio, peak = time_and_speed(runs, demos, model.target, tol)
    return RolloutScores(float(np.mean(conv)), float(np.mean(err)), float(np.mean(dtws)), tuple(ttc), tuple(runs),
                         tuple(ratio), tuple(peak))


def time_and_speed(runs, demos, target, tol: float = 1e-3) -> tuple[tuple, tuple]:
    """Per rollout (one per demo, as ``demo_rollouts``): its time to within ``tol`` of ``target`` for good
    over its demo's duration (inf: never), and its peak speed ‖q̇‖ over the demonstrated peak (the fastest
    sample of any demo); both dimensionless."""
    demo_peak = max(float(np.linalg.norm(xd, axis=1).max()) for xd in demos.x_dot)
    ratio, peak = [], []
    for run, t in zip(runs, demos.t):
        ratio.append(time_to_converge(run.t, run.q, target, tol) / max(float(t[-1] - t[0]), 1e-9))
        speed = np.linalg.norm(np.diff(run.q, axis=0), axis=1) / np.maximum(np.diff(run.t), 1e-12)
        peak.append(float(speed.max(initial=0.0)) / max(demo_peak, 1e-12))
    return tuple(ratio), tuple(peak)


def _until_converged(run: Rollout, target, tol) -> np.ndarray:
    d = np.linalg.norm(run.q - target, axis=1)
    inside = np.flatnonzero(d <= tol)
    return run.q[: inside[0] + 1] if len(inside) else run.q


@dataclass(frozen=True)
class Excursion:
    """Where a rollout comes nearest to leaving a box, or goes farthest past it: by [data unit] (> 0: that far
    outside; ≤ 0: it stays inside, that close at its closest), coordinate (index), t [s] (when)."""

    by: float
    coordinate: int
    t: float


def excursions(runs, lo: np.ndarray, hi: np.ndarray) -> list[Excursion]:
    """One Excursion per rollout of ``runs`` against the box lo ≤ q ≤ hi (each (n,), data units)."""
    out = []
    for run in runs:
        over = np.maximum(lo - run.q, run.q - hi)                    # (T, n): > 0 outside
        k, j = np.unravel_index(int(np.argmax(over)), over.shape)
        out.append(Excursion(float(over[k, j]), int(j), float(run.t[k])))
    return out


def demo_range(demos) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (n,): the smallest and largest value of each coordinate over every demo sample."""
    return np.min([x.min(axis=0) for x in demos.x], axis=0), np.max([x.max(axis=0) for x in demos.x], axis=0)
