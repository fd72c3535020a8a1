"""Defaults that scale: busy workers told from missing ones by their heartbeats, a time-out with its
own exit code and message, progress inside a long round, and the default layout chosen by n.

Real processes on loopback: `lpvds learn` as a subprocess, real workers (subsystem_worker.serve,
slowed by a sleep before each solve where the test needs a slow one), a silent "worker" process
that announces itself and takes queries but never answers nor beats, and, for the bounds on
heartbeats, a forging Zenoh session in the test. Nothing here asserts a time: the bench
(bench/bench_scale.py) measures; these check what is said and what the exit status is.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from conftest import make_demos  # noqa: E402
from lpvds.coordinator.backend import WorkerTimeout, ZenohSubsystems  # noqa: E402
from lpvds.coordinator.local_workers import free_loopback_port  # noqa: E402
from lpvds.transport.zenoh_config import zenoh_config_json  # noqa: E402
from lpvds import wire  # noqa: E402
from lpvds.learner import LPVDS, LocalSubsystems  # noqa: E402
from lpvds.subsystem import SolverSettings, SubsystemData  # noqa: E402
from subprocs import wait_line  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, TELEMETRY_ENABLED="false", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")

#: a real worker (subsystem_worker.serve) with the Zenoh configuration CONFIG (JSON5 text) whose solves
#: each sleep DELAY s first (time.sleep releases the interpreter: the heartbeat thread keeps beating,
#: every BEAT s)
SLOW_WORKER = r"""
import sys, time, zenoh
from lpvds.subsystem import SubsystemSolver
from lpvds.subsystem_worker.worker import serve
config, delay, beat, wid = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
solve = SubsystemSolver.solve
def slow(self, *a, **kw):
    time.sleep(delay)
    return solve(self, *a, **kw)
SubsystemSolver.solve = slow
serve(zenoh.Config.from_json5(config), worker_id=wid, heartbeat_s=beat)
"""

#: a "worker" that announces itself (liveliness token) and takes queries on its key, but never
#: answers them and sends no heartbeat: a hung or partitioned worker
SILENT_WORKER = r"""
import signal, sys, threading, zenoh
from lpvds.transport.zenoh_config import zenoh_config
held, stop = [], threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
with zenoh.open(zenoh_config(listen=[sys.argv[1]], role="worker")) as s:
    q = s.declare_queryable("lpvds/worker/silent/rpc", held.append)
    token = s.liveliness().declare_token("lpvds/worker/silent")
    print("ready", flush=True)
    stop.wait()
"""


def _start(procs, code, *args):
    p = subprocess.Popen([sys.executable, "-c", code, *map(str, args)], cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                         text=True)
    procs.append(p)
    return p


def _data(tmp_path, n=3) -> Path:
    d = make_demos(n, seed=5)
    path = tmp_path / "demos.npz"
    np.savez(path, x=np.array(d.x), x_dot=np.array(d.x_dot), t=np.array(d.t[0]), x_target=d.target)
    return path


def _learn(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "lpvds.cli", "learn", *map(str, args)], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def silent():
    """The endpoint of a silent worker (SILENT_WORKER) shared by the tests of this module."""
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    started: list = []
    wait_line(_start(started, SILENT_WORKER, ep), "ready")
    yield ep
    for p in started:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def test_a_slow_worker_that_beats_is_waited_for_past_the_timeout(procs, tmp_path):
    """Three subsystems queued on one worker whose every solve takes 1.5 s, --worker-timeout 1: the
    third query waits 3 s behind the others, and is waited for (the heartbeats say the worker is
    busy). Progress lines name the round, the subsystems done and what the worker is solving."""
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    wait_line(_start(procs, SLOW_WORKER, zenoh_config_json(listen=[ep], role="worker"), 1.5, 0.2, "slow"), "ready")
    r = _learn(_data(tmp_path), "--connect", ep, "--worker-timeout", "1", "--layout", "per-joint", "--rounds", "0",
               "--components", "2", "--out", tmp_path / "m.npz", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["certified"] is True and out["rounds"] == 1
    assert "silent" not in r.stderr and "goes to worker" not in r.stderr, r.stderr
    progress = [line for line in r.stderr.splitlines() if "subsystems done after" in line]
    assert progress, r.stderr   # on stderr with --json
    assert any(line.strip().startswith("round  0: ") and "/3 subsystems done" in line
               and "slow on subsystem" in line for line in progress), progress


def test_a_silent_worker_times_out_with_exit_4_naming_it(silent, tmp_path):
    """The only worker takes the setup and says nothing: after --worker-timeout the learn fails with
    exit 4 and one message naming the worker, the subsystem and the silence; nothing is written."""
    r = _learn(_data(tmp_path), "--connect", silent, "--worker-timeout", "1", "--components", "2",
               "--out", tmp_path / "m.npz", "--json")
    assert r.returncode == 4, r.stderr
    err = r.stderr.strip().splitlines()[-1]
    assert err.startswith("lpvds learn: error: worker silent went silent holding subsystem "), err
    assert "no heartbeat or answer for 1." in err and "no other worker is left" in err
    assert "--worker-timeout" in err and "Traceback" not in r.stderr
    assert r.stdout == "" and not (tmp_path / "m.npz").exists()
    helptext = subprocess.run([sys.executable, "-m", "lpvds.cli", "learn", "--help"], cwd=ROOT, env=ENV,
                              capture_output=True, text=True, timeout=60).stdout
    assert "4 worker time-out" in " ".join(helptext.split())


@pytest.mark.parametrize("forged, expect", [
    ("this job", "reporting itself busy"),          # counted, but bounded by max_busy
    ("another job", "went silent"),                 # not counted
    ("no token", "went silent"),                    # a worker id with no liveliness token: not counted
    ("other name", "went silent"),                  # names another worker than the key it comes on
    ("the job id", "went silent"),                  # the job id, not its tag: a coordinator's secret too
])
def test_forged_heartbeats_extend_a_wait_only_so_far(silent, forged, expect):
    """Someone publishes heartbeats for the silent worker every 50 ms. The coordinator counts only
    those that name this job, come on the key of a live worker and name that worker; and those it
    counts keep a query alive at most max_busy after the worker last delivered."""
    ep = silent
    mine = f"tcp/127.0.0.1:{free_loopback_port()}"   # the forger connects to the coordinator itself
    with zenoh.open(zenoh.Config.from_json5(zenoh_config_json(connect=[ep], listen=[mine]))) as session, \
            zenoh.open(zenoh.Config.from_json5(zenoh_config_json(connect=[mine]))) as forger:
        backend = ZenohSubsystems(session, worker_timeout=0.5, max_busy=2.0, wait_for_workers=30)
        deadline = time.monotonic() + 30
        while "silent" not in backend.live_workers():
            assert time.monotonic() < deadline
            time.sleep(0.05)
        stop = threading.Event()
        key, name, job = {"this job": ("silent", "silent", backend.tag), "another job": ("silent", "silent", "a" * 32),
                          "no token": ("ghost", "ghost", backend.tag),
                          "other name": ("silent", "ghost", backend.tag),
                          "the job id": ("silent", "silent", backend.job)}[forged]

        def beat():
            seq = 0
            while not stop.wait(0.05):
                seq += 1
                forger.put(f"lpvds/worker/{key}/progress", wire.encode_progress(name, seq, 0, 1, [job], job, 0, 0.1))

        thread = threading.Thread(target=beat, daemon=True)
        thread.start()
        x = np.linspace(-1, 1, 40)[:, None]
        try:
            with pytest.raises(WorkerTimeout, match=expect) as e:
                backend.start([SubsystemData(x, np.zeros((40, 0)), -x, np.ones(1))], SolverSettings(n_components=1))
        finally:
            stop.set()
            thread.join(5)
            backend.close()
    assert "worker silent" in str(e.value) and "subsystem 0 (its setup)" in str(e.value)
    if forged == "this job":
        assert backend.heartbeats > 0
    else:
        assert backend.heartbeats == 0 and backend.heartbeats_ignored > 0


def test_progress_in_process_and_the_default_layout_by_demos(tmp_path):
    """In this process (LocalSubsystems) the progress hook hears each long call; `lpvds learn`'s
    default layout is auto from 4 demos on, with fewer one subsystem (said on a line of its own)."""
    heard = []
    backend = LocalSubsystems(on_progress=heard.append, progress_every=0.01)
    try:
        LPVDS("per-joint", n_components=2, max_rounds=1, check_samples=1000, backend=backend).fit_demos(make_demos(3))
    finally:
        backend.close()
    rounds = [p for p in heard if p.phase == "round"]
    assert rounds and all(0 <= p.done < p.total == 3 for p in rounds)
    assert rounds[0].describe().startswith(f"round {rounds[0].round:2d}: ")

    d = make_demos(8, seed=2)
    for demos, layout in ((4, "auto"), (3, "monolithic")):   # the boundary (lpvds.layout.AUTO_MIN_DEMOS)
        path = tmp_path / f"d{demos}.npz"
        np.savez(path, x=np.array(d.x[:demos]), x_dot=np.array(d.x_dot[:demos]), t=np.array(d.t[0]),
                 x_target=d.target)
        r = _learn(path, "--workers", "0", "--components", "2", "--rounds", "0", "--max-points", "600",
                   "--out", tmp_path / "m.npz", "--json")
        assert r.returncode in (0, 3), r.stderr
        assert json.loads(r.stdout)["layout"] == layout
        said = ("proposed from how the demos differ" if layout == "auto" else "auto needs at least 4 demos, 3 given")
        assert f"layout: {layout}, the default ({said}" in r.stderr, r.stderr


def test_readme_commands_for_28_joints(tmp_path):
    """The README's lines, exactly as typed, from a folder laid out like the clone root."""
    (tmp_path / "lpvds" / "examples").mkdir(parents=True)
    (tmp_path / "lpvds" / "examples" / "openbox.npz").symlink_to(ROOT / "lpvds" / "examples" / "openbox.npz")
    lpvds = str(Path(sys.executable).with_name("lpvds"))
    for line in ("lpvds stack lpvds/examples/openbox.npz --arms 4 --out s28.npz",
                 "lpvds learn s28.npz --out m28.npz"):
        argv = line.split()
        r = subprocess.run([lpvds, *argv[1:]], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, (line, r.stdout[-2000:], r.stderr[-2000:])
    assert "layout: auto, the default (proposed from how the demos differ" in r.stdout
    assert "certified: margin" in r.stdout and (tmp_path / "m28.npz").is_file()


def test_heartbeats_pass_the_routers_access_control(procs, tmp_path):
    """Through `lpvds router --tls ... --acl` (the rules `lpvds certs` writes), a worker's heartbeats
    reach the coordinator: a solve that takes 3 × the worker time-out is waited for. Another coordinator
    identity, which the ACL lets hear every heartbeat, hears them too, and learns no job id from them."""
    pytest.importorskip("cryptography")
    from lpvds.transport.tls import TlsFiles
    from lpvds.transport.zenoh_config import open_session, zenoh_config
    from lpvds.negotiation import SolveRequest
    certs = tmp_path / "tls"
    r = subprocess.run([sys.executable, "-m", "lpvds.cli", "certs", str(certs), "--name", "router", "--host",
                        "router=127.0.0.1", "--name", "coordinator", "--name", "coordinator-2", "--name", "worker-1"],
                       cwd=ROOT, env=ENV,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    ep = f"tls/127.0.0.1:{free_loopback_port()}"
    router = subprocess.Popen([sys.executable, "-m", "lpvds.cli", "router", "--listen", ep, "--tls", str(certs),
                               "--tls-name", "router", "--acl", str(certs / "acl.json5")], cwd=ROOT, env=ENV,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    procs.append(router)
    wait_line(router, "listening")
    conf = zenoh_config_json(connect=[ep], role="worker", tls=TlsFiles(certs, "worker-1"))
    wait_line(_start(procs, SLOW_WORKER, conf, 1.5, 0.2, "worker-1"), "ready")
    x = np.linspace(-1, 1, 40)[:, None]
    overheard = []
    with open_session(zenoh_config(connect=[ep], role="coordinator", tls=TlsFiles(certs, "coordinator"))) as session, \
            open_session(zenoh_config(connect=[ep], role="coordinator", tls=TlsFiles(certs, "coordinator-2"))) as other:
        sub = other.declare_subscriber("lpvds/worker/*/progress", lambda s: overheard.append(s.payload.to_bytes()))
        backend = ZenohSubsystems(session, worker_timeout=0.5, wait_for_workers=30)
        try:
            backend.start([SubsystemData(x, np.zeros((40, 0)), -x, np.ones(1))], SolverSettings(n_components=1))
            sols = backend([SolveRequest(0, 0, -np.eye(1), None)])
        finally:
            backend.close()
            sub.undeclare()
    assert sols[0].fit >= 0 and backend.timeouts == 0 and backend.losses == 0
    assert backend.heartbeats > 0 and backend.heartbeats_ignored == 0
    heard = [wire.decode_progress(p) for p in overheard]
    assert heard and any(backend.tag in h["jobs"] for h in heard)             # the other coordinator hears them ...
    assert not any(backend.job.encode() in p for p in overheard)              # ... and no job id in any of them
