"""Per-joint plot of demonstrations (red) and DS rollouts from their starts (blue); in 2-D, the
field's streamlines over the demonstrations (:func:`plot_field_2d`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lpvds.atomic import atomic_path


def coordinate_unit(demos) -> str:
    """The unit of the demos' coordinates for axis labels: mm for LASA ``.mat`` files, rad otherwise
    (joint positions, as every other loader reads them)."""
    return "mm" if str(demos.source).lower().endswith(".mat") else "rad"


def coordinate_label(names, j: int) -> str:
    """Axis name of coordinate j (0-based): the data's own name (panda_joint1 ...), else "joint j + 1"
    (numbered 1..n, as Franka's documentation numbers the Panda's joints)."""
    return names[j] if names and j < len(names) else f"joint {j + 1}"


def plot_rollouts(model, demos, scores, path: str | Path) -> Path:
    """Write a PNG: one panel per coordinate, q [rad] vs time [s] (2-D: :func:`plot_field_2d`); returns the path."""
    if model.n == 2:
        return plot_field_2d(model, demos, scores, path)
    return _save_png(rollout_figure(model, demos, scores), path)


def rollout_figure(model, demos, scores):
    """The figure of :func:`plot_rollouts` (n != 2): every panel has its unit and its time ticks (each
    column's lowest panel its time label); one legend for the figure (demonstrations, DS rollouts,
    target) at the bottom, apart from the title."""
    from matplotlib.figure import Figure   # no pyplot: no global state, no GUI backend

    n = model.n
    cols = 2 if n > 3 else 1
    rows = int(np.ceil(n / cols))
    unit = coordinate_unit(demos)
    fig = Figure(figsize=(6 * cols, 1.9 * rows + 1.0), layout="constrained")
    axes = fig.subplots(rows, cols, sharex=True, squeeze=False)
    names = model.names or demos.names
    for j, ax in enumerate(axes.ravel()):
        if j >= n:
            ax.axis("off")
            continue
        for d, (x, t) in enumerate(zip(demos.x, demos.t)):
            ax.plot(t - t[0], x[:, j], color="tab:red", lw=1.0, alpha=0.7, label="demonstrations" if d == 0 else None)
        for d, run in enumerate(scores.rollouts):
            ax.plot(run.t, run.q[:, j], color="tab:blue", lw=1.0, ls="--", label="DS rollouts" if d == 0 else None)
        ax.axhline(model.target[j], color="k", lw=0.8, ls=":", label="target")
        ax.set_ylabel(f"{coordinate_label(names, j)} [{unit}]", fontsize=8)
        ax.grid(alpha=0.3)
        ax.tick_params(labelbottom=True, labelsize=7)   # time ticks on every panel, every column
    for c in range(cols):  # the lowest panel in use of each column names the time axis
        used = [r for r in range(rows) if r * cols + c < n]
        if used:
            axes[used[-1], c].set_xlabel("time [s]")
    state = "certified" if model.certified else "NOT certified"
    fig.suptitle(f"{Path(str(model.provenance.get('source', ''))).name}  ·  {model.layout.name}  ·  {state}  ·  "
                 f"converged {scores.converged:.0%}  ·  DTW {scores.dtw:.3g} {unit}", fontsize=10)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=8, frameon=False)
    return fig


# -- 2-D: the field's streamlines over the demonstrations ------------------------------------------

@dataclass(frozen=True)
class FieldPlot:
    """What :func:`draw_field_2d` drew on one axes.

    xs (G,), ys (H,): the grid [unit]; u, v (H, G): the field ẋ = f(x) on it [unit/s];
    streamlines: matplotlib's StreamplotSet (``.lines`` a LineCollection whose segments follow f);
    demo_lines, rollout_lines: one Line2D per demo / rollout; target: the target's marker.
    """

    xs: np.ndarray
    ys: np.ndarray
    u: np.ndarray
    v: np.ndarray
    streamlines: object
    demo_lines: tuple
    rollout_lines: tuple
    target: object


def field_grid(model, demos, *, margin: float = 0.15, points: int = 60):
    """A grid covering the demos and the target with ``margin`` × their extent on every side.

    Returns xs (points,), ys (points,) [unit] and u, v (points, points) [unit/s], u[i, j] = f(xs[j], ys[i])."""
    pts = np.concatenate([*demos.x, np.asarray(model.target, dtype=float)[None, :]])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = margin * max(float(np.max(hi - lo)), 1e-9)
    xs, ys = (np.linspace(lo[k] - pad, hi[k] + pad, points) for k in range(2))
    gx, gy = np.meshgrid(xs, ys)
    f = np.asarray(model.f(np.column_stack([gx.ravel(), gy.ravel()])), dtype=float)
    return xs, ys, f[:, 0].reshape(gx.shape), f[:, 1].reshape(gx.shape)


def data_unit(demos) -> str:
    """The unit of the demos' coordinates for axis labels: mm for LASA ``.mat`` files."""
    return "mm" if str(demos.source).lower().endswith(".mat") else "data unit"


def draw_field_2d(ax, model, demos, scores=None, *, unit: str | None = None, title: str | None = None,
                  legend: bool = True) -> FieldPlot:
    """Streamlines of the model's field over the demonstrations (red), the DS rollouts from their
    starts (blue, dashed, when ``scores`` carries them) and the target (black star), on ``ax``."""
    if model.n != 2 or demos.n != 2:
        raise ValueError(f"a streamline plot needs 2-D data and model, got {demos.n}-D and {model.n}-D")
    unit = unit or data_unit(demos)
    xs, ys, u, v = field_grid(model, demos)
    speed = np.hypot(u, v)
    width = 0.4 + 1.2 * speed / max(float(speed.max()), 1e-12)
    # the orbits are drawn from the field's direction (σ only re-times them): streamplot's interpolation
    # between grid points then does not bend a line towards where the field is faster
    unit_u, unit_v = (np.divide(c, speed, out=np.zeros_like(c), where=speed > 0) for c in (u, v))
    stream = ax.streamplot(xs, ys, unit_u, unit_v, density=1.0, color="0.55", linewidth=width, arrowsize=0.9,
                           broken_streamlines=True, zorder=1)
    stream.lines.set_label("streamlines of the DS")
    demo_lines = tuple(ax.plot(x[:, 0], x[:, 1], color="tab:red", lw=1.4, zorder=2,
                               label="demonstrations" if d == 0 else None)[0]
                       for d, x in enumerate(demos.x))
    runs = scores.rollouts if scores is not None else ()
    rollout_lines = tuple(ax.plot(r.q[:, 0], r.q[:, 1], color="tab:blue", lw=1.2, ls="--", zorder=3,
                                  label="DS rollouts" if d == 0 else None)[0]
                          for d, r in enumerate(runs))
    starts = np.array([x[0] for x in demos.x])
    ax.plot(starts[:, 0], starts[:, 1], "o", ms=3.5, color="tab:red", zorder=4)
    target = ax.plot(*np.asarray(model.target, dtype=float), marker="*", ms=13, color="k", ls="none",
                     zorder=5, label="target")[0]
    names = model.names if model.names and len(model.names) == 2 else ("x", "y")
    ax.set_xlabel(f"{names[0]} [{unit}]")
    ax.set_ylabel(f"{names[1]} [{unit}]")
    ax.set_xlim(xs[0], xs[-1])
    ax.set_ylim(ys[0], ys[-1])
    ax.set_aspect("equal", adjustable="box")
    if title:
        ax.set_title(title, fontsize=9)
    if legend:
        ax.legend(loc="best", fontsize=7, framealpha=0.8)
    return FieldPlot(xs, ys, u, v, stream, demo_lines, rollout_lines, target)


def field_title(model, scores=None, unit: str = "") -> str:
    """A panel title: layout, certified or not, and with ``scores`` the converged fraction and DTW [unit]."""
    state = "certified" if model.certified else "NOT certified"
    text = f"{model.layout.name} · {state}"
    if scores is not None:
        text += f" · converged {scores.converged:.0%} · DTW {scores.dtw:.3g} {unit}".rstrip()
    return text


def plot_fields_2d(panels, demos, path: str | Path, *, unit: str | None = None,
                   suptitle: str | None = None) -> tuple[Path, list[FieldPlot]]:
    """Write a PNG with one streamline panel per (title, model, scores) in ``panels``; returns the
    path and what each panel drew."""
    from matplotlib.figure import Figure   # no pyplot: no global state, no GUI backend

    unit = unit or data_unit(demos)
    pts = np.concatenate([*demos.x, np.asarray(panels[0][1].target, dtype=float)[None, :]])
    aspect = float(np.clip(np.ptp(pts[:, 1]) / max(float(np.ptp(pts[:, 0])), 1e-9), 0.4, 1.6))
    fig = Figure(figsize=(5.2 * len(panels), 4.6 * aspect + 1.4))   # panels about the data's shape
    axes = np.atleast_1d(fig.subplots(1, len(panels), squeeze=False)[0])
    drawn = [draw_field_2d(ax, model, demos, scores, unit=unit,
                           title=title or field_title(model, scores, unit), legend=(i == 0))
             for i, (ax, (title, model, scores)) in enumerate(zip(axes, panels))]
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    return _save_png(fig, path), drawn


def plot_field_2d(model, demos, scores, path: str | Path, *, unit: str | None = None) -> Path:
    """Write a PNG: the field's streamlines over the demonstrations, rollouts and target; returns the path."""
    name = Path(str(model.provenance.get("source", "") or demos.source)).name
    unit = unit or data_unit(demos)
    return plot_fields_2d([(f"{name} · {field_title(model, scores, unit)}", model, scores)], demos, path,
                          unit=unit)[0]


def _save_png(fig, path: str | Path) -> Path:
    """Save atomically: a temporary file next to ``path``, then renamed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format=path.suffix.lstrip(".") or "png")
    return path
