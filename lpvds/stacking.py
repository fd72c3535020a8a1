"""Several arms as one data set: demos of different tasks side by side (n = 7 × arms)."""

from __future__ import annotations

import numpy as np

from lpvds.data import Demos, from_arrays


def stack_arms(tasks: list[Demos], arms: int, *, offset_s: float = 0.0, seed: int = 0) -> Demos:
    """A (7·arms)-D data set: arm a performs task a mod len(tasks), its demos in a shuffled order
    (so that arms are not copies of each other), each demo of each arm starting a random delay in
    [0, offset_s] seconds late (it waits at its start before, and at its target after: arms that
    do not move in step). Demos are cut to the shortest length."""
    rng = np.random.default_rng(seed)
    n_demos = min(t.n_demos for t in tasks)
    length = min(len(x) for t in tasks for x in t.x)
    dt = float(np.median(np.diff(tasks[0].t[0])))
    shift = int(round(offset_s / dt))
    total = length + shift
    xs, vs, names = [], [], []
    for a in range(arms):
        task = tasks[a % len(tasks)]
        order = rng.permutation(n_demos) if a >= len(tasks) else np.arange(n_demos)
        delays = rng.integers(0, shift + 1, size=n_demos) if shift else np.zeros(n_demos, dtype=int)
        x = np.stack([np.pad(task.x[d][:length], ((k, shift - k), (0, 0)), mode="edge") for d, k in zip(order, delays)])
        v = np.stack([np.pad(task.x_dot[d][:length], ((k, shift - k), (0, 0))) for d, k in zip(order, delays)])
        xs.append(x)
        vs.append(v)
        names += [f"arm{a}.{nm}" for nm in task.names]
    x, v = np.concatenate(xs, axis=2), np.concatenate(vs, axis=2)
    return from_arrays(x, v, t=np.arange(total) * dt, target=x[:, -1].mean(axis=0), names=names,
                       source=f"{arms} arms stacked from " + ", ".join(t.source for t in tasks))
