"""The runtime process, paced to wall-clock time: deadline misses, step time, torque step at a swap.

    python bench/bench_runtime.py [--seconds 30] [--swap-at 3] [--target-at 2] [--models M1 M2] [--rrd FILE]
                                  [--as-fast-as-possible] [--json FILE] [--robot panda|baxter|g1]

Real processes on loopback: an lpvds router and `lpvds runtime --connect ... --seconds S --json`;
this script publishes model 1 with the wire encoder (the message `lpvds learn --publish` sends),
waits for the runtime to start driving the Panda, and publishes model 2 ``--swap-at`` seconds later
(mid-motion: the openbox motion takes ~9 s), then a new target ``--target-at`` seconds after that (model 2's
last demo start; the distance to it is read from the runtime's status around the change). Without --models, two certified openbox models are
learned first (per-joint; ξ 0.05 with K auto, ξ 0.1 with K = 3). It prints the runtime's own
summary: steps, deadline misses (steps that ended after their deadline start + k·1 ms), the worst
lateness, step time p50/p99 (the control step's compute, Zenoh and Rerun threads running beside it),
and at the swap and at the target change the largest per-step torque change during the blend, the largest
in the 256 ms before, and the step an instant swap would have made; with the machine's load average before and
after (the figures depend on what else runs).

``--robot baxter`` (or g1): `lpvds runtime --robot baxter` drives Baxter's 14 arm joints; without
--models its two models are learned from `lpvds demos carry --robot baxter --demos 4` (g1: `reach`)
with the default layout (auto), ξ 0.05 and ξ 0.1.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lpvds.coordinator.local_workers import free_loopback_port  # noqa: E402
from lpvds.transport.zenoh_config import open_session, zenoh_config  # noqa: E402
from lpvds import wire  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402
from lpvds.model import Model  # noqa: E402
from results import record  # noqa: E402

LPVDS = [sys.executable, "-m", "lpvds.cli"]
ENV = dict(os.environ, TELEMETRY_ENABLED="false", PYTHONPATH=str(ROOT))


#: the demonstrations the benchmark learns from, per robot (`lpvds demos TASK --robot R`)
TASKS = {"baxter": "carry", "g1": "reach"}


def _demos(robot: str, tmp: Path) -> Path:
    """OPENBOX for the Panda; else `lpvds demos TASK --robot R --demos 4` into tmp."""
    if robot == "panda":
        return OPENBOX
    if robot not in TASKS:
        raise SystemExit(f"--robot {robot}: without --models only panda, {', '.join(TASKS)} (give --models M1 M2)")
    out = tmp / f"{TASKS[robot]}.npz"
    r = subprocess.run([*LPVDS, "demos", TASKS[robot], "--robot", robot, "--demos", "4", "--out", str(out)],
                       capture_output=True, text=True, env=ENV)
    if r.returncode != 0:
        raise SystemExit(f"demos failed: {r.stderr}")
    return out


def _learn(out: Path, *extra: str, data: Path = OPENBOX) -> Path:
    r = subprocess.run([*LPVDS, "learn", str(data), "--out", str(out), "--workers", "0", "--quiet", *extra],
                       capture_output=True, text=True, env=ENV)
    if r.returncode != 0:
        raise SystemExit(f"learn failed: {r.stderr}")
    return out


def _reader(proc, lines: queue.Queue, seen: list):
    for line in proc.stdout:
        seen.append(line.rstrip("\n"))
        lines.put(line.rstrip("\n"))
    lines.put(None)


def _wait(lines: queue.Queue, pattern: str, timeout: float = 120.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=0.5)
        except queue.Empty:
            continue
        if line is None:
            break
        if re.search(pattern, line):
            return line
    raise SystemExit(f"the runtime never printed {pattern!r}")


def _loop_only(args) -> int:
    from lpvds.runtime.live import Field, Runtime, runtime_robot
    m = Model.load(args.models[0]) if args.models else None
    if m is None:
        with tempfile.TemporaryDirectory(prefix="bench-runtime-") as tmp:
            m = Model.load(_learn(Path(tmp) / "m1.npz", data=_demos(args.robot, Path(tmp))))
    robot = runtime_robot(args.robot)
    rt = Runtime(robot, np.array(m.provenance["starts"][0]), Field(m, 1, "m1", m.target), say=lambda _: None)
    load_before = os.getloadavg()
    rt.run(threading.Event(), seconds=args.seconds, pace=not args.as_fast_as_possible)
    s = rt.summary()
    print(f"the loop alone on the {robot.name} ({robot.nq} joints; "
          f"{'paced' if not args.as_fast_as_possible else 'as fast as possible'}), "
          f"{s['sim_seconds']:.1f} s, {s['steps']} steps: deadline misses {s['deadline_misses']} "
          f"({100 * s['deadline_misses'] / max(1, s['steps']):.2f} %), worst {s['worst_late_ms']:.1f} ms late; "
          f"step p50 {s['step_p50_us']:.0f} µs, p99 {s['step_p99_us']:.0f} µs")
    print(f"  machine: {os.cpu_count()} cores, load average {load_before[0]:.1f} before, {os.getloadavg()[0]:.1f} after")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=30.0, help="simulated (= wall, paced) seconds of the run")
    ap.add_argument("--swap-at", type=float, default=3.0, help="publish model 2 this long after the robot starts")
    ap.add_argument("--target-at", type=float, default=2.0,
                    help="send a new target (model 2's last demo start) this long after model 2")
    ap.add_argument("--models", type=Path, nargs=2, metavar=("M1", "M2"))
    ap.add_argument("--rrd", type=Path, help="also stream the run to Rerun (written to FILE)")
    ap.add_argument("--as-fast-as-possible", action="store_true")
    ap.add_argument("--json", type=Path, help="save the summary here")
    ap.add_argument("--robot", default="panda", help="the runtime's robot (lpvds runtime --robot): panda, baxter, g1, "
                                                     "or any with --models M1 M2")
    ap.add_argument("--loop-only", action="store_true",
                    help="the paced loop alone, in this process (runtime.live.Runtime: no Zenoh, no Rerun, no swap): "
                         "how much of the misses is the machine's")
    args = ap.parse_args()
    if args.loop_only:
        return _loop_only(args)

    with tempfile.TemporaryDirectory(prefix="bench-runtime-") as tmp:
        if args.models:
            m1, m2 = args.models
        elif args.robot == "panda":
            m1, m2 = _learn(Path(tmp) / "m1.npz"), _learn(Path(tmp) / "m2.npz", "--xi", "0.1", "--components", "3")
        else:
            data = _demos(args.robot, Path(tmp))
            m1, m2 = _learn(Path(tmp) / "m1.npz", data=data), _learn(Path(tmp) / "m2.npz", "--xi", "0.1", data=data)
        return _run(args, m1, m2)


def _run(args, m1: Path, m2: Path) -> int:
    first, second = Model.load(m1), Model.load(m2)
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    procs = []
    try:
        router = subprocess.Popen([*LPVDS, "router", "--listen", ep], stdout=subprocess.PIPE, text=True, env=ENV)
        procs.append(router)
        router.stdout.readline()
        cmd = [*LPVDS, "runtime", "--connect", ep, "--model", "bench", "--seconds", str(args.seconds), "--json"]
        cmd += ["--robot", args.robot] if args.robot != "panda" else []
        cmd += ["--rrd", str(args.rrd)] if args.rrd else []
        cmd += ["--as-fast-as-possible"] if args.as_fast_as_possible else []
        runtime = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                                   env=ENV)
        procs.append(runtime)
        lines, seen = queue.Queue(), []
        threading.Thread(target=_reader, args=(runtime, lines, seen), daemon=True).start()
        _wait(lines, "waiting for certified models")
        load_before = os.getloadavg()
        with open_session(zenoh_config(mode="client", connect=[ep]), timeout=20) as session:
            pub = session.declare_publisher("lpvds/model/bench")
            while not pub.matching_status.matching:
                time.sleep(0.02)
            pub.put(wire.encode_model("bench", 1, first, box=first.provenance["box"],
                                      starts=first.provenance["starts"], source=str(m1)))
            _wait(lines, "driving the")
            time.sleep(args.swap_at)   # a benchmark's schedule: the swap lands mid-motion
            pub.put(wire.encode_model("bench", 2, second, box=second.provenance["box"],
                                      starts=second.provenance["starts"], source=str(m2)))
            # a target change mid-motion (toward another demo start of model 2), the distance to it sampled
            # from the runtime's status (5 Hz) around the change
            status: list = []
            status_sub = session.declare_subscriber("lpvds/runtime/bench/status",
                                             lambda smp: status.append(wire.decode_status(bytes(smp.payload))))
            time.sleep(args.target_at)
            target = np.asarray(second.provenance["starts"][-1], float)
            session.put("lpvds/runtime/bench/target", wire.encode_target("bench", target))
            if runtime.wait(args.seconds + 120) != 0:
                raise SystemExit("runtime failed:\n" + "\n".join(seen[-20:]))
            status_sub.undeclare()
        load_after = os.getloadavg()
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(10)
    time.sleep(0.2)
    summary = json.loads(next(line for line in reversed(seen) if line.startswith("{")))
    swap = next((s for s in summary["swaps"] if s["seq"] == 2 and s["what"] == "model"), None)
    steps = max(1, summary["steps"])
    lines = [f"runtime ({args.robot}, {first.n} joints), "
             f"{'paced to wall-clock time' if summary['paced'] else 'as fast as possible'}, "
             f"{summary['sim_seconds']:.1f} s simulated, {summary['steps']} steps"
             + (f", Rerun to {args.rrd}" if args.rrd else ", no Rerun"),
             f"  deadline misses {summary['deadline_misses']} ({100 * summary['deadline_misses'] / steps:.2f} % of steps), "
             f"worst {summary['worst_late_ms']:.1f} ms late",
             f"  step time p50 {summary['step_p50_us']:.0f} µs, p99 {summary['step_p99_us']:.0f} µs"]
    if swap:
        lines.append(f"  swap to model 2 at t = {swap['t']:.2f} s (‖q̇‖ {swap['speed_rad_s']:.3f} rad/s, "
                     f"{swap['distance_rad']:.3f} rad from its target): torque step during the blend ≤ "
                     f"{swap['torque_jump_nm']:.3f} N·m, before ≤ {swap['torque_step_before_nm']:.3f} N·m, "
                     f"instant swap would step {swap['instant_swap_nm']:.3f} N·m")
    tgt = next((s for s in summary["swaps"] if s["what"] == "target"), None)
    if tgt:
        near = [(st["sim_time"], float(np.linalg.norm(np.asarray(st["q"]) - target))) for st in status
                if tgt["t"] - 0.5 <= st["sim_time"] <= tgt["t"] + 3.0]
        lines.append(f"  target change at t = {tgt['t']:.2f} s (‖q̇‖ {tgt['speed_rad_s']:.3f} rad/s, "
                     f"{tgt['distance_rad']:.3f} rad from it): torque step during the blend ≤ {tgt['torque_jump_nm']:.3f} N·m, "
                     f"before ≤ {tgt['torque_step_before_nm']:.3f} N·m, instant swap would step {tgt['instant_swap_nm']:.3f} N·m")
        lines.append("  distance to the new target [rad] at t − t_change [s]: "
                     + ", ".join(f"{t - tgt['t']:+.1f}: {d:.3f}" for t, d in near))
    lines.append(f"  machine: {os.cpu_count()} cores, load average {load_before[0]:.1f} before, {load_after[0]:.1f} after (1 min)")
    print("\n".join(lines))
    record("runtime" + (" with --rrd" if args.rrd else ""), lines)
    if args.json:
        args.json.write_text(json.dumps({**summary, "load_before": load_before, "load_after": load_after}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
