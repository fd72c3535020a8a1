"""Side-by-side benchmark rows: compositional vs monolithic vs the least-squares floor, by n.

Data sets: by dimension (``lpvds bench --n``), n = 7 is the openbox example and n = 7·a stacks a
arms (``lpvds.stacking``) doing the given tasks, in twice as many sessions as a task has demos, each
arm starting each session up to 2 s late (arms that do not move in step); by file (``lpvds bench
--data FILE`` without --n), each file at its own n (a Baxter or G1 data set of ``lpvds demos``, a
recording folder). Layouts: per-joint up to 7 coordinates; above, per-arm (each arm a subsystem)
for a multiple of 7; and whatever else ``layouts`` names (e.g. auto, the default). makespan_s is the
critical path with one worker per subsystem: data + the slowest subsystem set-up + Σ over rounds
of the slowest subsystem solve + composition + check (for monolithic, makespan = wall).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from lpvds.data import Demos
from lpvds.evaluation import score_rollouts
from lpvds.layout import Layout, per_arm
from lpvds.learner import LPVDS
from lpvds.stacking import stack_arms

#: a row's keys: fit_rel_error is the model's (σ f), fit_rel_error_f that of f alone; time_ratio the worst
#: rollout's time to converge over its demo's as the speed factor measured it (None without one); time_to_target
#: the worst rollout's time to within 1e-3 of the attractor over its demo's duration; peak_ratio the fastest
#: rollout's peak speed over the demonstrated peak
COLUMNS = ("data", "n", "layout", "method", "K", "fit_rel_error", "fit_rel_error_f", "time_ratio", "time_to_target",
           "peak_ratio", "rmse", "dtw", "certified", "margin", "wall_s", "makespan_s", "workers")


OFFSET_S = 2.0


def dataset(tasks: list[Demos], n: int) -> Demos:
    """The n-D data set (n a multiple of 7): the first task at n = 7, else n / 7 stacked arms, each
    up to OFFSET_S [s] late."""
    if n % 7:
        raise ValueError(f"n must be a multiple of 7 (arms of a Panda), got {n}")
    if n == 7:
        return tasks[0]
    return stack_arms(tasks, n // 7, offset_s=OFFSET_S, n_demos=2 * min(t.n_demos for t in tasks))


def layouts_for(n: int, extra: tuple[str, ...] = ("auto",)) -> list[Layout | str]:
    """Compositional layouts at n: per-joint (the paper's) up to one arm, per-arm for a multiple of 7
    above it, then ``extra`` (e.g. auto, the default layout)."""
    base: list[Layout | str] = ["per-joint"] if n <= 7 else ([per_arm(n)] if n % 7 == 0 else [])
    return base + [e for e in extra if e not in base]


def series(row: dict) -> str:
    """The curve a row belongs to: its method, with the layout when it is not the method's default."""
    default = row["layout"] in ("per-joint", "per-arm", "monolithic")
    return row["method"] if default else f"{row['method']} ({row['layout']})"


def run_row(demos: Demos, name: str, layout, method: str, *, workers: int = 1) -> dict:
    """Learn ``demos`` with one layout and method and score its rollouts: one row of COLUMNS
    (rmse, dtw [data unit]; wall_s, makespan_s [s])."""
    t0 = time.perf_counter()
    est = LPVDS(layout, method).fit_demos(demos)
    wall = time.perf_counter() - t0
    tm = est.timings_
    if method == "compositional":
        setup = max(est.setup_s_) if est.setup_s_ else tm.mixtures_s
        solves = sum(max(r.solve_s) for r in est.rounds_)
        makespan = tm.data_s + setup + solves + tm.composition_s + tm.check_s
    else:
        makespan = wall
    scores = score_rollouts(est.model_, demos)
    return {"data": name, "n": est.model_.n, "layout": est.layout_.name, "method": method,
            "K": max(p.mixture.n_components for p in est.model_.parts), "fit_rel_error": est.fit_rel_error_,
            "fit_rel_error_f": est.fit_rel_error_lpv_,
            "time_ratio": None if est.speed_fit_ is None else float(est.speed_fit_.summary()["ratio_after"]),
            "time_to_target": scores.to_dict()["time_to_target_ratio_max"],
            "peak_ratio": scores.to_dict()["peak_speed_ratio_max"],
            "rmse": scores.rmse, "dtw": scores.dtw, "converged": bool(scores.converged == 1.0),
            "converged_fraction": scores.converged,
            "certified": bool(est.certificate_.certified), "margin": est.certificate_.margin, "wall_s": wall,
            "makespan_s": makespan, "workers": workers}


MIN_EXPONENT_POINTS = 3  # a line through two points always fits: no evidence of a power law


def fitted_exponents(rows: list[dict]) -> dict:
    """Slope of log(time) against log(n) per series (makespan for compositional, wall otherwise),
    least squares over its rows; only for a series with at least 3 distinct n."""
    out = {}
    for method in sorted({series(r) for r in rows}):
        pts = [(r["n"], r["makespan_s"]) for r in rows if series(r) == method and r["makespan_s"] > 0]
        if len({n for n, _ in pts}) >= MIN_EXPONENT_POINTS:
            n, t = np.array(pts, dtype=float).T
            out[method] = float(np.polyfit(np.log(n), np.log(t), 1)[0])
    return out


def table(rows: list[dict]) -> str:
    """The rows as a fixed-width text table, one line each (times in [s])."""
    head = (f"{'data':<18} {'n':>3} {'layout':<12} {'method':<13} {'K':>2} {'fit':>7} {'fit f':>7} {'time×':>5} "
            f"{'to 1e-3×':>8} {'peak×':>5} {'RMSE':>7} {'DTW':>7} "
            f"{'cert':>4} {'margin':>8} {'wall s':>8} {'makespan s':>10} {'workers':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lay = r["layout"] if len(r["layout"]) <= 12 else r["layout"][:9] + "..."
        time = "-" if r.get("time_ratio") is None else f"{r['time_ratio']:.2f}"
        fit_f = "-" if r.get("fit_rel_error_f") is None else f"{r['fit_rel_error_f']:.4f}"
        target = "-" if r.get("time_to_target") is None else f"{r['time_to_target']:.2f}"
        peak = "-" if r.get("peak_ratio") is None else f"{r['peak_ratio']:.2f}"
        lines.append(f"{r['data'][:18]:<18} {r['n']:>3} {lay:<12} {r['method']:<13} {r['K']:>2} "
                     f"{r['fit_rel_error']:>7.4f} {fit_f:>7} {time:>5} {target:>8} {peak:>5} {r['rmse']:>7.3f} {r['dtw']:>7.3f} "
                     f"{'yes' if r['certified'] else 'NO':>4} {r['margin']:>8.1e} {r['wall_s']:>8.2f} "
                     f"{r['makespan_s']:>10.2f} {r['workers']:>7}")
    return "\n".join(lines)


def compare(a: Path, b: Path) -> str:
    """Rows of two saved runs matched on (n, layout, method): fit and time ratios b / a."""
    def load(p):
        d = json.loads(Path(p).read_text())
        return {(r["n"], r["layout"], r["method"]): r for r in (d["rows"] if isinstance(d, dict) else d)}
    ra, rb = load(a), load(b)
    lines = [f"{'n':>3} {'layout':<12} {'method':<13} {'fit A':>7} {'fit B':>7} {'fit B/A':>7} {'makespan A':>10} "
             f"{'makespan B':>10} {'B/A':>6}"]
    for key in sorted(set(ra) & set(rb)):
        x, y = ra[key], rb[key]
        lines.append(f"{key[0]:>3} {key[1][:12]:<12} {key[2]:<13} {x['fit_rel_error']:>7.4f} {y['fit_rel_error']:>7.4f} "
                     f"{y['fit_rel_error'] / x['fit_rel_error']:>7.2f} {x['makespan_s']:>10.2f} {y['makespan_s']:>10.2f} "
                     f"{y['makespan_s'] / x['makespan_s']:>6.2f}")
    only = sorted(set(ra) ^ set(rb))
    if only:
        lines.append(f"in one run only: {only}")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> Path:
    """Write the log-log PNG of time against n (:func:`bench_figure`); returns the path."""
    from lpvds.plotting import _save_png
    return _save_png(bench_figure(rows), path)


def bench_figure(rows: list[dict]):
    """Time [s] against n, log-log, one curve per series; ticks at the n measured and plain numbers
    (7, 14, 28; 0.5, 1, 2 s), not powers of ten; a series' exponent in its label when it has ≥ 3 n."""
    from matplotlib.figure import Figure   # no pyplot: no global state, no GUI backend
    from matplotlib.ticker import FixedLocator, FuncFormatter, LogLocator, NullFormatter
    fig = Figure(figsize=(6, 4.2), layout="constrained")
    ax = fig.subplots()
    exps = fitted_exponents(rows)
    styles = {"compositional": "o-", "monolithic": "s--", "lstsq": "^:"}
    for method in sorted({series(r) for r in rows}, key=lambda m: (m not in styles, m)):
        style = styles.get(method, "d-.")
        pts = sorted((r["n"], r["makespan_s"]) for r in rows if series(r) == method)
        if pts:
            n, t = zip(*pts)
            label = method + (f" (∝ n^{exps[method]:.2f})" if method in exps else "")
            ax.loglog(n, t, style, label=label)
    plain = FuncFormatter(lambda v, _: f"{v:g}")
    ax.xaxis.set_major_locator(FixedLocator(sorted({r["n"] for r in rows})))
    ax.xaxis.set_major_formatter(plain)
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("state dimension n")
    ax.set_ylabel("time [s] (compositional: makespan)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return fig
