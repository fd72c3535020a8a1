"""Repairs for raw kinesthetic recordings, each one reported (never applied silently).

Real joint recordings differ from clean demonstrations: they rest before and after the motion,
some never come to rest, joints sit on a limit for long stretches, and demos of one task end in
different configurations. ``repair`` takes uniformly resampled demos with smoothed velocities and
returns the demos it keeps, the attractor, and one note per repair:

  * rest at the start and at the end is trimmed (keeping ``keep_rest_s`` of it);
  * a demo that never comes to rest is cut where it comes closest to the attractor;
  * samples where a joint rests on a limit are left out of the training data (their zero velocity
    is the limit's, not the motion's), with the stretch named;
  * the attractor is the given one, or the mean final configuration of the demos that come to
    rest; a demo that still ends far from it is dropped with its distance, never bent to fit.
"""

from __future__ import annotations

import numpy as np

from lpvds.errors import DataError

#: Franka Panda joint limits [rad] (the URDF of example-robot-data), for 7-joint recordings
PANDA_Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
PANDA_Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])


def _rest_mask(v: np.ndarray, speed: float) -> np.ndarray:
    return np.linalg.norm(v, axis=1) < speed


def repair(xs, vs, ts, *, source: str, target=None, q_min=None, q_max=None, rest_speed: float = 0.02,
           keep_rest_s: float = 0.2, limit_margin: float = 1e-3, limit_min_s: float = 0.1,
           end_tolerance: float = 0.05):
    """xs, vs: lists of (T_d, n) positions [rad] and velocities [rad/s]; ts: (T_d,) [s].

    Returns (xs, vs, ts, target, notes). Raises DataError when no demo survives."""
    notes: list[str] = []
    n = xs[0].shape[1]
    if q_min is None and n == 7:
        q_min, q_max = PANDA_Q_MIN, PANDA_Q_MAX
    kept = []
    for d, (x, v, t) in enumerate(zip(xs, vs, ts)):
        step = float(np.median(np.diff(t)))
        keep = int(round(keep_rest_s / step))
        moving = np.flatnonzero(~_rest_mask(v, rest_speed))
        if len(moving) == 0:
            notes.append(f"demo {d}: never moves faster than {rest_speed} rad/s: dropped")
            continue
        first, last = max(0, moving[0] - keep), min(len(x) - 1, moving[-1] + keep)
        stops = moving[-1] + 1 < len(x) and _rest_mask(v[moving[-1] + 1:], rest_speed).all()
        if first > 0:
            notes.append(f"demo {d}: {t[first] - t[0]:.2f} s of rest at the start trimmed")
        if stops and last < len(x) - 1:
            notes.append(f"demo {d}: {t[-1] - t[last]:.2f} s of rest at the end trimmed")
        sl = slice(first, last + 1)
        kept.append([d, x[sl], v[sl], t[sl] - t[first], stops])
    if not kept:
        raise DataError(f"{source}: no demo moves: nothing to learn from")

    resting = [k for k in kept if k[4]]
    if target is not None:
        target = np.asarray(target, dtype=float)
        if target.shape != (n,):
            raise DataError(f"{source}: field 'target': the given attractor has {target.size} values, the data {n}")
        notes.append("attractor: the one given")
    else:
        ends = np.array([k[1][-1] for k in (resting or kept)])
        target = ends.mean(axis=0)
        spread = float(np.max(np.linalg.norm(ends - target, axis=1)))
        notes.append(f"attractor: mean final configuration of {len(ends)} demo(s) that come to rest "
                     f"(farthest end {spread:.3g} rad from it)")
    extent = float(np.linalg.norm(np.ptp(np.concatenate([k[1] for k in kept]), axis=0)))

    out_x, out_v, out_t = [], [], []
    for d, x, v, t, stops in kept:
        if not stops:
            j = int(np.argmin(np.linalg.norm(x - target, axis=1)))
            notes.append(f"demo {d}: never comes to rest (final speed {np.linalg.norm(v[-1]):.2f} rad/s): "
                         f"cut at its closest approach to the attractor, t = {t[j]:.2f} s")
            x, v, t = x[:j + 1], v[:j + 1], t[:j + 1]
        gap = float(np.linalg.norm(x[-1] - target))
        if gap > end_tolerance * extent:
            notes.append(f"demo {d}: ends {gap:.3g} rad from the attractor (tolerance {end_tolerance * extent:.3g}): "
                         f"dropped; learn it separately or give the attractor")
            continue
        if q_min is not None:
            at_limit = (x <= q_min + limit_margin) | (x >= q_max - limit_margin)
            on_limit = at_limit & (np.abs(v) < rest_speed)   # resting there, not passing through
            step = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
            drop = np.zeros(len(x), dtype=bool)
            for j in np.flatnonzero(on_limit.any(axis=0)):
                runs = _runs(on_limit[:, j])
                for a, b in runs:
                    if (b - a) * step >= limit_min_s:
                        drop[a:b] = True
                        side = "upper" if x[a, j] >= q_max[j] - limit_margin else "lower"
                        notes.append(f"demo {d}: joint {j + 1} rests on its {side} limit for {(b - a) * step:.2f} s "
                                     f"(t = {t[a]:.2f}-{t[b - 1]:.2f} s): those samples left out")
            drop[-1] = False  # the final sample anchors the demo at the attractor
            x, v, t = x[~drop], v[~drop], t[~drop]
        out_x.append(x)
        out_v.append(v)
        out_t.append(t)
    if not out_x:
        raise DataError(f"{source}: every demo was dropped (see the notes): " + "; ".join(notes[-3:]))
    if q_min is not None and ((target < q_min + limit_margin) | (target > q_max - limit_margin)).any():
        notes.append("warning: the attractor is on a joint limit")
    return out_x, out_v, out_t, target, notes


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index pairs of the True stretches of a boolean array."""
    edges = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))
