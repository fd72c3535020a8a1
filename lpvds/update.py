"""Teaching again: what an update of a learned model must solve again, and the demos it learns from.

An update learns from the model's own demos (:mod:`lpvds.lineage`) with some added and some dropped, in
the model's scaling and layout. A subsystem whose data the change leaves as they were keeps its
(A, B, P, D), and with them its LMIs; the others are solved again. "As they were" is measured at the
model's own solution: the velocity error f_i leaves on the samples added and on those dropped, relative
to the subsystem's velocity energy in the model's data,

    change_i = Σ_{added ∪ dropped} w ‖ẋ_i − f_i(x_i, w_i)‖² / Σ_{model's samples} w ‖ẋ_i‖²,

(scaled units, the weights w of the fit). Samples that f_i already fits exactly do not move its least-squares
optimum (their gradient there is 0), so a subsystem with change_i ≤ ``tol`` is kept.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from lpvds import defaults
from lpvds.errors import DataError
from lpvds.lineage import DemoRecord, demo_digest, keep_every

#: the largest change_i (module docstring) for which a subsystem keeps its solution
UPDATE_TOL = defaults.UPDATE_TOL
#: the largest distance [data unit] between the data's attractor and the model's for an update
TARGET_TOL = 0.05


@dataclass(frozen=True)
class SubsystemChange:
    """How much an update changes subsystem ``subsystem``'s data (``change``, module docstring) and
    whether it is solved again."""

    subsystem: int
    change: float
    resolved: bool


@dataclass(frozen=True)
class UpdatePlan:
    """What an update learns from: ``record``, the model's demos kept and those added (at the model's
    density); ``added``, ``dropped``: their labels; ``known``: (index in the data, the model's label) of
    the data's demos the model already has (not added twice); ``changes`` per subsystem; ``tol``."""

    record: DemoRecord
    added: tuple[str, ...]
    dropped: tuple[str, ...]
    known: tuple[tuple[int, str], ...]
    changes: tuple[SubsystemChange, ...]
    tol: float

    @property
    def resolved(self) -> list[int]:
        """The indices of the subsystems solved again."""
        return [c.subsystem for c in self.changes if c.resolved]

    def describe(self) -> list[str]:
        """Lines for the terminal: what changed, and per subsystem whether it is solved again and why."""
        what = []
        if self.added:
            what.append(f"{len(self.added)} demo{'s' if len(self.added) != 1 else ''} added ({', '.join(self.added)})")
        if self.dropped:
            what.append(f"{len(self.dropped)} dropped ({', '.join(self.dropped)})")
        if self.known:
            what.append(f"{len(self.known)} of the data's demo{'s' if len(self.known) != 1 else ''} already in the model")
        lines = [f"update: {'; '.join(what) or 'nothing added or dropped'}; learning from {self.record.n_demos} demos"]
        kept = [c.subsystem for c in self.changes if not c.resolved]
        for c in self.changes:
            if c.resolved:
                lines.append(f"  subsystem {c.subsystem}: solved again (the change leaves {c.change:.3g} of its velocity "
                             f"energy unexplained, > {self.tol:g})")
        if kept:
            worst = max(c.change for c in self.changes if not c.resolved)
            lines.append(f"  subsystem{'s' if len(kept) != 1 else ''} {', '.join(map(str, kept))}: kept with "
                         f"{'their' if len(kept) != 1 else 'its'} (A, B, P, D) (change ≤ {worst:.3g} ≤ {self.tol:g})")
        return lines


def check_compatible(model, demos) -> None:
    """DataError naming the mismatch when ``demos`` (a :class:`lpvds.data.Demos`) cannot update ``model``:
    another number of coordinates, other joints, another robot, another attractor."""
    what = f"{demos.source} cannot update the model"
    if demos.n != model.n:
        raise DataError(f"{what}: the data have {demos.n} coordinates, the model {model.n}")
    if (model.names and demos.names and tuple(demos.names) != tuple(model.names)
            and not (_positional(demos.names) or _positional(model.names))):
        diff = [f"{a} ≠ {b}" for a, b in zip(demos.names, model.names) if a != b]
        raise DataError(f"{what}: other joints ({', '.join(diff[:3])}{', …' if len(diff) > 3 else ''}; "
                        f"the data name them {list(demos.names)[:3]}…, the model {list(model.names)[:3]}…)")
    robot = (model.provenance or {}).get("robot", "")
    if (demos.robot or robot) and demos.robot != robot:
        raise DataError(f"{what}: other robot (the data are of {demos.robot or 'no declared robot'}, "
                        f"the model of {robot or 'no declared robot'})")
    d = float(np.max(np.abs(np.asarray(demos.target, float) - model.target)))
    if not d <= TARGET_TOL:
        raise DataError(f"{what}: other target (the data's attractor is {d:.3g} from the model's, > {TARGET_TOL:g}; "
                        f"an update keeps the model's attractor)")


def _positional(names) -> bool:
    """Whether ``names`` are only positions (raw recordings' columns q_0_, q_1_, ...), not joints' names."""
    return all(re.fullmatch(r"q_\d+_", str(s)) for s in names)


def _labels_after(labels, count: int) -> list[str]:
    """``count`` new labels, the integers after the largest integer label in ``labels``."""
    ints = [int(s) for s in labels if s.lstrip("-").isdigit()]
    start = max(ints, default=-1) + 1
    return [str(start + k) for k in range(count)]


def plan_update(model, added=None, drop=(), *, tol: float = UPDATE_TOL) -> UpdatePlan:
    """The plan for updating ``model`` (with a demo record) by the demos ``added`` (a
    :class:`lpvds.data.Demos` or None) and without the model's demos labelled ``drop``. DataError when
    the model records no demos, the data do not match it (:func:`check_compatible`), a label is not the
    model's, or no demo would be left."""
    record: DemoRecord | None = model.demos
    if record is None:
        raise DataError("the model records no demonstrations (learned by an older lpvds): an update needs them; "
                        "learn it again from its data")
    drop = [str(k) for k in drop]
    unknown = [k for k in drop if k not in record.labels]
    if unknown:
        raise DataError(f"--drop {','.join(unknown)}: the model's demos are {', '.join(record.labels)}")
    known, new = [], []
    if added is not None:
        check_compatible(model, added)
        seen = {dg: lab for lab, dg in zip(record.labels, record.digests)}
        for k, (x, v) in enumerate(zip(added.x, added.x_dot)):
            dg = demo_digest(x, v)
            (known.append((k, seen[dg])) if dg in seen else new.append(k))
    keep = [d for d, lab in enumerate(record.labels) if lab not in drop]
    if not keep and not new:
        raise DataError("the update would leave no demonstration")
    labels = _labels_after(record.labels, len(new))
    s = record.stride
    idx = [keep_every(len(added.x[k]), s) for k in new]
    x_new = [added.x[k][i] for k, i in zip(new, idx)]
    v_new = [added.x_dot[k][i] for k, i in zip(new, idx)]
    combined = DemoRecord(tuple(record.x[d] for d in keep) + tuple(x_new),
                          tuple(record.x_dot[d] for d in keep) + tuple(v_new),
                          tuple(record.t[d] for d in keep) + tuple(np.asarray(added.t[k])[i] for k, i in zip(new, idx)),
                          tuple(record.labels[d] for d in keep) + tuple(labels),
                          tuple(record.digests[d] for d in keep) + tuple(
                              demo_digest(added.x[k], added.x_dot[k]) for k in new),
                          s, record.source if not new else f"{record.source} + {added.source}")
    gone = [d for d in range(record.n_demos) if d not in keep]
    changes = subsystem_changes(model, list(record.x_dot), x_new + [record.x[d] for d in gone],
                                v_new + [record.x_dot[d] for d in gone], tol)
    return UpdatePlan(combined, tuple(labels), tuple(record.labels[d] for d in gone), tuple(known), changes, tol)


def subsystem_changes(model, v_model, x_changed, v_changed, tol: float) -> tuple[SubsystemChange, ...]:
    """change_i (module docstring) of every subsystem of ``model``: v_model, the velocities of the demos it
    was learned from (a list of (T, n) arrays [unit/s]); x_changed, v_changed, the positions and velocities
    of those added or dropped (lists of (T, n) [data unit, unit/s])."""
    sc, lay = model.scaling, model.layout
    w = sc.scale ** 2 / np.mean(sc.scale ** 2)
    vm = sc.velocity_to_scaled(np.concatenate(v_model))
    if x_changed:
        xc, vc = sc.to_scaled(np.concatenate(x_changed)), sc.velocity_to_scaled(np.concatenate(v_changed))
    out = []
    for i, (sub, part) in enumerate(zip(lay.subsystems, model.parts)):
        own, reads = list(sub.owns), list(sub.reads)
        energy = float(np.sum(vm[:, own] ** 2 * w[own]))
        if not x_changed:
            change = 0.0
        else:
            r = vc[:, own] - part.f_scaled(xc[:, own], xc[:, reads])
            unexplained = float(np.sum(r ** 2 * w[own]))
            change = unexplained / energy if energy > 0 else (np.inf if unexplained > 0 else 0.0)
        out.append(SubsystemChange(i, change, bool(change > tol)))
    return tuple(out)
