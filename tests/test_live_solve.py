"""Live solve monitoring, with real processes: `lpvds learn ... --rerun --serve` prints the viewer's
URL before the first round, and each round is in the served stream as soon as its line is printed.

The stream is read back with Rerun's own tools, as a second viewer would: the rerun CLI subscribed to
the served gRPC proxy (``rerun --save FILE URL``, bound to 127.0.0.1) writes what it receives, and
``rerun.chunk.RrdReader`` reads that file while the learn is frozen mid-solve (SIGSTOP after the
line of round 1: deterministic, no sleeps), so what is read was there before the learn ended.
In process (``--workers 0``) and over Zenoh (the default local workers), each run as the README types
it, from a folder where lpvds/examples/openbox.npz resolves as in a clone; and a worker lost mid-solve
shows in the recording as re-sends."""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from lpvds.examples import OPENBOX
from subprocs import wait_line

rr = pytest.importorskip("rerun")
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SIGSTOP/SIGCONT, /proc")

ROOT = Path(__file__).resolve().parents[1]
# analytics off for the rerun CLI processes (runtime.serve.rerun_env); lpvds found as a user finds it
ENV = dict(os.environ, TELEMETRY_ENABLED="false", CI="1", PYTHONPATH=str(ROOT),
           PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
README_LIVE = {"zenoh": "lpvds learn lpvds/examples/openbox.npz --layout per-joint --out model.npz --rerun --serve",
               "in-process": "lpvds learn lpvds/examples/openbox.npz --layout per-joint --out model.npz --rerun --serve "
                             "--workers 0"}


def _clone_like(tmp_path: Path) -> Path:
    (tmp_path / "lpvds").symlink_to(ROOT / "lpvds")
    return tmp_path


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _lines_until(proc, needle: str, seen: list[str], timeout: float = 120.0) -> str:
    """subprocs.wait_line, keeping every line in ``seen``; returns the line with the needle."""
    got = wait_line(proc, needle, timeout)
    seen.extend(got)
    return got[-1]


def stream_rows(path: Path) -> tuple[Counter, list[str]]:
    """Rows per entity of the recording in ``path`` (not the static style rows), and the origins of the
    views in its blueprint, read with rerun.chunk.RrdReader."""
    import warnings
    from rerun.chunk import RrdReader
    with warnings.catch_warnings():   # a stream being written has no footer yet: read it whole, as is
        warnings.simplefilter("ignore")
        reader = RrdReader(path)
    rows = Counter()
    for chunk in reader.stream():
        if not chunk.is_static:
            rows[chunk.entity_path] += chunk.num_rows
    origins = []
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if name.endswith("space_origin"):
                    origins += [str(v) for v in batch.column(name).to_pylist() if v is not None]
    return rows, origins


def _flatten(values) -> list[str]:
    out = []
    for v in values:
        out += _flatten(v) if isinstance(v, list) else [str(v)]
    return out


def _wait_for(fn, timeout: float, what: str):
    """Poll ``fn`` (reading the subscriber's file) until it returns a true value, or fail naming ``what``."""
    deadline, last = time.monotonic() + timeout, None
    while time.monotonic() < deadline:
        try:
            last = fn()
        except (OSError, ValueError, RuntimeError) as e:  # the file may not exist or end mid-message yet
            last = e
        else:
            if last:
                return last
        time.sleep(0.2)
    raise AssertionError(f"{what}: last read {last!r}")


@pytest.mark.parametrize("where", ["in-process", "zenoh"])
def test_rounds_are_in_the_served_stream_while_the_learn_runs(tmp_path, where):
    from lpvds.runtime.serve import rerun_cli
    out = _clone_like(tmp_path) / "model.npz"
    learn = subprocess.Popen(shlex.split(README_LIVE[where]), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, text=True, cwd=tmp_path, env=ENV, start_new_session=True)
    sub = None
    seen: list[str] = []
    try:
        url_line = _lines_until(learn, "rerun web viewer: ", seen)
        assert not any(s.startswith("round ") for s in seen), seen       # the URL comes before the first round
        grpc_url = url_line.split("?url=", 1)[1].split()[0]
        assert grpc_url.startswith("rerun+http://127.0.0.1:") and "127.0.0.1:" in url_line.split("?url=")[0]
        live = tmp_path / "live.rrd"
        sub = subprocess.Popen([rerun_cli(), "--save", str(live), "--bind", "127.0.0.1", "--port", str(_free_port()),
                                grpc_url], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               stdin=subprocess.DEVNULL, start_new_session=True)
        # round 2's line: rounds 0 and 1 were flushed to the viewer well before (a flush waits at most 2 s
        # for the viewer; what is still in flight when the learn is stopped arrives after SIGCONT)
        _lines_until(learn, "round  2 ", seen)
        os.kill(learn.pid, signal.SIGSTOP)   # mid-solve: the learn cannot go on (nor finish) until SIGCONT
        try:
            need = ("/solve/fit/proposals", "/solve/negotiation/primal", "/solve/negotiation/dual",
                    "/solve/margin/composition", "/solve/solve_s/s0", "/solve/solve_s/s6", "/solve/subsystem_fit/s3",
                    "/solve/workers/resends")

            def two_rounds():   # the subscriber writes chunks as they come: wait until it has them all
                rows, origins = stream_rows(live)
                return (rows, origins) if all(rows[p] >= 2 for p in need) and rows["/solve/log"] >= 2 and origins \
                    else None
            rows, origins = _wait_for(two_rounds, 30.0, "every entity of rounds 0 and 1 in the served stream")
            assert not out.exists() and not any("model written" in s for s in seen)  # the learn is still running
            busy = [p for p in rows if p.startswith("/solve/workers/busy_s/")]
            if where == "in-process":
                assert busy == ["/solve/workers/busy_s/this_process"], busy
            else:   # which worker solved what: the local workers (one per core, 7 subsystems)
                started = int(next(s for s in seen if "local workers on" in s).split("started ")[1].split()[0])
                assert 1 <= len(busy) <= started and all("/local-" in p for p in busy), (busy, started)
            assert rows["/solve/log"] >= 2
            # the solve view is the one shown: a solve blueprint, no simulation views
            origins = _flatten(origins)
            assert any("solve/fit" in o for o in origins) and not any("joints" in o or "world" in o for o in origins)
        finally:
            os.kill(learn.pid, signal.SIGCONT)
        _lines_until(learn, "model written", seen)
        _lines_until(learn, "rerun web viewer: still serving", seen)   # --serve: it keeps serving
        rounds = sum(s.startswith("round ") for s in seen)
        assert out.exists() and rounds >= 2
        rows = _wait_for(lambda: (r := stream_rows(live)[0])["/solve/margin/lmi_s6"] >= 1 and r, 30.0,
                         "the final certificate's margins in the served stream")
        assert rows["/solve/fit/proposals"] == rounds and rows["/solve/fit/certified"] >= 1
        time.sleep(3.5)   # longer than the "still working" ticker's 3 s: the done learn says nothing more
    finally:
        for p in (learn, sub):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGCONT)
                os.killpg(p.pid, signal.SIGTERM)
        for p in (learn, sub):
            if p is not None:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait(5)
    assert learn.returncode == 128 + signal.SIGTERM or learn.returncode == -signal.SIGTERM, (learn.returncode, seen[-5:])
    rest = learn.stdout.read() if learn.stdout is not None else ""
    assert "still working" not in rest, rest[-2000:]   # serving after the work is done: quiet


def _column_values(path: Path, entity: str, column: str) -> list:
    """Values of ``column`` in the (non-static) rows of ``entity``, in the order stored, read with RrdReader."""
    import warnings
    from rerun.chunk import RrdReader
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = RrdReader(path)
    out = []
    for chunk in reader.stream():
        if chunk.entity_path == entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            out += _flatten(batch.column(column).to_pylist())
    return out


def test_a_lost_worker_shows_as_re_sends_in_the_solve(tmp_path):
    """Over Zenoh, a worker SIGKILLed after round 1: the recording's log names the re-send, the re-send
    count is positive, and the rounds after it were solved by the one worker left."""
    from lpvds.procs import children
    rrd = tmp_path / "solve.rrd"
    learn = subprocess.Popen([sys.executable, "-m", "lpvds.cli", "learn", str(OPENBOX), "--out", str(tmp_path / "m.npz"),
                              "--rerun", "--rrd", str(rrd), "--workers", "2", "--rounds", "4", "--layout", "per-joint"], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True, cwd=tmp_path, env=ENV,
                             start_new_session=True)
    seen: list[str] = []
    try:
        _lines_until(learn, "round  1 ", seen)
        victim = children(learn.pid)[0]
        os.kill(victim, signal.SIGKILL)
        _lines_until(learn, "rerun recording written to", seen)
        assert learn.wait(60) == 0, seen[-20:]
    finally:
        if learn.poll() is None:
            os.killpg(learn.pid, signal.SIGKILL)
            learn.wait(10)
    resends = [float(v) for v in _column_values(rrd, "/solve/workers/resends", "Scalars:scalars")]
    assert sum(resends) >= 1 and all(v >= 0 for v in resends), resends
    log = _column_values(rrd, "/solve/log", "TextLog:text")
    assert any("goes to worker" in m for m in log), log
    assert any("re-sent after a loss" in m for m in log), log
    last = next(m for m in reversed(log) if m.startswith("round "))
    assert last.count("local-") == 1, last    # the last round: all subsystems on the worker left
