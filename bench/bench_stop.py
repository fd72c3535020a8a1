"""How long after a signal `lpvds learn --workers 2` and its workers are all gone.

A 28-D job (4 stacked openbox arms, per-joint: rounds of tens of seconds) is started; once its
first subsystem is ready, the signal goes to the learn process only, and /proc is polled until it
and both workers (its children, found by pid) have ended. No model may be written.

    .venv/bin/python bench/bench_stop.py [--runs 3]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lpvds.data import load_demos  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402
from lpvds.procs import alive, children  # noqa: E402
from lpvds.stacking import stack_arms  # noqa: E402


def one(data: Path, out: Path, sig: int) -> tuple[float, int]:
    p = subprocess.Popen([sys.executable, "-m", "lpvds.cli", "learn", str(data), "--workers", "2", "--layout",
                          "per-joint", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                         text=True, cwd=ROOT, start_new_session=True)
    for line in p.stdout:
        if "ready on worker" in line:
            break
    deadline = time.monotonic() + 10
    while len(kids := children(p.pid)) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    t0 = time.monotonic()
    os.kill(p.pid, sig)
    while any(alive(q) for q in (p.pid, *kids)):
        time.sleep(0.005)
    dt = time.monotonic() - t0
    p.wait()
    assert not out.exists(), f"{out} was written"
    return dt, p.returncode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = stack_arms([load_demos(OPENBOX)], 4, offset_s=2.0)
        data = Path(tmp) / "arms4.npz"
        np.savez(data, q=np.stack(d.x), dq=np.stack(d.x_dot), t=np.stack(d.t), q_target=d.target,
                 names=np.array(d.names))
        for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT, signal.SIGKILL):
            runs = [one(data, Path(tmp) / "m.npz", sig) for _ in range(args.runs)]
            times = [t for t, _ in runs]
            print(f"{signal.Signals(sig).name:8s} exit {runs[-1][1]:4d}  all gone after "
                  f"{min(times) * 1e3:.0f}-{max(times) * 1e3:.0f} ms ({args.runs} runs)", flush=True)


if __name__ == "__main__":
    main()
