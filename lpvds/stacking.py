"""Several arms as one data set: demos of different tasks side by side (n = 7 × arms)."""

from __future__ import annotations

import numpy as np

from lpvds.data import Demos, from_arrays


def stack_arms(tasks: list[Demos], arms: int, *, seed: int = 0) -> Demos:
    """A (7·arms)-D data set: arm a performs task a mod len(tasks), its demos in a shuffled order
    (so that arms are not copies of each other). Demos are cut to the shortest length."""
    rng = np.random.default_rng(seed)
    n_demos = min(t.n_demos for t in tasks)
    length = min(len(x) for t in tasks for x in t.x)
    xs, vs, names = [], [], []
    for a in range(arms):
        task = tasks[a % len(tasks)]
        order = rng.permutation(n_demos) if a >= len(tasks) else np.arange(n_demos)
        xs.append(np.stack([task.x[d][:length] for d in order]))
        vs.append(np.stack([task.x_dot[d][:length] for d in order]))
        names += [f"arm{a}.{nm}" for nm in task.names]
    x, v = np.concatenate(xs, axis=2), np.concatenate(vs, axis=2)
    target = x[:, -1].mean(axis=0)
    return from_arrays(x, v, t=tasks[0].t[0][:length], target=target, names=names,
                       source=f"{arms} arms stacked from " + ", ".join(t.source for t in tasks))
