"""Rollouts from every demo start, scored against the demos (converged, RMSE, DTW, time)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lpvds.metrics import dtw_distance, rmse, time_to_converge
from lpvds.rollout import Rollout, rollout


@dataclass(frozen=True)
class RolloutScores:
    """converged: fraction of rollouts within ``tol`` of the target at their end; rmse [data unit]:
    time-aligned over each demo's duration; dtw [data unit]: mean distance along the alignment;
    time_to_converge [s] per rollout (inf when never)."""

    converged: float
    rmse: float
    dtw: float
    time_to_converge: tuple
    rollouts: tuple

    def to_dict(self) -> dict:
        """JSON form: converged is a boolean (every rollout converged), converged_fraction the fraction."""
        return {"converged": bool(self.converged == 1.0), "converged_fraction": self.converged,
                "rmse": self.rmse, "dtw": self.dtw,
                "time_to_converge": [float(t) if np.isfinite(t) else None for t in self.time_to_converge]}


def score_rollouts(model, demos, *, tol: float = 1e-3, t_max: float | None = None) -> RolloutScores:
    """Roll ``model`` out from each demo's first sample and compare with that demo; tol [data unit],
    t_max [s] (default: the longer of 120 s and 10× the longest demo)."""
    duration = max(float(t[-1] - t[0]) for t in demos.t)
    dt = float(np.median(np.diff(demos.t[0])))
    t_max = t_max if t_max is not None else max(120.0, 10 * duration)
    runs = rollout(model.f, np.array([x[0] for x in demos.x]), model.target, t_max=t_max, dt=dt, tol=tol)
    err, dtws, ttc, conv = [], [], [], []
    for run, x, t in zip(runs, demos.x, demos.t):
        t_rel = t - t[0]
        q_at = np.array([np.interp(t_rel, run.t, run.q[:, j]) for j in range(x.shape[1])]).T
        err.append(rmse(q_at, x))
        dtws.append(dtw_distance(_until_converged(run, model.target, tol), x))
        ttc.append(time_to_converge(run.t, run.q, model.target, tol))
        conv.append(np.linalg.norm(run.q[-1] - model.target) <= tol)
    return RolloutScores(float(np.mean(conv)), float(np.mean(err)), float(np.mean(dtws)), tuple(ttc), tuple(runs))


def _until_converged(run: Rollout, target, tol) -> np.ndarray:
    d = np.linalg.norm(run.q - target, axis=1)
    inside = np.flatnonzero(d <= tol)
    return run.q[: inside[0] + 1] if len(inside) else run.q
