"""How brisk and how faithful the learned motion is: per task, per method, rollouts from every demo
start against the demos, and leave-one-demonstration-out.

    python bench/bench_motion.py [--data FILE ...] [--methods per-joint,groups,auto,principal,monolithic] [--speed on|off]
                                 [--xi-terminal RATE] [--refine-p] [--components K] [--gating inputs|own]
                                 [--no-loo] [--json FILE]

Columns (every learn is the library's default except where a flag says otherwise):
  cert      the independent certificate check of the learned model (``lpvds check``'s);
  fit       training relative error Σ‖q̇−σf‖²/Σ‖q̇‖² of the model's field (σ the speed factor);
  fit f     the same for the LPV-DS f alone (σ ≡ 1);
  time      max over demos of (rollout's time to reach the demo's radius) / (the demo's own time to
            reach it): the radius is 1e-3 rad, or where the demo ends when it never comes that close
            (recordings cut while moving, or resting a little off the attractor); target ≤ 1.2;
  σ off     the same ratio without the speed factor (what f alone would take);
  DTW×      mean rollout DTW to its own demo / median pairwise DTW of the demos; target ≤ 1.5;
  peak×     rollouts' peak joint speed / demonstrated peak speed (‖q̇‖, rad/s);
  LOO RMSE, LOO DTW   leave one demo out: learn on the others, roll out from the held-out start,
            time-aligned path RMSE and DTW to the held-out demo [rad], mean over folds;
  LOO time  max over folds of the held-out rollout's time / the held-out demo's time;
  learn s   the in-process learn (data, mixtures, solves, composition, speed factor, check).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from dataclasses import replace
from itertools import combinations
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lpvds import LPVDS, load_demos  # noqa: E402
from lpvds.certificate import check  # noqa: E402
from lpvds.errors import LPVDSError  # noqa: E402
from lpvds.evaluation import score_rollouts  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402
from lpvds.metrics import dtw_distance, relative_error, rmse, time_to_converge  # noqa: E402
from lpvds.rollout import rollout  # noqa: E402

SHARED = ROOT.parent / "shared" / "data" / "panda_joint"
METHODS = [("per-joint", "per-joint", "compositional"), ("groups", "groups", "compositional"),
           ("auto", "auto", "compositional"), ("principal", "principal", "compositional"),
           ("monolithic", "monolithic", "monolithic")]


def groups_layout(n: int) -> str:
    """Three contiguous groups of joints (7-D: [[0,1,2],[3,4],[5,6]])."""
    return "groups=" + json.dumps([a.tolist() for a in np.array_split(np.arange(n), 3)]).replace(" ", "")


def load(path: Path):
    """A data file, or a folder of raw recordings (a folder written by `lpvds record-demos` declares its
    robot in recording.json, whose joint limits the repair then uses)."""
    return load_demos(path)


TOL = 1e-3


def radii(demos) -> np.ndarray:
    """Each demo's convergence radius [rad]: 1e-3, or where it ends when it never comes that close
    (a recording cut while still moving, or resting a little off the common attractor): the
    lpvds.speed fit's definition, so that every demo sets a time target."""
    return np.array([max(TOL, float(np.linalg.norm(x[-1] - demos.target)) * (1 + 1e-9)) for x in demos.x])


def demo_times(demos, r) -> np.ndarray:
    """Each demo's own time to converge: to within its radius r_d and staying there [s]."""
    return np.array([time_to_converge(t - t[0], x, demos.target, rd) for t, x, rd in zip(demos.t, demos.x, r)])


def rollout_times(runs, target, r) -> np.ndarray:
    """Each rollout's time to come within its demo's radius and stay [s] (inf when never)."""
    return np.array([time_to_converge(run.t, run.q, target, rd) for run, rd in zip(runs, r)])


def peak_speed(paths_t, paths_q) -> float:
    return max(float(np.linalg.norm(np.gradient(q, t, axis=0), axis=1).max()) for t, q in zip(paths_t, paths_q))


def subset(demos, keep):
    return replace(demos, x=tuple(demos.x[i] for i in keep), x_dot=tuple(demos.x_dot[i] for i in keep),
                   t=tuple(demos.t[i] for i in keep))


def learner(layout, method, args):
    k = args.components if args.components == "auto" else int(args.components)
    return LPVDS(layout, method, speed=args.speed == "on", xi_terminal=args.xi_terminal, refine_p=args.refine_p,
                 n_components=k, **({} if args.gating is None else {"gating": args.gating}))


def loo(demos, layout, method, args, times, r):
    """Leave-one-demonstration-out: mean path RMSE, mean DTW, max time ratio over folds."""
    rm, dt, ratio = [], [], []
    for k in range(demos.n_demos):
        try:
            est = learner(layout, method, args).fit_demos(subset(demos, [i for i in range(demos.n_demos) if i != k]))
        except LPVDSError as e:   # a fold that cannot be learned is named, and counts as never converging
            print(f"  leave-one-out fold {k}: {e}", flush=True)
            rm.append(np.nan), dt.append(np.nan), ratio.append(np.inf)
            continue
        x, t = demos.x[k], demos.t[k] - demos.t[k][0]
        run = rollout(est.model_.f, x[:1], demos.target, t_max=120.0, dt=float(np.median(np.diff(t))), tol=TOL)[0]
        q_at = np.array([np.interp(t, run.t, run.q[:, j]) for j in range(x.shape[1])]).T
        rm.append(rmse(q_at, x))
        d = np.linalg.norm(run.q - demos.target, axis=1)
        inside = np.flatnonzero(d <= TOL)
        dt.append(dtw_distance(run.q[: inside[0] + 1] if len(inside) else run.q, x))
        ratio.append(time_to_converge(run.t, run.q, demos.target, r[k]) / times[k])
    return float(np.nanmean(rm)), float(np.nanmean(dt)), float(np.max(ratio))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, action="append",
                    help="demonstrations (repeatable; default the shared openbox and pouring, else the built-in example)")
    ap.add_argument("--methods", default="per-joint,groups,auto,monolithic", help="per-joint,groups,auto,principal,monolithic")
    ap.add_argument("--speed", default="on", choices=["on", "off"])
    ap.add_argument("--xi-terminal", type=float, default=None)
    ap.add_argument("--refine-p", action="store_true", help="alternate P-steps and re-fits (LPVDS refine_p)")
    ap.add_argument("--components", default="auto", help="mixture components K per subsystem, or auto (BIC)")
    ap.add_argument("--gating", choices=["inputs", "own"], default=None,
                    help="what each subsystem's γ_k reads (LPVDS gating; default the library's)")
    ap.add_argument("--no-loo", action="store_true", help="skip leave-one-demonstration-out")
    ap.add_argument("--json", type=Path, help="save the rows ({\"rows\": [...]})")
    args = ap.parse_args()
    files = args.data or [p for p in (SHARED / "openbox.npz", SHARED / "pouring.npz") if p.is_file()] or [OPENBOX]
    wanted = args.methods.split(",")
    LPVDS(n_components=2, check_samples=10).fit_demos(load_demos(OPENBOX))  # warm-up: imports, first compiles
    hdr = (f"{'task':<10} {'method':<10} {'cert':>4} {'fit':>6} {'fit f':>6} {'time':>5} {'σ off':>5} {'DTW×':>5} "
           f"{'peak×':>5} {'LOO RMSE':>8} {'LOO DTW':>7} {'LOO time':>8} {'learn s':>7}")
    print(f"speed factor {args.speed}, xi_terminal {args.xi_terminal}, refine_p {args.refine_p}, "
          f"components {args.components}, gating {args.gating or 'default'}", flush=True)
    print(hdr, flush=True)
    print("-" * len(hdr))
    rows = []
    for path in files:
        demos = load(path)
        r = radii(demos)
        times = demo_times(demos, r)
        pair = float(np.median([dtw_distance(a, b) for a, b in combinations(demos.x, 2)]))
        demo_peak = peak_speed([t - t[0] for t in demos.t], demos.x)
        for name, layout, method in (m for m in METHODS if m[0] in wanted):
            layout = groups_layout(demos.n) if layout == "groups" else layout
            est = learner(layout, method, args).fit_demos(demos)
            model = est.model_
            q, q_dot = np.concatenate(demos.x), np.concatenate(demos.x_dot)
            cert = check(model, q)
            sc = score_rollouts(model, demos)
            ratio = rollout_times(sc.rollouts, demos.target, r) / times
            fit_f = relative_error(q_dot, model.scaling.velocity_from_scaled(model.f_lpv_scaled(model.scaling.to_scaled(q))))
            f_alone = copy.copy(model)
            f_alone.speed = None                                  # the LPV-DS f alone: the rollouts without σ
            sc_off = score_rollouts(f_alone, demos) if model.speed is not None else sc
            off = float(np.max(rollout_times(sc_off.rollouts, demos.target, r) / times))
            peak = peak_speed([r.t for r in sc.rollouts], [r.q for r in sc.rollouts]) / demo_peak
            row = {"task": path.stem, "method": name, "layout": est.layout_.name, "certified": bool(cert.certified),
                   "fit_rel_error": est.fit_rel_error_, "fit_rel_error_f": fit_f, "time_ratio_max": float(np.max(ratio)),
                   "time_ratio_min": float(np.min(ratio)), "demos_at_1e-3": int((r <= TOL).sum()),
                   "time_ratio_without_speed": off,
                   "dtw": sc.dtw, "demo_pairwise_dtw": pair, "dtw_ratio": sc.dtw / pair, "rmse": sc.rmse,
                   "peak_ratio": peak, "converged": sc.converged, "learn_s": est.timings_.total_s,
                   "speed_s": est.timings_.speed_s,
                   "speed_range": None if model.speed is None else [model.speed.s_min, model.speed.s_max]}
            if not args.no_loo:
                row["loo_rmse"], row["loo_dtw"], row["loo_time_ratio_max"] = loo(demos, layout, method, args, times, r)
            rows.append(row)
            lo = (f"{row['loo_rmse']:>8.3f} {row['loo_dtw']:>7.3f} {row['loo_time_ratio_max']:>8.2f}"
                  if not args.no_loo else f"{'-':>8} {'-':>7} {'-':>8}")
            print(f"{row['task']:<10} {name:<10} {'yes' if row['certified'] else 'NO':>4} {row['fit_rel_error']:>6.3f} "
                  f"{fit_f:>6.3f} {row['time_ratio_max']:>5.2f} {off:>5.2f} {row['dtw_ratio']:>5.2f} {peak:>5.2f} {lo} "
                  f"{row['learn_s']:>7.3f}", flush=True)
        print(f"{'':<10} demos: time to converge {times.min():.2f}-{times.max():.2f} s ({int((r <= TOL).sum())} of "
              f"{len(r)} come within {TOL} rad; the others are timed to where they end, {r.max():.3f} rad at most), "
              f"median pairwise DTW {pair:.3f} rad, "
              f"peak speed {demo_peak:.2f} rad/s", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
