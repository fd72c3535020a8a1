"""Distributed (workers already running, Zenoh on loopback) vs in-process wall time, and the cost of
replication (``--replicas 2``: every subsystem on two workers of distinct identities, answers compared).

    python bench/bench_distributed.py [--workers 2] [--repeat 3]

Data sets: the built-in openbox (7-D, per-joint) and 4 arms stacked (28-D, per-arm: each arm a
subsystem reading none of the others). Times are end to end of LPVDS.fit_demos (data, mixtures,
solves, composition, check), median of --repeat runs, time.perf_counter.
"""

from __future__ import annotations

import argparse
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from lpvds.coordinator.backend import ZenohSubsystems  # noqa: E402
from lpvds.coordinator.replicas import ReplicatedSubsystems  # noqa: E402
from results import record  # noqa: E402
from lpvds.coordinator.local_workers import free_loopback_port  # noqa: E402
from lpvds import LPVDS, load_demos  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402
from lpvds.layout import groups  # noqa: E402
from lpvds.stacking import stack_arms  # noqa: E402
from lpvds.transport.zenoh_config import zenoh_config_json  # noqa: E402


def datasets():
    shared = ROOT.parent / "shared" / "data" / "panda_joint"
    tasks = [load_demos(p) for p in sorted(shared.glob("*.npz"))] or [load_demos(OPENBOX)]
    yield "openbox 7-D", load_demos(OPENBOX), "per-joint"
    d28 = stack_arms(tasks, 4)
    yield "4 arms 28-D", d28, groups(28, [list(range(7 * a, 7 * a + 7)) for a in range(4)], [[] for _ in range(4)])


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    with zenoh.open(zenoh.Config.from_json5(zenoh_config_json(listen=[endpoint]))) as session:
        procs = [subprocess.Popen([sys.executable, "-m", "lpvds.cli", "worker", "--connect", endpoint, "--id", f"b{k}",
                                   "--quiet"]) for k in range(args.workers)]
        try:
            probe = ZenohSubsystems(session, wait_for_workers=60)
            while len(probe.live_workers()) < args.workers:
                time.sleep(0.05)
            probe.close()
            rows = [f"{'data':<12} {'layout':<10} {'in-process s':>12} {'distributed s':>13} {'overhead':>8} "
                    f"{'replicas 2 s':>12} {'x dist.':>7} {'fit (all)':>10} {'certified':>9}"]
            print(rows[0], flush=True)
            for name, demos, layout in datasets():
                LPVDS(layout, max_rounds=1, check_samples=10).fit_demos(demos)  # warm-up
                local, remote, replicated, fits, certs = [], [], [], set(), set()
                for _ in range(args.repeat):
                    t0 = time.perf_counter()
                    a = LPVDS(layout).fit_demos(demos)
                    local.append(time.perf_counter() - t0)
                    backend = ZenohSubsystems(session, wait_for_workers=10)
                    t0 = time.perf_counter()
                    b = LPVDS(layout, backend=backend).fit_demos(demos)
                    remote.append(time.perf_counter() - t0)
                    backend.close()
                    rep = ReplicatedSubsystems(session, 2, wait_for_workers=10)
                    t0 = time.perf_counter()
                    c = LPVDS(layout, backend=rep).fit_demos(demos)
                    replicated.append(time.perf_counter() - t0)
                    rep.close()
                    assert not rep.disagreements, rep.disagreements   # honest workers agree
                    fits |= {round(e.fit_rel_error_, 6) for e in (a, b, c)}
                    certs |= {e.certificate_.certified for e in (a, b, c)}
                tl, tr, t2 = statistics.median(local), statistics.median(remote), statistics.median(replicated)
                lay = layout if isinstance(layout, str) else "per-arm"
                rows.append(f"{name:<12} {lay:<10} {tl:>12.3f} {tr:>13.3f} {100 * (tr / tl - 1):>7.1f}% "
                            f"{t2:>12.3f} {t2 / tr:>7.2f} {'/'.join(f'{f:.4f}' for f in sorted(fits)):>10} "
                            f"{str(certs == {True}):>9}")
                print(rows[-1], flush=True)
            rows.append(f"(median of {args.repeat}; {args.workers} workers; replicas 2: each subsystem on two of them)")
            record("distributed and replicated", rows)
        finally:
            for p in procs:
                p.send_signal(signal.SIGTERM)
            for p in procs:
                p.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
