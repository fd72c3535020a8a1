"""Leave one demonstration out: does the default ever fail where monolithic learns, and how closely do
its rollouts follow the demo it never saw?

    python bench/bench_loo.py [--data FILE_OR_FOLDER ...] [--folds N]

Data (default): the built-in openbox, the shared Panda tasks when present (openbox, pouring), and the
recordings of ``lpvds record-demos`` (ur5 wipe, panda stack, xarm7 pour, panda elbow), made here.
Per data set and method (``default``: ``LPVDS()`` as shipped; ``monolithic``: one subsystem, the position
mixture), each fold learns without one demo and rolls out from that demo's start: the table gives the
folds that learned a certified model (exit codes other than 0 are failures), the mean held-out path RMSE
(time-aligned over the demo's duration [data unit]) and DTW, and the default's RMSE over monolithic's.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from lpvds import LPVDS, load_demos  # noqa: E402
from lpvds.errors import LPVDSError  # noqa: E402
from lpvds.evaluation import _until_converged  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402
from lpvds.metrics import dtw_distance, rmse  # noqa: E402
from lpvds.rollout import rollout  # noqa: E402
from lpvds.selection import without  # noqa: E402
from results import record  # noqa: E402

METHODS = {"default": dict(), "monolithic": dict(layout="monolithic", method="monolithic", mixture="position")}
RECORDINGS = (("ur5", "wipe"), ("panda", "stack"), ("xarm7", "pour"), ("panda", "elbow"))


def datasets(paths: list[str]):
    if paths:
        for p in paths:
            yield Path(p).stem, load_demos(p)
        return
    shared = ROOT.parent / "shared" / "data" / "panda_joint"
    files = sorted(shared.glob("*.npz")) or [OPENBOX]
    for f in files:
        yield f.stem, load_demos(f)
    from lpvds.runtime.recordings import write_recording
    root = Path(tempfile.mkdtemp(prefix="lpvds-loo-"))
    for robot, task in RECORDINGS:
        out = root / f"{robot}-{task}"
        write_recording(robot, task, out)
        yield f"{robot}-{task}", load_demos(out)


def fold(demos, k: int, params: dict) -> tuple[float, float] | None:
    """(held-out path RMSE, DTW) of the model learned without demo k; None when learning fails."""
    try:
        est = LPVDS(**params).fit_demos(without(demos, k))
    except LPVDSError:
        return None
    if not est.certificate_.certified:
        return None
    x, t = demos.x[k], demos.t[k]
    t_rel = t - t[0]
    run = rollout(est.model_.f, x[:1], est.model_.target, t_max=max(60.0, 10 * float(t_rel[-1])),
                  dt=float(np.median(np.diff(t))))[0]
    q_at = np.array([np.interp(t_rel, run.t, run.q[:, j]) for j in range(x.shape[1])]).T
    return rmse(q_at, x), dtw_distance(_until_converged(run, est.model_.target, 1e-3), x)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", action="append", default=[])
    ap.add_argument("--folds", type=int, default=0, help="at most this many folds per data set (0: every demo)")
    args = ap.parse_args()
    rows = [f"{'data':<14} {'method':<11} {'learned':>8} {'LOO RMSE':>9} {'LOO DTW':>8} {'RMSE / mono':>11} {'s/fold':>6}"]
    print(rows[0], flush=True)
    worst_failures = 0
    for name, demos in datasets(args.data):
        folds = range(demos.n_demos) if not args.folds else np.linspace(0, demos.n_demos - 1, args.folds).astype(int)
        res = {}
        for method, params in METHODS.items():
            t0 = time.perf_counter()
            res[method] = [fold(demos, int(k), params) for k in folds]
            res[method + "_s"] = (time.perf_counter() - t0) / len(folds)
        mono_ok = [r is not None for r in res["monolithic"]]
        for method in METHODS:
            ok = [r for r in res[method] if r is not None]
            worst_failures += sum(r is None and m for r, m in zip(res[method], mono_ok))
            r_mean = np.mean([r[0] for r in ok]) if ok else float("nan")
            d_mean = np.mean([r[1] for r in ok]) if ok else float("nan")
            mono = [r[0] for r in res["monolithic"] if r is not None]
            ratio = r_mean / np.mean(mono) if mono else float("nan")
            rows.append(f"{name:<14} {method:<11} {len(ok):>4}/{len(res[method]):<3} {r_mean:>9.4f} {d_mean:>8.4f} "
                        f"{ratio:>11.3f} {res[method + '_s']:>6.2f}")
            print(rows[-1], flush=True)
    rows.append(f"folds where the default failed and monolithic learned: {worst_failures}")
    print(rows[-1])
    record("leave one demo out", rows)
    return 0 if worst_failures == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
