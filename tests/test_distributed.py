"""Coordinator and subsystem workers as real processes talking Zenoh on loopback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from lpvds.coordinator.backend import ZenohSubsystems  # noqa: E402
from lpvds.coordinator.local_workers import free_loopback_port  # noqa: E402
from lpvds import LPVDS, load_demos  # noqa: E402
from lpvds.errors import LPVDSError  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402
from lpvds.transport.zenoh_config import zenoh_config_json  # noqa: E402


def start_worker(endpoint: str, wid: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "lpvds.cli", "worker", "--connect", endpoint, "--id", wid],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.fixture
def coordinator_session():
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    with zenoh.open(zenoh.Config.from_json5(zenoh_config_json(listen=[endpoint]))) as session:
        yield session, endpoint


@pytest.fixture
def workers(coordinator_session):
    _, endpoint = coordinator_session
    procs = {f"w{k}": start_worker(endpoint, f"w{k}") for k in range(3)}
    yield procs
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs.values():
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()


def wait_for(backend, n, timeout=60.0):
    live = backend.wait_until(lambda live: len(live) >= n, timeout)   # woken by each liveliness change
    assert len(live) >= n, f"only {live} of {n} workers came up"


@pytest.fixture(scope="module")
def openbox():
    return load_demos(OPENBOX)


@pytest.fixture(scope="module")
def in_process(openbox):
    return LPVDS("per-joint").fit_demos(openbox)


def test_three_workers_solve_openbox(coordinator_session, workers, openbox, in_process):
    session, endpoint = coordinator_session
    published, probed, got_job = [], threading.Event(), threading.Event()

    def on_sample(s):
        if str(s.key_expr) == "lpvds/job/probe/decomposition":
            probed.set()
        else:
            published.append(s.payload.to_bytes())
            got_job.set()

    with zenoh.open(zenoh.Config.from_json5(zenoh_config_json(connect=[endpoint]))) as listener:
        sub = listener.declare_subscriber("lpvds/job/**/decomposition", on_sample)
        backend = ZenohSubsystems(session, wait_for_workers=60)
        wait_for(backend, 3)
        # the listener's subscription has reached the coordinator once a put from its session arrives
        deadline = time.monotonic() + 30
        while not probed.is_set():
            assert time.monotonic() < deadline, "the listener never received the coordinator's probe"
            session.put("lpvds/job/probe/decomposition", b"probe")
            probed.wait(0.05)
        est = LPVDS("per-joint", backend=backend).fit_demos(openbox)
        backend.close()
        assert got_job.wait(30), "the decomposition never reached the listener"
        sub.undeclare()
    assert est.certificate_.certified
    assert set(backend.assignment.values()) == {"w0", "w1", "w2"}  # 7 subsystems spread over 3 workers
    from lpvds.wire import decode_decomposition
    job, layout = decode_decomposition(published[0])
    assert job == backend.job and layout.to_dict() == est.layout_.to_dict()
    assert est.fit_rel_error_ == pytest.approx(in_process.fit_rel_error_, rel=1e-6)
    q = np.concatenate(openbox.x)[::50]
    # σ is the solution of a quadratic programme (Clarabel, to 1e-11): equal to ~1e-5 of the velocities
    np.testing.assert_allclose(est.predict(q), in_process.predict(q), atol=1e-5)


def test_worker_killed_mid_job(coordinator_session, workers, openbox, in_process):
    session, _ = coordinator_session
    events = []
    backend = ZenohSubsystems(session, wait_for_workers=60, on_event=events.append)
    wait_for(backend, 3)

    def kill_at_round(r):
        if r.round == 2:
            workers["w1"].send_signal(signal.SIGKILL)

    est = LPVDS("per-joint", backend=backend, on_round=kill_at_round).fit_demos(openbox)
    backend.close()
    assert workers["w1"].wait(5) == -signal.SIGKILL
    assert est.certificate_.certified
    assert backend.losses >= 1 and "w1" not in backend.assignment.values()
    assert any("w1" in e for e in events)
    assert est.fit_rel_error_ == pytest.approx(in_process.fit_rel_error_, rel=1e-6)


def test_worker_started_after_the_coordinator(coordinator_session, openbox):
    session, endpoint = coordinator_session
    backend = ZenohSubsystems(session, wait_for_workers=60)
    assert backend.live_workers() == []
    late = start_worker(endpoint, "late")
    try:
        est = LPVDS("per-joint", backend=backend, max_rounds=2).fit_demos(openbox)
        assert est.certificate_.certified and set(backend.assignment.values()) == {"late"}
    finally:
        backend.close()
        late.send_signal(signal.SIGTERM)
        assert late.wait(10) == 0  # SIGTERM: a clean exit


def test_no_workers_fails_with_a_clear_message(coordinator_session, small_demos):
    session, _ = coordinator_session
    backend = ZenohSubsystems(session, wait_for_workers=1.0)
    # it gives up after the wait it was given, and says so (how long that takes is not a test's business)
    with pytest.raises(LPVDSError, match=r"no subsystem workers answered on .* within 1 s"):
        LPVDS("per-joint", backend=backend).fit_demos(small_demos)
    backend.close()


def test_cli_connect_without_workers(tmp_path):
    port = free_loopback_port()
    r = subprocess.run([sys.executable, "-m", "lpvds.cli", "learn", str(OPENBOX), "--out", str(tmp_path / "m.npz"),
                        "--connect", f"tcp/127.0.0.1:{port}", "--worker-timeout", "1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no subsystem workers" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "m.npz").exists()


def test_worker_answers_junk_with_an_error_and_keeps_serving(coordinator_session, workers):
    session, _ = coordinator_session
    backend = ZenohSubsystems(session, wait_for_workers=60)
    wait_for(backend, 3)
    for payload in (b"junk", b"\x81\xa1v\x07"):
        replies = list(session.get("lpvds/worker/w0/rpc", payload=payload, timeout=10))
        assert len(replies) == 1 and replies[0].err is not None
        reason = replies[0].err.payload.to_bytes().decode()
        assert "msgpack" in reason or "version" in reason
    assert "w0" in backend.live_workers()
    backend.close()


def test_embedded_workers_cli(tmp_path):
    out = tmp_path / "m.npz"
    r = subprocess.run([sys.executable, "-m", "lpvds.cli", "learn", str(OPENBOX), "--out", str(out), "--workers", "2",
                        "--json", "--rounds", "4"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    import json
    assert json.loads(r.stdout)["certified"] is True and out.exists()
    # that no worker outlives the job is tested by pid in tests/test_processes.py


DEPLOY = __import__("pathlib").Path(__file__).resolve().parents[1] / "deploy"


@pytest.mark.parametrize("name", sorted(p.name for p in DEPLOY.glob("*.json5")))
def test_deploy_configs_parse_and_stay_off_multicast(name):
    text = (DEPLOY / name).read_text()
    zenoh.Config.from_file(str(DEPLOY / name))
    assert "0.0.0.0" not in text and "[::]" not in text


def test_worker_through_a_router(small_demos, tmp_path):
    """Router (a Python session in router mode), a client-mode worker and the coordinator on loopback."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = subprocess.Popen([sys.executable, "-m", "lpvds.cli", "router", "--listen", endpoint],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert "listening" in router.stdout.readline()
        worker = subprocess.Popen([sys.executable, "-m", "lpvds.cli", "worker", "--mode", "client", "--connect", endpoint,
                                   "--id", "remote"], stdout=subprocess.DEVNULL)
        try:
            with zenoh.open(zenoh.Config.from_json5(zenoh_config_json(mode="client", connect=[endpoint]))) as s:
                backend = ZenohSubsystems(s, wait_for_workers=60)
                est = LPVDS("per-joint", backend=backend, n_components=2, max_rounds=2).fit_demos(small_demos)
                backend.close()
            assert est.certificate_.certified and set(backend.assignment.values()) == {"remote"}
        finally:
            worker.send_signal(signal.SIGTERM)
            assert worker.wait(10) == 0
    finally:
        router.send_signal(signal.SIGTERM)
        assert router.wait(10) == 0


@pytest.mark.slow
def test_twenty_kill_a_worker_runs_lose_no_job():
    sys.path.insert(0, str(DEPLOY.parent / "bench"))
    import kill_loop
    assert kill_loop.main(["--runs", "20"]) == 0


def test_two_jobs_at_once_on_the_same_workers(coordinator_session, workers, small_demos, small_demos_4d):
    """Two coordinators' jobs interleave on the same workers; each gets its own answers."""
    session, _ = coordinator_session
    probe = ZenohSubsystems(session, wait_for_workers=60)
    wait_for(probe, 3)
    probe.close()
    results, errors = {}, []

    def job(name, demos):
        try:
            backend = ZenohSubsystems(session, wait_for_workers=10)
            results[name] = (LPVDS("per-joint", backend=backend, n_components=2).fit_demos(demos), backend.job)
            backend.close()
        except Exception as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=job, args=a) for a in (("3d", small_demos), ("4d", small_demos_4d))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    assert results["3d"][1] != results["4d"][1]
    for name, demos in (("3d", small_demos), ("4d", small_demos_4d)):
        est = results[name][0]
        alone = LPVDS("per-joint", n_components=2).fit_demos(demos)
        assert est.certificate_.certified and est.model_.n == demos.n
        assert est.fit_rel_error_ == pytest.approx(alone.fit_rel_error_, rel=1e-6)


def test_a_job_started_before_its_workers_gives_work_to_all_that_come_together(coordinator_session, small_demos):
    """The coordinator waits for its first worker, then until no new one has come for 1 s: two workers
    started together both get subsystems (not all of them the first to announce itself)."""
    session, endpoint = coordinator_session
    backend = ZenohSubsystems(session, wait_for_workers=60)
    procs = []

    def late_workers():
        procs.append(start_worker(endpoint, "a0"))
        procs.append(start_worker(endpoint, "a1"))

    threading.Thread(target=late_workers, daemon=True).start()
    try:
        est = LPVDS("per-joint", n_components=2, max_rounds=1, check_samples=500, backend=backend).fit_demos(small_demos)
    finally:
        backend.close()
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(10)
    assert est.certificate_.certified
    assert set(backend.assignment.values()) == {"a0", "a1"}, backend.assignment


def test_a_sole_worker_frozen_mid_job_is_a_time_out_exit_4(tmp_path):
    """SIGSTOP on the only worker while it holds the job's subsystems: its link lapses, no other worker comes,
    and `lpvds learn` exits 4 (the worker time-out), not 2 (bad input), writing no model."""
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    worker = subprocess.Popen([sys.executable, "-m", "lpvds.cli", "worker", "--listen", ep, "--id", "only"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    learn = None
    try:
        assert "ready" in worker.stdout.readline()
        learn = subprocess.Popen([sys.executable, "-m", "lpvds.cli", "learn", str(OPENBOX), "--connect", ep,
                                  "--layout", "per-joint", "--worker-timeout", "2", "--out", str(tmp_path / "m.npz")],
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        seen = []
        for line in learn.stdout:
            seen.append(line)
            if "ready on worker only" in line:
                os.kill(worker.pid, signal.SIGSTOP)
                break
        rest = learn.communicate(timeout=120)[0]
        out = "".join(seen) + rest
        assert learn.returncode == 4, out[-3000:]
        assert "no other worker" in out and not (tmp_path / "m.npz").exists()
    finally:
        os.kill(worker.pid, signal.SIGCONT)
        worker.terminate()
        worker.wait(10)
        if learn is not None and learn.poll() is None:
            learn.kill()
