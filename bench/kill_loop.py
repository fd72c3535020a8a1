"""Kill a worker in the middle of every job; count the jobs lost.

    python bench/kill_loop.py [--runs 20] [--workers 3]

Each run: a coordinator and N worker processes on loopback learn the built-in openbox example
(per-joint); at a random round one worker gets SIGKILL and is replaced by a new process. A job is
lost when it fails, is not certified, or differs from the in-process result.
"""

from __future__ import annotations

import argparse
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from lpvds.coordinator.backend import ZenohSubsystems  # noqa: E402
from lpvds.coordinator.local_workers import free_loopback_port  # noqa: E402
from lpvds import LPVDS, load_demos  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402
from lpvds.transport.zenoh_config import zenoh_config_json  # noqa: E402


def spawn(endpoint, wid):
    return subprocess.Popen([sys.executable, "-m", "lpvds.cli", "worker", "--connect", endpoint, "--id", wid, "--quiet"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--workers", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    demos = load_demos(OPENBOX)
    # the negotiated LPV-DS's fit (σ ≡ 1): what a lost worker could change. The speed factor fitted
    # after it turns the ~1e-10 differences in f between in-process and Zenoh solves into ~2e-4 of
    # the total fit (measured at HEAD 7f853a5 on openbox, 4 rounds, no worker killed)
    reference = LPVDS("per-joint", max_rounds=4).fit_demos(demos).fit_rel_error_lpv_
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    lost, losses, walls = 0, 0, []
    with zenoh.open(zenoh.Config.from_json5(zenoh_config_json(listen=[endpoint]))) as session:
        procs = {f"w{k}": spawn(endpoint, f"w{k}") for k in range(args.workers)}
        serial = args.workers
        probe = ZenohSubsystems(session, wait_for_workers=60)
        while len(probe.live_workers()) < args.workers:
            time.sleep(0.05)
        probe.close()
        try:
            for run in range(args.runs):
                kill_round = rng.randrange(0, 5)
                backend = ZenohSubsystems(session, wait_for_workers=60)
                victim = {}

                def on_round(r):
                    if r.round == kill_round and not victim:
                        wid = rng.choice(sorted(set(backend.assignment.values())))
                        procs[wid].send_signal(signal.SIGKILL)
                        victim[wid] = r.round

                t0 = time.perf_counter()
                try:
                    est = LPVDS("per-joint", max_rounds=4, backend=backend, on_round=on_round).fit_demos(demos)
                    ok = est.certificate_.certified and abs(est.fit_rel_error_lpv_ - reference) <= 1e-6 * reference
                except Exception as e:  # a lost job, whatever the reason
                    ok = False
                    print(f"run {run}: {type(e).__name__}: {e}")
                walls.append(time.perf_counter() - t0)
                backend.close()
                losses += backend.losses
                lost += not ok
                print(f"run {run:2d}: killed {list(victim) or 'nobody'} at round {kill_round}, "
                      f"{backend.losses} re-sends, {'ok' if ok else 'LOST'}, {walls[-1]:.2f} s", flush=True)
                for wid in list(victim):  # replace the victim for the next run
                    procs[wid].wait()
                    del procs[wid]
                    procs[f"w{serial}"] = spawn(endpoint, f"w{serial}")
                    serial += 1
                probe = ZenohSubsystems(session, wait_for_workers=60)
                while len(probe.live_workers()) < args.workers:
                    time.sleep(0.05)
                probe.close()
        finally:
            for p in procs.values():
                p.send_signal(signal.SIGTERM)
            for p in procs.values():
                p.wait(10)
    print(f"\n{args.runs} jobs, {lost} lost, {losses} subsystem re-sends; job wall median "
          f"{sorted(walls)[len(walls) // 2]:.2f} s")
    return 1 if lost else 0


if __name__ == "__main__":
    sys.exit(main())
