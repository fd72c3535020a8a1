"""Per-joint plot of demonstrations (red) and DS rollouts from their starts (blue)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_rollouts(model, demos, scores, path: str | Path) -> Path:
    """Write a PNG: one panel per coordinate, q vs time; returns the path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = model.n
    cols = 2 if n > 3 else 1
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 1.9 * rows + 0.6), sharex=True, squeeze=False)
    names = model.names or tuple(f"x{j}" for j in range(n))
    for j, ax in enumerate(axes.ravel()):
        if j >= n:
            ax.axis("off")
            continue
        for d, (x, t) in enumerate(zip(demos.x, demos.t)):
            ax.plot(t - t[0], x[:, j], color="tab:red", lw=1.0, alpha=0.7, label="demonstrations" if d == 0 else None)
        for d, run in enumerate(scores.rollouts):
            ax.plot(run.t, run.q[:, j], color="tab:blue", lw=1.0, ls="--", label="DS rollouts" if d == 0 else None)
        ax.axhline(model.target[j], color="k", lw=0.6, ls=":")
        ax.set_ylabel(names[j])
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(loc="best", fontsize=8)
    state = "certified" if model.certified else "NOT certified"
    fig.suptitle(f"{Path(str(model.provenance.get('source', ''))).name}  ·  {model.layout.name}  ·  {state}  ·  "
                 f"converged {scores.converged:.0%}  ·  DTW {scores.dtw:.3g}", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path
