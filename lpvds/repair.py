"""Repairs for raw kinesthetic recordings, each one reported (never applied silently).

Real joint recordings differ from clean demonstrations: they rest before and after the motion,
some never come to rest, joints sit on a limit for long stretches, some recordings are aborted
after a few samples, and demos of one task end in different configurations. ``repair`` takes
uniformly resampled demos with smoothed velocities and returns the demos it keeps, the attractor,
and one note per repair:

  * a demo with fewer than ``min_samples`` samples (too short to estimate a velocity) is dropped;
  * rest at the start and at the end is trimmed (keeping ``keep_rest_s`` of it);
  * a demo that never comes to rest is cut where it comes closest to the attractor;
  * samples where a joint rests on a limit are left out of the training data (their zero velocity
    is the limit's, not the motion's), with the stretch named. Limits are the robot's, given as
    ``q_min``/``q_max`` (``robot="panda"``: the Panda's below); without them none are applied and
    the notes say so: the Panda's limits are never assumed for data that does not say it is a Panda;
  * the attractor is the given one, or the mean final configuration of the demos that come to
    rest (of all, when none does; a coordinate that no demo moves keeps its value exactly);
  * a demo that ends away from the attractor (the elbow of a redundant arm elsewhere, a stop short
    of it; one that never comes to rest: its closest approach) is kept, never bent: the rest of its
    way to the attractor is joined to it as a tail (``join_tail``), a quintic from its last moving
    sample (matching its position and velocity) to the attractor at rest, sampled at the demo's
    step, brisk (its speed at most ``tail_speed`` × the demo's peak) and at least ``tail_min_s``
    long; each tail is noted with its length. Only demos too short for a velocity, or that never
    move, are dropped (with the reason; the attractor is then taken again from the others).

The tolerance is one number, ``end_tolerance`` × the extent of the recordings as loaded (after the
rest is trimmed, before any cut), returned with the demos so that validation uses the same one.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from lpvds.errors import DataError
from lpvds.limits import joint_limits


#: a tail's peak speed, as a fraction of its demo's peak speed (brisk, never faster than the demo)
TAIL_SPEED = 0.5
#: the shortest tail [s]
TAIL_MIN_S = 0.3


class Repaired(NamedTuple):
    """What ``repair`` returns.

    x, x_dot, t: lists of the kept demos' arrays; target (n,): the attractor; notes: one per repair;
    extent: norm of the per-joint range of the recordings as loaded [rad]; tolerance: the largest
    distance [rad] of a kept demo's end from the attractor (end_tolerance × extent); kept: the
    labels of the kept demos in order; dropped: label -> reason of every demo dropped; tails: label -> the
    duration [s] of the tail that joins that kept demo to the attractor (demos that end at it have none)."""

    x: list
    x_dot: list
    t: list
    target: np.ndarray
    notes: list
    extent: float
    tolerance: float
    kept: list
    dropped: dict
    tails: dict = {}


def _rest_mask(v: np.ndarray, speed: float) -> np.ndarray:
    return np.linalg.norm(v, axis=1) < speed


def repair(xs, vs, ts, *, source: str, target=None, q_min=None, q_max=None, robot: str | None = None,
           labels=None, files=None, dropped=None, names=None, rest_speed: float = 0.02, keep_rest_s: float = 0.2,
           limit_margin: float = 1e-3, limit_min_s: float = 0.1, end_tolerance: float = 0.05,
           min_samples: int = 5, join_above: float = 0.1, tail_speed: float = TAIL_SPEED,
           tail_min_s: float = TAIL_MIN_S) -> Repaired:
    """Repair raw recordings (see the module docstring).

    Parameters
    ----------
    xs, vs : lists of arrays of shape (T_d, n)
        Positions [rad] and velocities [rad/s], uniformly sampled.
    ts : list of arrays of shape (T_d,)
        Time [s].
    source : str
        Named in every error.
    target : array of shape (n,), optional
        The attractor; default: the mean final configuration of the demos that come to rest.
    q_min, q_max : arrays of shape (n,), optional
        Joint limits [rad]; ``robot`` names whose they are ("panda" alone gives the Panda's).
    labels : list of str, optional
        How the notes call each demo (default its index); files: label -> file name, for the
        summary; dropped: label -> reason of demos the caller already dropped (for the summary).
    names : list of str, optional
        Joint names for the notes (e.g. the CSV columns).
    rest_speed [rad/s], keep_rest_s [s], limit_margin [rad], limit_min_s [s]
        A sample rests when its speed is below rest_speed; keep_rest_s of each rest is kept; a joint
        rests on a limit within limit_margin of it, slower than rest_speed, for limit_min_s or longer.
    end_tolerance : float
        Every kept demo ends within end_tolerance × extent of the attractor (its tail's end is on it).
    min_samples : int
        Fewer samples than this (before or after the repairs) and a demo is dropped.
    join_above, tail_speed, tail_min_s : float
        A demo ending (or, never at rest, coming closest) farther than join_above × the end tolerance
        from the attractor is joined to it by a tail (`join_tail`) whose speed stays within tail_speed ×
        the demo's peak speed, at least tail_min_s [s] long.

    Raises
    ------
    DataError
        When no demo survives, or the limits or target do not fit the data.
    """
    notes: list[str] = []
    n = xs[0].shape[1]
    labels = [str(d) for d in range(len(xs))] if labels is None else [str(s) for s in labels]
    files = dict(files or {})
    names = list(names) if names is not None else [f"q_{j}_" for j in range(n)]
    dropped = dict(dropped or {})
    q_min, q_max, limits_note = joint_limits(n, q_min=q_min, q_max=q_max, robot=robot, source=source)
    notes.append(limits_note)

    def drop(i, reason):
        notes.append(f"demo {labels[i]}: {reason}: dropped")
        dropped[labels[i]] = reason

    kept = []   # [index, x, v, t, stops, on_limit]
    for d, (x, v, t) in enumerate(zip(xs, vs, ts)):
        if len(x) < min_samples:
            drop(d, f"{len(x)} sample(s), too few to estimate a velocity (need {min_samples})")
            continue
        step = float(np.median(np.diff(t)))
        keep = int(round(keep_rest_s / step))
        moving = np.flatnonzero(~_rest_mask(v, rest_speed))
        if len(moving) == 0:
            drop(d, f"never moves faster than {rest_speed} rad/s")
            continue
        first, last = max(0, moving[0] - keep), min(len(x) - 1, moving[-1] + keep)
        stops = moving[-1] + 1 < len(x) and _rest_mask(v[moving[-1] + 1:], rest_speed).all()
        if first > 0:
            notes.append(f"demo {labels[d]}: {t[first] - t[0]:.2f} s of rest at the start trimmed")
        if stops and last < len(x) - 1:
            notes.append(f"demo {labels[d]}: {t[-1] - t[last]:.2f} s of rest at the end trimmed")
        sl = slice(first, last + 1)
        x, v, t = x[sl], v[sl], t[sl] - t[first]
        if len(x) < min_samples:
            drop(d, f"{len(x)} sample(s) after trimming the rest, too few to estimate a velocity (need {min_samples})")
            continue
        on_limit = None
        if q_min is not None:
            at_limit = (x <= q_min + limit_margin) | (x >= q_max - limit_margin)
            on_limit = at_limit & (np.abs(v) < rest_speed)   # resting there, not passing through
        kept.append([d, x, v, t, stops, on_limit])
    if q_min is not None and kept:
        allx = np.concatenate([k[1] for k in kept])
        outside = (allx < q_min - limit_margin) | (allx > q_max + limit_margin)
        for j in np.flatnonzero(outside.any(axis=0)):
            worst = float(max(np.max(q_min[j] - allx[:, j]), np.max(allx[:, j] - q_max[j])))
            notes.append(f"warning: joint {j + 1} ({names[j]}) is outside the limits [{q_min[j]:.4g}, {q_max[j]:.4g}] "
                         f"rad in {outside[:, j].mean():.0%} of the samples (by up to {worst:.3g} rad): are these "
                         f"the recorded robot's limits?")
    if not kept:
        raise _error(f"{source}: no demo moves: nothing to learn from" + _summary(dropped, labels, files, 0), notes)

    extent = float(np.linalg.norm(np.ptp(np.concatenate([k[1] for k in kept]), axis=0)))
    tol = end_tolerance * extent
    notes.append(f"end tolerance: {tol:.3g} rad (= {end_tolerance} x extent {extent:.3g} rad of the recordings "
                 f"after trimming), for the repair and the validation alike")
    if target is not None:
        target = np.asarray(target, dtype=float).reshape(-1)
        if target.shape != (n,):
            raise _error(f"{source}: field 'target': the given attractor has {target.size} values, the data {n}", notes)

    def limit_drop(x, t, on_limit):
        """Mask of the samples left out for resting on a limit, and the stretches (j, a, b)."""
        mask, stretches = np.zeros(len(x), dtype=bool), []
        if on_limit is None:
            return mask, stretches
        step = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
        for j in np.flatnonzero(on_limit.any(axis=0)):
            for a, b in _runs(on_limit[:, j]):
                if (b - a) * step >= limit_min_s:
                    mask[a:b] = True
                    stretches.append((j, a, b))
        mask[-1] = False  # the final sample anchors the demo at the attractor
        return mask, stretches

    active = list(range(len(kept)))
    recomputed = []
    while True:   # only demos too short for a velocity are dropped here (then the mean end is taken again)
        goal = target if target is not None else _attractor([kept[i] for i in active])
        if target is None:   # a coordinate no demo moves keeps its value exactly (the mean of equal values may not)
            allx = np.concatenate([kept[i][1] for i in active])
            still = np.ptp(allx, axis=0) == 0
            goal = np.where(still, allx[0], goal)
        cuts, gaps, left = {}, {}, {}
        for i in active:
            _, x, v, t, stops, on_limit = kept[i]
            j = len(x) - 1 if stops else int(np.argmin(np.linalg.norm(x - goal, axis=1)))
            gaps[i] = float(np.linalg.norm(x[j] - goal))
            if gaps[i] > join_above * tol and stops:   # the tail starts where the demo last moved
                j = int(np.flatnonzero(~_rest_mask(v, rest_speed))[-1])
            cuts[i] = j
            mask, _ = limit_drop(x[:j + 1], t[:j + 1], None if on_limit is None else on_limit[:j + 1])
            left[i] = j + 1 - int(mask.sum())
        short = [i for i in active if left[i] < min_samples]
        if not short:
            break
        for i in (short if target is not None else short[:1]):
            drop(kept[i][0], f"{left[i]} sample(s) left after the repairs, too few to estimate a velocity "
                             f"(need {min_samples})")
            recomputed.append(labels[kept[i][0]])
            active.remove(i)
        if not active:
            raise _error(f"{source}: every demo was dropped (see the notes): " + "; ".join(notes[-3:])
                         + _summary(dropped, labels, files, 0), notes)

    if target is not None:
        notes.append("attractor: the one given")
    else:
        resting = [i for i in active if kept[i][4]]
        ends = np.array([kept[i][1][-1] for i in (resting or active)])
        spread = float(np.max(np.linalg.norm(ends - goal, axis=1)))
        what = "that come to rest" if resting else "(none comes to rest: their last samples)"
        again = (f"; recomputed after dropping demo(s) {', '.join(recomputed)}, {len(recomputed) + 1} passes"
                 if recomputed else "")
        notes.append(f"attractor: mean final configuration of {len(ends)} demo(s) {what} (farthest end "
                     f"{spread:.3g} rad from it{again})")
    target = goal

    out_x, out_v, out_t, out_labels, tails = [], [], [], [], {}
    for i in active:
        d, x, v, t, stops, on_limit = kept[i]
        j = cuts[i]
        if not stops:
            notes.append(f"demo {labels[d]}: never comes to rest (final speed {np.linalg.norm(v[-1]):.2f} rad/s): "
                         f"cut at its closest approach to the attractor, t = {t[j]:.2f} s "
                         f"({gaps[i]:.3g} rad from it)")
        peak = float(np.max(np.linalg.norm(v, axis=1)))
        rest_left = len(x) - 1 - j if stops else 0
        x, v, t = x[:j + 1], v[:j + 1], t[:j + 1]
        mask, stretches = limit_drop(x, t, None if on_limit is None else on_limit[:j + 1])
        step = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
        for jj, a, b in stretches:
            side = "upper" if x[a, jj] >= q_max[jj] - limit_margin else "lower"
            lim = q_max[jj] if side == "upper" else q_min[jj]
            notes.append(f"demo {labels[d]}: joint {jj + 1} rests on its {side} limit ({names[jj]} = {lim:.4g} rad) "
                         f"for {(b - a) * step:.2f} s (t = {t[a]:.2f}-{t[b - 1]:.2f} s): those samples left out")
        x, v, t = x[~mask], v[~mask], t[~mask]
        if gaps[i] > join_above * tol:   # the rest of its way to the attractor: a brisk, smooth tail
            tx, tv, tt = join_tail(x[-1], v[-1], target, t[-1], step, tail_speed * peak, tail_min_s)
            how = "it" if stops else "its closest approach"
            notes.append(f"demo {labels[d]}: {how} ends {gaps[i]:.3g} rad from the attractor: joined to it by a "
                         f"{tt[-1] - t[-1]:.2f} s tail (quintic from its {'last moving ' if rest_left else 'last '}"
                         f"sample, peak {np.max(np.linalg.norm(tv, axis=1)):.2g} rad/s, the demo's {peak:.2g})")
            tails[labels[d]] = float(tt[-1] - t[-1])
            x, v, t = np.vstack([x, tx]), np.vstack([v, tv]), np.r_[t, tt]
        out_x.append(x)
        out_v.append(v)
        out_t.append(t)
        out_labels.append(labels[d])
    if q_min is not None:
        below, above = target < q_min, target > q_max
        near = (target < q_min + limit_margin) | (target > q_max - limit_margin)
        if (below | above).any():
            j = int(np.flatnonzero(below | above)[0])
            notes.append(f"warning: the attractor is outside the joint limits ({names[j]} = {target[j]:.4g} rad, "
                         f"limits [{q_min[j]:.4g}, {q_max[j]:.4g}])")
        elif near.any():
            notes.append("warning: the attractor is on a joint limit")
    summary = _summary(dropped, labels, files, len(out_x)).lstrip("; ")
    if tails:
        summary = summary.replace(" demos", f" demos ({len(tails)} joined to the attractor by a tail)", 1)
    notes.append(summary)
    return Repaired(out_x, out_v, out_t, target, notes, extent, tol, out_labels, dropped, tails)


def join_tail(p0: np.ndarray, v0: np.ndarray, goal: np.ndarray, t0: float, step: float, speed: float,
              min_s: float = TAIL_MIN_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A demo's remaining way from its last sample (position p0, velocity v0, time t0) to the attractor goal:
    the quintic that matches p0 and v0 (zero acceleration) and ends at goal at rest, sampled every ``step``
    [s] after t0. Its duration (a whole number of steps, at least ``min_s``) is the least that keeps its
    speed at most ``speed`` [rad/s] (or |v0|, when that is more): the minimum-jerk peak 1.875 d / T for a
    distance d, lengthened while the v0 term makes it faster. Returns (x (N, n), x_dot (N, n), t (N,)), the
    last sample at goal exactly with zero velocity."""
    d = np.asarray(goal, float) - p0
    v0 = np.asarray(v0, float)
    cap = max(speed, float(np.linalg.norm(v0))) * (1 + 1e-9)
    T = max(min_s, 1.875 * float(np.linalg.norm(d)) / max(speed, 1e-12))
    for _ in range(60):
        N = max(2, int(np.ceil(T / step - 1e-9)))
        s = np.arange(1, N + 1) / N
        dh1 = 1 - 18 * s ** 2 + 32 * s ** 3 - 15 * s ** 4           # d/ds of s - 6s³ + 8s⁴ - 3s⁵ (v0's term)
        dh2 = 30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4               # d/ds of 10s³ - 15s⁴ + 6s⁵ (d's term)
        vel = dh1[:, None] * v0 + dh2[:, None] * d / (N * step)
        if np.max(np.linalg.norm(vel, axis=1)) <= cap:
            break
        T = 1.2 * N * step
    T = N * step
    h1 = T * (s - 6 * s ** 3 + 8 * s ** 4 - 3 * s ** 5)
    h2 = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    x = p0 + h1[:, None] * v0 + h2[:, None] * d
    x[-1], vel[-1] = goal, 0.0
    return x, vel, t0 + np.arange(1, N + 1) * step


def _error(msg: str, notes: list) -> DataError:
    """A DataError that carries the notes so far (``.notes``), for the caller to print before it."""
    e = DataError(msg)
    e.notes = tuple(notes)
    return e


def _attractor(kept) -> np.ndarray:
    """Mean final configuration of the demos that come to rest (of all, when none does)."""
    resting = [k for k in kept if k[4]]
    return np.mean([k[1][-1] for k in (resting or kept)], axis=0)


def _summary(dropped: dict, labels, files: dict, n_kept: int) -> str:
    """'; kept k of D demos; dropped: demo 3 (d3.csv): reason, ...'"""
    total = n_kept + len(dropped)
    parts = [f"demo {lab}" + (f" ({files[lab]})" if files.get(lab) else "") + f": {why}" for lab, why in dropped.items()]
    return f"; kept {n_kept} of {total} demos" + (f"; dropped {len(dropped)}: " + "; ".join(parts) if parts else "")


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index pairs of the True stretches of a boolean array."""
    edges = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))
