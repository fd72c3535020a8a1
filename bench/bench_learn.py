"""Learn every Panda task with every method and layout; print fit, certificate, rollouts and times.

    python bench/bench_learn.py [--data DIR] [--json FILE]

Fit is the training relative error Σ‖q̇−f‖²/Σ‖q̇‖² (rad/s); "× mono" divides by the monolithic
certified baseline on the same task. "learn s" is the in-process learn (data, mixtures, solves,
composition, check), timed with time.perf_counter, interpreter start-up and imports excluded.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lpvds import LPVDS, load_demos  # noqa: E402
from lpvds.certificate import check  # noqa: E402
from lpvds.evaluation import score_rollouts  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402

RUNS = [("lstsq", "per-joint"), ("monolithic", "monolithic"), ("compositional", "per-joint"),
        ("compositional", "groups=[[0,1,2],[3,4],[5,6]]"), ("coupled", "per-joint"),
        ("coupled", "groups=[[0,1,2],[3,4],[5,6]]")]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "panda_joint")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    files = sorted(args.data.glob("*.npz")) if args.data.is_dir() else []
    files = files or [OPENBOX]
    LPVDS(n_components=2, check_samples=10).fit_demos(load_demos(OPENBOX))  # warm-up: imports, first compiles
    rows = []
    hdr = (f"{'task':<9} {'method':<13} {'layout':<17} {'fit':>6} {'× mono':>6} {'cert':>4} {'margin':>7} "
           f"{'conv':>5} {'DTW':>6} {'RMSE':>6} {'rounds':>6} {'learn s':>7} {'data':>5} {'mix':>5} {'solve':>5} "
           f"{'comp':>5} {'check':>5}")
    print(hdr, flush=True)
    print("-" * len(hdr))
    for path in files:
        demos = load_demos(path)
        mono = None
        for method, layout in RUNS:
            t0 = time.perf_counter()
            est = LPVDS(layout, method).fit_demos(demos)
            wall = time.perf_counter() - t0
            tm = est.timings_
            recheck = check(est.model_, np.concatenate(demos.x))   # the check `lpvds check` runs
            scores = score_rollouts(est.model_, demos)
            if method == "monolithic":
                mono = est.fit_rel_error_
            ratio = est.fit_rel_error_ / mono if mono else float("nan")
            row = {"task": path.stem, "method": method, "layout": est.layout_.name, "n": est.model_.n,
                   "fit_rel_error": est.fit_rel_error_, "ratio_to_monolithic": ratio,
                   "certified": bool(recheck.certified), "margin": recheck.margin, "converged": scores.converged,
                   "dtw": scores.dtw, "rmse": scores.rmse, "rounds": len(est.rounds_), "learn_s": tm.total_s,
                   "wall_s": wall, "data_s": tm.data_s, "mixtures_s": tm.mixtures_s, "solves_s": tm.solves_s,
                   "composition_s": tm.composition_s, "check_s": tm.check_s}
            rows.append(row)
            lay = row["layout"].replace("groups=", "g=")
            print(f"{row['task']:<9} {method:<13} {lay:<17} {row['fit_rel_error']:>6.3f} {ratio:>6.2f} "
                  f"{'yes' if row['certified'] else 'NO':>4} {row['margin']:>7.1e} {row['converged']:>5.0%} "
                  f"{row['dtw']:>6.3f} {row['rmse']:>6.3f} {row['rounds']:>6} {row['learn_s']:>7.3f} {tm.data_s:>5.2f} "
                  f"{tm.mixtures_s:>5.2f} {tm.solves_s:>5.2f} {tm.composition_s:>5.2f} {tm.check_s:>5.2f}", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
