"""`lpvds runtime` as a process, with real processes on loopback: a router, a worker, the runtime,
`lpvds learn --publish`, and this test's own Zenoh session (client mode) publishing with the wire
encoder. The runtime receives the published model and drives the robot (paced to wall-clock time),
refuses a model whose certificate fails (an A_k made unstable) and a malformed message, swaps a
second certified model in mid-motion with a bounded torque step, takes a target and a push,
publishes its status, and on SIGINT exits 0 with its .rrd written. Every wait is on a line or a
message, with a deadline."""

from __future__ import annotations

import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pinocchio")
pytest.importorskip("rerun")

from lpvds import wire  # noqa: E402
from lpvds.errors import WireError  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402
from lpvds.model import Model, SubsystemModel  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LPVDS = str(Path(sys.executable).with_name("lpvds"))
ENV = dict(os.environ, TELEMETRY_ENABLED="false", PYTHONPATH=str(ROOT))
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="loopback processes on Linux")
README_PORT = 7447   # the README's commands use it; another free port when it is taken


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def readme_commands(ep: str, data: str = "lpvds/examples/openbox.npz") -> list[str]:
    """The README's runtime block (with its endpoint), one command per line."""
    return [f"lpvds router --listen {ep}",
            f"lpvds worker --connect {ep}",
            f"lpvds runtime --connect {ep} --model box --rrd runtime.rrd",
            f"lpvds learn {data} --out box.npz --connect {ep} --publish box"]


#: the README's Python block: a target and a push sent to the runtime (run as typed, with its endpoint)
README_SEND = """\
import numpy as np
from lpvds.transport.zenoh_config import open_session, zenoh_config
from lpvds import wire
from lpvds.model import Model
q = Model.load("box.npz").target + np.array([0.1, 0, 0, 0.1, 0, 0, 0])   # a new attractor [rad]
with open_session(zenoh_config(mode="client", connect=["tcp/127.0.0.1:7447"])) as s:
    s.put("lpvds/runtime/box/target", wire.encode_target("box", q))
    s.put("lpvds/runtime/box/push", wire.encode_push("box", [0, 20, 0, 20, 0, 0, 0], 0.1))   # [N·m], [s]
"""


class Lines:
    """A process's merged stdout and stderr, line by line, as they come."""

    def __init__(self, proc: subprocess.Popen):
        self.proc, self.seen, self.q = proc, [], queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.seen.append(line.rstrip("\n"))
            self.q.put(line.rstrip("\n"))
        self.q.put(None)

    def _lines(self, timeout: float):
        """The lines still to come, until the output ends or ``timeout`` [s] passes."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.q.get(timeout=0.2)
            except queue.Empty:
                continue
            if line is None:
                return
            yield line

    def _fail(self, what: str):
        raise AssertionError(f"no line matching {what} (exit {self.proc.poll()}):\n" + "\n".join(self.seen[-40:]))

    def wait(self, pattern: str, timeout: float = 60.0) -> re.Match:
        rx = re.compile(pattern)
        for line in self._lines(timeout):
            if m := rx.search(line):
                return m
        self._fail(repr(pattern))

    def wait_all(self, patterns: list[str], timeout: float = 60.0) -> None:
        """Lines matching every pattern, in any order (messages on different keys are not ordered)."""
        todo = [re.compile(p) for p in patterns]
        for line in self._lines(timeout):
            todo = [rx for rx in todo if not rx.search(line)]
            if not todo:
                return
        self._fail(str([rx.pattern for rx in todo]))


def start(procs, cmd: str, cwd: Path) -> Lines:
    argv = cmd.split()
    argv[0] = LPVDS
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                         text=True, bufsize=1, cwd=cwd, env=ENV)
    procs.append(p)
    return Lines(p)


def rrd_rows(path) -> Counter:
    """Rows per entity path, from `rerun rrd print` (Rerun's own reader); style rows left out."""
    from lpvds.runtime.serve import rerun_cli
    out = subprocess.run([rerun_cli(), "rrd", "print", str(path)], capture_output=True, text=True, check=True,
                         env=ENV).stdout
    rows = Counter()
    for m in re.finditer(r"with (\d+) rows .*? - (/\S+) - data columns: \[([^\]]*)\]", out):
        if "SeriesLines" not in m.group(3):
            rows[m.group(2)] += int(m.group(1))
    return rows


def unstable(model: Model) -> Model:
    """The same model with A_0 of subsystem 0 shifted by +5 I: its Theorem-2 LMI cannot hold."""
    p = model.parts[0]
    A = p.A.copy()
    A[0] += 5.0 * np.eye(A.shape[1])
    parts = [SubsystemModel(p.mixture, A, p.B, p.P, p.D)] + list(model.parts[1:])
    return Model(model.scaling, model.layout, parts, model.mu, model.xi, certificate=dict(model.certificate),
                 provenance=dict(model.provenance), speed=model.speed)


def test_wire_model_round_trip_and_refusals(tmp_path):
    """The model message carries the model exactly; a tampered field is refused by name."""
    m = Model.load(_second_model(tmp_path))
    box, starts = m.provenance["box"], m.provenance["starts"]
    payload = wire.encode_model("box", 7, m, box=box, starts=starts, source="m.npz")
    name, seq, back, (lo, hi), st, src = wire.decode_model(payload)
    q = np.array(starts[0])
    assert (name, seq, src) == ("box", 7, "m.npz") and np.array_equal(back.f(q), m.f(q))
    assert np.array_equal(lo, box[0]) and np.array_equal(st, starts)
    import msgpack
    msg = msgpack.unpackb(payload, raw=False)
    for change, match in ((lambda d: d.update(mu=wire._pack_array(np.ones(3))), "mu has shape"),
                          (lambda d: d["parts"][0].pop("A"), "part 0 must be a map"),
                          (lambda d: d.update(xi=-1.0), "xi"),
                          (lambda d: d.update(v=1), "wire version"),
                          (lambda d: d.update(box=wire._pack_array(np.zeros((2, 7)))), "lo < hi")):
        d = msgpack.unpackb(payload, raw=False)
        change(d)
        with pytest.raises(WireError, match=match):
            wire.decode_model(msgpack.packb(d, use_bin_type=True))
    assert msg["type"] == "model"
    with pytest.raises(WireError, match="q must be 7"):
        wire.decode_target(wire.encode_target("box", np.zeros(6)), 7)
    with pytest.raises(WireError, match="at most"):
        wire.decode_push(wire.encode_push("box", np.full(7, 1e3), 0.1), 7)
    with pytest.raises(WireError, match="duration"):
        wire.decode_push(wire.encode_push("box", np.zeros(7), 0.0), 7)


_SECOND: dict = {}


def _second_model(tmp_path) -> Path:
    """A second certified model of openbox (other ξ and K), learned in this process's child once."""
    if "path" not in _SECOND:
        out = tmp_path / "second.npz"
        r = subprocess.run([LPVDS, "learn", str(OPENBOX), "--out", str(out), "--workers", "0", "--xi", "0.1",
                            "--components", "3", "--quiet"], capture_output=True, text=True, env=ENV, timeout=180)
        assert r.returncode == 0, r.stderr
        _SECOND["path"] = out
    return _SECOND["path"]


def test_runtime_receives_refuses_and_swaps_mid_motion(tmp_path, procs):
    from lpvds.transport.zenoh_config import open_session, zenoh_config
    from lpvds.coordinator.local_workers import free_loopback_port
    ep = f"tcp/127.0.0.1:{README_PORT if _port_free(README_PORT) else free_loopback_port()}"
    print(f"endpoint {ep}" + (" (the README's)" if ep.endswith(f":{README_PORT}") else " (7447 was taken)"))
    (tmp_path / "lpvds" / "examples").mkdir(parents=True)
    (tmp_path / "lpvds" / "examples" / "openbox.npz").write_bytes(OPENBOX.read_bytes())   # as from the clone root
    second = Model.load(_second_model(tmp_path))
    router_cmd, worker_cmd, runtime_cmd, learn_cmd = readme_commands(ep)
    router = start(procs, router_cmd, tmp_path)
    router.wait("listening on")
    start(procs, worker_cmd, tmp_path)
    runtime = start(procs, runtime_cmd, tmp_path)
    runtime.wait(r"waiting for certified models on lpvds/model/box")

    session = open_session(zenoh_config(mode="client", connect=[ep]), timeout=20)
    status: queue.Queue = queue.Queue()
    sub = session.declare_subscriber("lpvds/runtime/box/status", lambda s: status.put(bytes(s.payload)))
    try:
        learn = subprocess.run([LPVDS, *learn_cmd.split()[1:]], capture_output=True, text=True, cwd=tmp_path,
                               env=ENV, timeout=180)
        assert learn.returncode == 0, learn.stderr
        seq1 = int(re.search(r"^model #(\d+) published on lpvds/model/box$", learn.stdout, re.M).group(1))
        runtime.wait(rf"model #{seq1} from box.npz accepted: certificate re-checked here: certified")
        runtime.wait(rf"driving the panda with model #{seq1}")

        first = Model.load(tmp_path / "box.npz")
        models = session.declare_publisher("lpvds/model/box")
        # a model whose certificate fails, though it claims to be certified: refused, the robot moves on
        bad = unstable(first)
        assert bad.certified   # what it claims
        models.put(wire.encode_model("box", 666, bad, box=first.provenance["box"], starts=first.provenance["starts"],
                                     source="tampered.npz"))
        runtime.wait(r"model #666 from tampered.npz REFUSED: certificate re-checked here fails: subsystem 0: "
                     r"Theorem-2 LMI has eigenvalue")
        models.put(b"\x93not a model")
        runtime.wait(r"model REFUSED: a message on lpvds/model/box that is not a valid model message")
        # the second certified model, mid-motion: blended in
        models.put(wire.encode_model("box", 2, second, box=second.provenance["box"],
                                     starts=second.provenance["starts"], source="second.npz"))
        runtime.wait(r"model #2 from second.npz accepted")
        m = runtime.wait(r"model #2 in use after a (\d+) ms blend: torque step at the swap ≤ (\S+) N·m \(before it ≤ "
                         r"(\S+); an instant swap: (\S+); libfranka allows 1\); at t = (\S+) s, ‖q̇‖ (\S+) rad/s, "
                         r"(\S+) rad from")
        blend_ms, jump, before, instant, t_swap, speed, dist = map(float, m.groups())
        assert speed > 0.05 and dist > 0.05, m.group(0)       # mid-motion
        assert 50 <= blend_ms <= 1000, m.group(0)
        assert jump < instant / 3, m.group(0)                  # the blend removes the jump an instant swap makes
        assert jump <= 0.5 + before, m.group(0)                # half of libfranka's 1 N·m a step, over the loop's own

        # a target (the field moved there) and a push, over Zenoh with the checked schema: the README's block
        target = first.target + np.array([0.1, 0, 0, 0.1, 0, 0, 0])
        send = subprocess.run([sys.executable, "-c", README_SEND.replace("tcp/127.0.0.1:7447", ep)],
                              capture_output=True, text=True, cwd=tmp_path, env=ENV, timeout=60)
        assert send.returncode == 0, send.stderr
        runtime.wait_all([r"new target \[", r"push of 20 N·m for 0.1 s"])   # two keys: either may come first
        session.put("lpvds/runtime/box/target", wire.encode_target("box", np.full(7, 9.0)))
        runtime.wait(r"target REFUSED: joint 1 = 9 rad is outside its limits")
        session.put("lpvds/runtime/box/push", b"junk")
        runtime.wait(r"push REFUSED: not a msgpack message")
        deadline = time.monotonic() + 20
        while True:   # the status names the model in use and counts the refusals
            st = wire.decode_status(status.get(timeout=max(0.1, deadline - time.monotonic())))
            if st["model_seq"] == 2 and st["refused"] == 2 and np.allclose(st["target"], target):
                break
            assert time.monotonic() < deadline, st
        assert st["state"] == "running" and st["steps"] > 0 and st["step_p99_us"] >= st["step_p50_us"] > 0
        assert st["deadline_misses"] >= 0
    finally:
        sub.undeclare()
        session.close()

    runtime.proc.send_signal(signal.SIGINT)
    assert runtime.proc.wait(30) == 0, "\n".join(runtime.seen[-20:])
    runtime.wait(r"rerun recording written to runtime.rrd")
    steps = int(runtime.wait(r"stopped after \S+ s simulated \((\d+) steps\): \d+ deadline misses, step p50 \d+ µs, "
                             r"p99 \d+ µs; models accepted 2, refused 2").group(1))
    rows = rrd_rows(tmp_path / "runtime.rrd")   # 100 Hz series, meshes every 3rd sample: all of the run
    for k in range(1, 8):
        assert abs(rows[f"/joints/j{k}/robot"] - steps / 10) <= 1, (rows, steps)
        assert abs(rows[f"/world/robot/joints/panda_joint{k}"] - steps / 30) <= 1, (rows, steps)
    assert rows["/control/torque"] == rows["/joints/j1/robot"] and rows["/runtime/log"] >= 11, rows   # every line above


def test_runtime_flags_refused_before_any_work(tmp_path, capsys):
    """Bad flags: exit 2 with a message naming the flag; learn --publish without an endpoint writes nothing."""
    from lpvds.cli import main
    assert main(["runtime", "--rerun"]) == 2 and "--rerun needs --rrd FILE" in capsys.readouterr().err
    assert main(["runtime", "--start", "a,b"]) == 2 and "--start takes a demo index" in capsys.readouterr().err
    out = tmp_path / "m.npz"
    assert main(["learn", str(OPENBOX), "--out", str(out), "--workers", "0", "--publish", "box"]) == 2
    assert "--publish NAME needs a Zenoh endpoint" in capsys.readouterr().err and not out.exists()
    assert main(["learn", str(OPENBOX), "--out", str(out), "--connect", "tcp/127.0.0.1:1", "--publish", "a/b"]) == 2
    assert "a name of 1-200 characters without /" in capsys.readouterr().err and not out.exists()


def test_target_swap_in_process_is_blended(tmp_path):
    """The loop itself (no processes, not paced): a target sent mid-motion moves the field; the
    commanded torque changes by at most the blend's budget a step, where an instant swap jumps."""
    import threading
    from lpvds.runtime.live import STEP_BUDGET_NM, Field, Runtime
    from lpvds.runtime.robot import load_panda
    m = Model.load(_second_model(tmp_path))
    lines = []
    rt = Runtime(load_panda(), np.array(m.provenance["starts"][0]), Field(m, 1, "m", m.target), say=lines.append)
    stop = threading.Event()
    rt.run(stop, seconds=1.0, pace=False)
    target = m.target + np.array([0.3, 0, 0, 0.3, 0, 0, 0])
    rt.inbox.put(("target", target))
    rt.run(stop, seconds=3.0, pace=False)
    (sw,) = rt.swaps
    assert sw.done and sw.what == "target" and sw.speed > 0.05
    assert sw.instant > 3 * sw.jump and sw.jump <= STEP_BUDGET_NM + sw.before
    assert np.array_equal(rt.target, target) and rt.stats.misses == 0 and rt.stats.steps == 3000
    assert any("target #1 in use after a" in line for line in lines)
    rt.inbox.put(("push", (np.full(7, 5.0), 0.05)))
    before = rt.v.copy()
    rt.run(stop, seconds=3.1, pace=False)
    assert not np.allclose(rt.v, before)


def test_mutated_model_messages_are_refused_or_decoded_never_crash(tmp_path):
    """Bytes flipped or cut anywhere in a model message: WireError, or a model the check then judges."""
    m = Model.load(_second_model(tmp_path))
    payload = wire.encode_model("box", 1, m, box=m.provenance["box"], starts=m.provenance["starts"])
    rng = np.random.default_rng(0)
    outcomes = Counter()
    for _ in range(300):
        b = bytearray(payload)
        for i in rng.integers(0, len(b), rng.integers(1, 4)):
            b[i] = int(rng.integers(0, 256))
        if rng.random() < 0.3:
            b = b[:int(rng.integers(0, len(b)))]
        try:
            wire.decode_model(bytes(b))
            outcomes["decoded"] += 1
        except WireError:
            outcomes["refused"] += 1
    assert outcomes["refused"] > 0 and sum(outcomes.values()) == 300


def test_runtime_stops_cleanly_on_sigterm_while_waiting(tmp_path, procs):
    from lpvds.coordinator.local_workers import free_loopback_port
    rt = start(procs, f"lpvds runtime --listen tcp/127.0.0.1:{free_loopback_port()} --model none --rrd w.rrd",
               tmp_path)
    rt.wait("waiting for certified models on lpvds/model/none")
    rt.proc.send_signal(signal.SIGTERM)
    assert rt.proc.wait(30) == 0
    rt.wait("rerun recording written to w.rrd")
    rt.wait("stopped before any model came")
    assert (tmp_path / "w.rrd").is_file() and not list(tmp_path.glob(".w.*.tmp.rrd"))


def test_runtime_trust_takes_only_signed_models_and_keeps_the_last_good_one(tmp_path):
    """runtime --trust CA: the Link (on a real loopback Zenoh session) accepts a model signed by a coordinator
    of that CA, and refuses an unsigned one, a signed one whose payload was edited, and one signed by another
    CA's coordinator, each with one line."""
    pytest.importorskip("cryptography")
    import zenoh
    from lpvds.coordinator.local_workers import free_loopback_port
    from lpvds.transport.tls import make_certs
    from lpvds.transport.zenoh_config import zenoh_config_json
    from lpvds.runtime.live import Link, runtime_robot
    from lpvds.signing import Signer
    make_certs(tmp_path / "ours", ["coordinator"])
    make_certs(tmp_path / "theirs", ["coordinator"])
    ours = Signer(tmp_path / "ours/coordinator.pem", tmp_path / "ours/coordinator-key.pem")
    theirs = Signer(tmp_path / "theirs/coordinator.pem", tmp_path / "theirs/coordinator-key.pem")
    m = Model.load(_second_model(tmp_path))
    payload = wire.encode_model("box", 1, m, box=m.provenance["box"], starts=m.provenance["starts"], source="m.npz")
    import msgpack
    d = msgpack.unpackb(payload, raw=False)
    d["xi"] = d["xi"] * 0.5          # a valid model message, not the one signed
    signed = msgpack.unpackb(wire.encode_signed(payload, ours), raw=False)
    signed["payload"] = msgpack.packb(d, use_bin_type=True)
    lines, accepted = [], []
    conf = zenoh.Config.from_json5(zenoh_config_json(listen=[f"tcp/127.0.0.1:{free_loopback_port()}"]))
    with zenoh.open(conf) as session:
        link = Link(session, "box", runtime_robot(None, None), lines.append, n_samples=500,
                    trust=tmp_path / "ours/ca.pem")
        link.accept = lambda inc, starts: accepted.append(inc.seq)
        try:
            for msg in (payload, msgpack.packb(signed, use_bin_type=True), wire.encode_signed(payload, theirs),
                        wire.encode_signed(payload, ours)):
                link._check(msg)
        finally:
            link.stop.set()
    refusals = [ln for ln in lines if "REFUSED" in ln]
    assert accepted == [1] and link.refused == 3 and len(refusals) == 3, lines
    assert "is not signed" in refusals[0] and "was changed after 'coordinator' signed it" in refusals[1]
    assert "did not issue" in refusals[2]
    assert any("signed by coordinator, a coordinator of" in ln for ln in lines)


def test_a_target_change_is_rate_limited_and_overshoots_little_more_than_an_instant_swap(tmp_path):
    """A new target mid-motion: the torque changes by at most half of libfranka's 1 N·m a step, and the distance to
    the new target rises (the robot's momentum, the field's own path) at most a little more than it does with an
    instant, unlimited swap."""
    import threading
    from lpvds.runtime.live import STEP_BUDGET_NM, Field, Runtime
    from lpvds.runtime.robot import load_panda
    m = Model.load(_second_model(tmp_path))
    stop = threading.Event()

    def run(target, blend_s, limited):
        rt = Runtime(load_panda(), np.array(m.provenance["starts"][0]), Field(m, 1, "m", m.target),
                     say=lambda line: None, blend_s=blend_s)
        rt.run(stop, seconds=1.0, pace=False)
        rt.inbox.put(("target", target))
        d = []
        for k in range(150):
            if not limited:
                rt.swaps = []      # no swap in progress, so no rate limit: the instant swap
            rt.run(stop, seconds=1.0 + 0.01 * (k + 1), pace=False)
            d.append(np.linalg.norm(rt.q - target))
        return np.array(d), rt

    for s in (1, 3):
        target = np.array(m.provenance["starts"][s])
        blended, rt = run(target, 0.08, True)
        instant, _ = run(target, 1e-3, False)
        (sw,) = rt.swaps
        assert sw.jump <= STEP_BUDGET_NM + 1e-9 < sw.instant, (sw.jump, sw.instant)
        assert blended.max() - blended[0] <= instant.max() - instant[0] + 0.03, (s, blended.max(), instant.max())
