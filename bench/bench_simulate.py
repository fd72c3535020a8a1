"""The simulated Panda following the learned openbox model: convergence, torques, realtime factor.

    python bench/bench_simulate.py [--model MODEL] [--seconds 10] [--xi-terminal 2]

Learns the built-in example (per-joint, in process, terminal decay rate as ``lpvds demo``) unless
--model is given, then runs the 1 kHz
loop in plan mode, in reactive mode, and reactive with a push at 3 s, each logged to an .rrd.
"realtime" is simulated seconds / wall seconds of the loop; "with logging" adds the Rerun logging
of the run (series, task space, robot); "sdk start s" is the one-time start of the Rerun SDK in
this process (its first RecordingStream), which "with logging" leaves out.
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

from lpvds import LPVDS, load_demos  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402
from lpvds.model import Model  # noqa: E402
from lpvds.runtime import viz  # noqa: E402
from lpvds.runtime.robot import load_panda  # noqa: E402
from lpvds.runtime.simulation import Push, simulate  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", type=Path)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--xi-terminal", type=float, default=2.0)
    args = ap.parse_args()
    demos = load_demos(OPENBOX)
    if args.model:
        model = Model.load(args.model)
    else:
        est = LPVDS("per-joint", xi_terminal=args.xi_terminal).fit_demos(demos)
        model = est.model_
        print(f"learned: fit {est.fit_rel_error_:.4f}, certified {est.certificate_.certified}")
    robot = load_panda()
    q0 = demos.x[0][0]
    print(f"{'run':<18} {'converged':>9} {'at s':>6} {'final err rad':>13} {'track RMS rad':>13} {'max τ/τmax':>10} "
          f"{'realtime':>8} {'with logging':>12} {'sdk start s':>11} {'rrd MB':>6}")
    runs = [("plan", "plan", None), ("reactive", "reactive", None),
            ("reactive + push", "reactive", Push(3.0, np.array([0, 20.0, 0, 20.0, 0, 0, 0]), 0.1))]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        viz.close_recording(viz.open_recording(rrd=Path(tmp) / "start.rrd"))
        sdk_s = time.perf_counter() - t0
        for name, mode, push in runs:
            res = simulate(robot, model.f, q0, model.target, mode=mode, seconds=args.seconds, push=push, grad=model.dV)
            t0 = time.perf_counter()
            rec = viz.open_recording(rrd=Path(tmp) / f"{mode}.rrd")
            viz.log_joint_series(rec, demos, res)
            viz.log_task_space(rec, robot, demos, res)  # light meshes, as lpvds simulate
            path = viz.close_recording(rec)
            log_s = time.perf_counter() - t0
            rtf_log = res.t[-1] / (res.wall_s + log_s)
            print(f"{name:<18} {str(res.converged):>9} {res.t[-1]:>6.2f} {res.final_error_rad:>13.2e} "
                  f"{res.tracking_rms_rad:>13.2e} {res.max_torque_ratio:>10.2f} {res.realtime_factor:>8.0f} "
                  f"{rtf_log:>12.1f} {sdk_s:>11.2f} {path.stat().st_size / 2**20:>6.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
