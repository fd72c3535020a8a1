"""Process hygiene, with real processes: the local workers of `lpvds learn --workers N` die with it
however it is stopped (SIGTERM, SIGHUP, SIGINT, SIGKILL), `lpvds simulate --serve` stops its viewer,
with --json nothing but the JSON document reaches stdout when a worker is lost, and product files
get the usual mode (0o666 less the umask), not mkstemp's 0o600.

Processes are found by their real pids (children of the job from /proc/*/stat), never by command
lines (forked workers share their parent's); every wait is on an event, with a deadline."""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from lpvds.examples import OPENBOX
from lpvds.procs import alive, children, new_file_mode

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and PR_SET_PDEATHSIG are Linux's")
ENV = dict(os.environ, TELEMETRY_ENABLED="false", PYTHONPATH=str(ROOT))


class Proc:
    """A started ``lpvds ...`` whose stdout and stderr lines are read as they come."""

    started: list[int] = []

    def __init__(self, *args):
        self.p = subprocess.Popen([sys.executable, "-m", "lpvds.cli", *map(str, args)], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True, cwd=ROOT, env=ENV,
                                  start_new_session=True)
        self.pid = self.p.pid
        Proc.started.append(self.pid)
        self.out: list[str] = []
        self.err: list[str] = []
        self._lines: queue.Queue = queue.Queue()
        self._readers = [threading.Thread(target=self._read, args=(s, sink), daemon=True)
                         for s, sink in ((self.p.stdout, self.out), (self.p.stderr, self.err))]
        for t in self._readers:
            t.start()

    def _read(self, stream, sink):
        for line in stream:
            sink.append(line)
            self._lines.put(line)

    def wait_line(self, pattern: str, timeout: float = 90.0) -> re.Match:
        """The first line (stdout or stderr, from here on) matching ``pattern``."""
        rx, deadline = re.compile(pattern), time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self._lines.get(timeout=0.2)
            except queue.Empty:
                if self.p.poll() is not None and all(not t.is_alive() for t in self._readers) and self._lines.empty():
                    break
                continue
            if m := rx.search(line):
                return m
        pytest.fail(f"no line matching {pattern!r} (exit {self.p.poll()}); stderr:\n{''.join(self.err)[-3000:]}")

    def finish(self, timeout: float = 120.0) -> int:
        rc = self.p.wait(timeout)
        for t in self._readers:
            t.join(5)
        return rc


def wait_until(cond, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"not within {timeout:g} s: {what}")
        time.sleep(0.05)


def listening(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        return True
    except OSError:
        return False


@pytest.fixture(autouse=True)
def _no_leftovers():
    """Whatever a failed test leaves running is ended (by the pids this file started)."""
    yield
    for pid in Proc.started:
        for kid in children(pid):
            os.kill(kid, signal.SIGKILL)
        if alive(pid):
            os.kill(pid, signal.SIGKILL)
    Proc.started.clear()


@pytest.fixture(scope="module")
def data_28d(tmp_path_factory):
    """4 stacked arms (28-D, per-joint: 28 subsystems): rounds take tens of seconds, so the job is
    certainly running when the signal comes."""
    from lpvds.data import load_demos
    from lpvds.stacking import stack_arms
    d = stack_arms([load_demos(OPENBOX)], 4, offset_s=2.0)
    path = tmp_path_factory.mktemp("data") / "arms4.npz"
    np.savez(path, q=np.stack(d.x), dq=np.stack(d.x_dot), t=np.stack(d.t), q_target=d.target, names=np.array(d.names))
    return path


STOPS = {signal.SIGTERM: 143, signal.SIGHUP: 129, signal.SIGINT: 130, signal.SIGKILL: -signal.SIGKILL}


@pytest.mark.parametrize("sig", list(STOPS), ids=lambda s: signal.Signals(s).name)
def test_learn_stopped_leaves_no_worker_and_no_model(tmp_path, data_28d, sig):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    job = Proc("learn", data_28d, "--workers", "2", "--layout", "per-joint", "--out", out_dir / "m.npz")
    job.wait_line(r"coordinator: subsystem \d+ ready on worker")  # the job is under way
    workers = wait_until(lambda: k if len(k := children(job.pid)) == 2 else None, 10, "2 worker processes")
    assert all(alive(w) for w in workers)
    os.kill(job.pid, sig)
    wait_until(lambda: not any(alive(p) for p in (job.pid, *workers)), 5.0,
               f"learn {job.pid} and its workers {workers} gone after {signal.Signals(sig).name}")
    rc = job.finish(10)
    err = "".join(job.err)
    assert rc == STOPS[sig], err[-2000:]
    if sig in (signal.SIGTERM, signal.SIGHUP):
        assert f"lpvds learn: stopped by {signal.Signals(sig).name}" in err
    assert "Traceback" not in err
    assert list(out_dir.iterdir()) == []  # no model, no temporary file


def test_learn_in_process_stopped_writes_neither_model_nor_recording(tmp_path, data_28d):
    """--workers 0 --rerun: SIGTERM while solving leaves no model, no recording and no temporary file."""
    pytest.importorskip("rerun")
    job = Proc("learn", data_28d, "--workers", "0", "--layout", "per-joint", "--rerun", "--rrd", tmp_path / "solve.rrd",
               "--out", tmp_path / "m.npz")   # per-joint: the 28-D default is auto, done in seconds
    wait_until(lambda: list(tmp_path.glob(".solve.*.tmp.rrd")), 60, "the recording's temporary file (the solve began)")
    os.kill(job.pid, signal.SIGTERM)
    assert job.finish(10) == 143, "".join(job.err)[-2000:]
    assert "lpvds learn: stopped by SIGTERM" in "".join(job.err)
    assert list(tmp_path.iterdir()) == []


def test_popen_workers_die_with_a_killed_parent(tmp_path):
    """The non-fork path: `lpvds worker` processes (subprocess.Popen) get the parent-death signal too."""
    script = tmp_path / "parent.py"
    script.write_text(
        "import time, zenoh\n"
        "from lpvds.coordinator.local_workers import LocalWorkers, free_loopback_port\n"
        "from lpvds.transport.zenoh_config import zenoh_config_json\n"
        "ep = f'tcp/127.0.0.1:{free_loopback_port()}'\n"
        "session = zenoh.open(zenoh.Config.from_json5(zenoh_config_json(listen=[ep])))\n"
        "workers = LocalWorkers(2, ep)\n"
        "print(*[p.pid for p in workers.procs], flush=True)\n"
        "while sum(r.ok is not None for r in session.liveliness().get('lpvds/worker/*', timeout=1)) < 2:\n"
        "    time.sleep(0.05)\n"
        "print('ready', flush=True)\n"
        "time.sleep(300)\n")
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, cwd=ROOT, env=ENV, start_new_session=True)
    Proc.started.append(parent.pid)
    pids = [int(v) for v in parent.stdout.readline().split()]
    assert len(pids) == 2 and sorted(pids) == children(parent.pid)
    assert parent.stdout.readline().strip() == "ready", parent.stderr.read() if parent.poll() is not None else ""
    assert all(alive(p) for p in pids)
    os.kill(parent.pid, signal.SIGKILL)
    wait_until(lambda: not any(alive(p) for p in pids), 5.0, f"workers {pids} gone after their parent's SIGKILL")
    parent.wait(5)


def test_learn_json_stdout_is_only_the_document_when_a_worker_is_lost(tmp_path):
    model = tmp_path / "m.npz"
    job = Proc("learn", OPENBOX, "--workers", "2", "--out", model, "--json")
    job.wait_line(r"coordinator: subsystem \d+ ready on worker")
    victim = children(job.pid)[0]
    os.kill(victim, signal.SIGKILL)
    rc = job.finish(120)
    err = "".join(job.err)
    assert rc == 0, err[-2000:]
    doc = json.loads("".join(job.out))  # the whole of stdout: one JSON document, nothing else
    assert doc["certified"] is True and doc["out"] == str(model)
    assert re.search(rf"coordinator: .*local-{job.pid}-\d.*goes to worker local-{job.pid}-\d", err), err[-2000:]
    assert stat.S_IMODE(model.stat().st_mode) == new_file_mode()  # not mkstemp's 0o600


# -- simulate --serve ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def model_7d(tmp_path_factory):
    pytest.importorskip("pinocchio")
    pytest.importorskip("rerun")
    path = tmp_path_factory.mktemp("model") / "openbox.npz"
    r = subprocess.run([sys.executable, "-m", "lpvds.cli", "learn", str(OPENBOX), "--out", str(path), "--quiet",
                        "--workers", "0"], capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=300)
    assert r.returncode == 0, r.stderr
    return path


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGKILL], ids=lambda s: signal.Signals(s).name)
def test_simulate_serve_stops_its_viewer(model_7d, sig):
    sim = Proc("simulate", model_7d, "--data", OPENBOX, "--serve", "--seconds", "1")
    m = sim.wait_line(r"rerun web viewer: http://127\.0\.0\.1:(\d+)/\?url=rerun\+http://127\.0\.0\.1:(\d+)/proxy")
    ports = [int(m.group(1)), int(m.group(2))]
    viewers = children(sim.pid)
    assert len(viewers) == 1 and all(listening(p) for p in ports)
    os.kill(sim.pid, sig)
    wait_until(lambda: not alive(viewers[0]) and not any(listening(p) for p in ports), 5.0,
               f"viewer {viewers[0]} and ports {ports} gone after {signal.Signals(sig).name}")
    rc = sim.finish(10)
    assert rc == (-signal.SIGKILL if sig == signal.SIGKILL else 128 + sig), "".join(sim.err)
    if sig != signal.SIGKILL:
        assert f"stopped by {signal.Signals(sig).name}" in "".join(sim.err)


def test_recordings_get_the_usual_mode(tmp_path):
    pytest.importorskip("rerun")
    from lpvds.runtime import viz
    rec = viz.open_recording(rrd=tmp_path / "r.rrd")
    path = viz.close_recording(rec)
    assert stat.S_IMODE(path.stat().st_mode) == new_file_mode() and new_file_mode() != 0o600
