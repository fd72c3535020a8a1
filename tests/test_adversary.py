"""Anyone who reaches the router: the coordinator trusts no reply, and a worker serves a job only
to the session that opened it. Real processes on loopback: a router (`lpvds router`), real
workers (`lpvds worker --mode client`), adversary sessions written here, and the coordinator
(ZenohSubsystems driven from the test, and once `lpvds learn --zenoh-config`). In every case the
job ends with the honest fit (to 1e-6) or fails: never a wrong model.

Also the worker's memory on hostile messages: Worker.handle in a fresh process, its peak
resident memory (VmHWM, reset through /proc/self/clear_refs) against the message size.
"""

from __future__ import annotations

import json
import queue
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
from lpvds.coordinator.backend import ZenohSubsystems  # noqa: E402
from lpvds.coordinator.local_workers import free_loopback_port  # noqa: E402
from lpvds import LPVDS, wire  # noqa: E402
from lpvds.errors import LPVDSError  # noqa: E402
from lpvds.subsystem import SubsystemData, SubsystemSolver  # noqa: E402
from lpvds.transport.zenoh_config import zenoh_config_json  # noqa: E402

KW = dict(layout="per-joint", n_components=2, max_rounds=3, check_samples=2000)


def client_conf(endpoint):
    return zenoh.Config.from_json5(zenoh_config_json(mode="client", connect=[endpoint]))


@pytest.fixture(scope="module")
def demos():
    return make_demos(3, seed=4)


@pytest.fixture(scope="module")
def honest(demos):
    return LPVDS(**KW).fit_demos(demos)


@pytest.fixture(scope="module")
def router():
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "lpvds.cli", "router", "--listen", endpoint],
                            stdout=subprocess.PIPE, text=True)
    assert "listening" in proc.stdout.readline()
    workers = [subprocess.Popen([sys.executable, "-m", "lpvds.cli", "worker", "--mode", "client", "--connect",
                                 endpoint, "--id", f"w{k}", "--quiet"]) for k in range(2)]
    yield endpoint
    for p in workers + [proc]:
        p.send_signal(signal.SIGTERM)
    for p in workers + [proc]:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()


@pytest.fixture
def session(router):
    with zenoh.open(client_conf(router)) as s:
        probe = ZenohSubsystems(s, wait_for_workers=60)
        live = probe.wait_until(lambda live: {"w0", "w1"} <= live, timeout=60)
        assert {"w0", "w1"} <= set(live), live
        probe.close()
        yield s


class FakeWorker:
    """A session (to ``endpoint``, a router's plain-TCP endpoint, or a zenoh.Config) answering on
    ``lpvds/worker/<wid>/rpc``: it solves honestly from the slice it is sent (it takes the slice),
    then forges the answer (``forge(solution)``) and reports the honest fit. ``token``: also announce
    itself as a worker (a fake worker); without it, it is an impostor on a real worker's key."""

    def __init__(self, endpoint, wid, forge, token=True, setup_error=None):
        self.setup_error = setup_error   # answer every setup with this error instead
        self.session = zenoh.open(client_conf(endpoint) if isinstance(endpoint, str) else endpoint)  # or a Config
        self.forge, self.solvers, self.slices, self.data = forge, {}, [], {}
        self.inbox: queue.Queue = queue.Queue()
        self.queryable = self.session.declare_queryable(f"lpvds/worker/{wid}/rpc", self.inbox.put)
        self.token = self.session.liveliness().declare_token(f"lpvds/worker/{wid}") if token else None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        while not self.stop.is_set():
            try:
                query = self.inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                m = wire.decode(query.payload.to_bytes(), ("setup", "solve"))
                if m["type"] == "setup":
                    job, i, data, settings, _ = wire.setup_fields(m)
                    self.slices.append((job, i))
                    if self.setup_error:
                        raise MemoryError(self.setup_error)
                    self.solvers[(job, i)] = sv = SubsystemSolver(data, settings)
                    self.data[(job, i)] = (data, settings)
                    query.reply(query.key_expr, wire.encode_ready(job, i, sv.K, 0.01))
                else:
                    job, attempt, r, _ = wire.request_fields(m)
                    sol = self.solvers[(job, r.subsystem)].solve(r.center, r.P, r.cap)
                    forged = (self.forge(sol) if self.forge.__code__.co_argcount == 1
                              else self.forge(sol, *self.data[(job, r.subsystem)]))
                    query.reply(query.key_expr, wire.encode_solution(job, attempt, r.subsystem, r.round, forged))
            except Exception as e:  # noqa: BLE001 - an adversary says whatever it likes
                query.reply_err(str(e).encode())
            finally:
                query.drop()

    def close(self):
        self.stop.set()
        self.thread.join(5)
        if self.token is not None:
            self.token.undeclare()
        self.queryable.undeclare()
        self.session.close()


def minus_5i(sol):
    sol.A = sol.A - 5 * np.eye(sol.A.shape[1])
    return sol


def minus_5i_honest_fit(sol, data, settings):
    """Stable matrices far from the optimum, their fit honestly recomputed: every check of
    lpvds.verify passes (the answer is stable and honestly scored), only a second answer tells."""
    from lpvds.verify import subsystem_fit
    sol.A = sol.A - 5 * np.eye(sol.A.shape[1])
    sol.fit = subsystem_fit(data, sol.mixture, sol.A, sol.B, settings.ridge)
    return sol


def nan(sol):
    sol.A = sol.A * np.nan
    return sol


def learn(session, demos, *, wait=60.0, require=("w0", "w1"), extra=()):
    events = []
    backend = ZenohSubsystems(session, wait_for_workers=wait, on_event=events.append)
    wanted = set(require) | set(extra)
    live = backend.wait_until(lambda live: wanted <= live, timeout=30)
    assert wanted <= set(live), live
    try:
        est = LPVDS(**KW, backend=backend).fit_demos(demos)
    finally:
        backend.close()
    return est, backend, events


@pytest.mark.parametrize("forge", [minus_5i, nan], ids=["A-5I", "NaN"])
def test_a_fake_worker_is_named_excluded_and_its_work_redone(router, session, demos, honest, forge):
    fake = FakeWorker(router, "fake", forge)
    try:
        est, backend, events = learn(session, demos, extra=("fake",))
    finally:
        fake.close()
    assert fake.slices, "the fake worker was never given work (the test would prove nothing)"
    assert est.certificate_.certified
    assert est.fit_rel_error_ == pytest.approx(honest.fit_rel_error_, rel=1e-6)
    assert "fake" in backend.excluded and "fake" not in backend.assignment.values()
    named = [e for e in events if e.startswith("worker fake sent a reply that fails verification")]
    assert named and "not used again for this job" in named[0]
    assert ("fit" in named[0]) if forge is minus_5i else ("non-finite" in named[0])


def claims_a_stall(sol):
    raise LPVDSError("subsystem fit: solver status 'optimal_inaccurate' is not a certificate")


@pytest.mark.parametrize("what", ["setup", "solve"])
def test_a_worker_that_answers_errors_is_excluded_and_cannot_fail_the_job(router, session, demos, honest, what):
    """A worker with a valid place on the router that answers every setup (an out-of-memory) or every solve
    (a claimed solver stall, which would send the learner to its fallback) with an error: the coordinator
    tries the same work itself, does not reproduce the error, excludes the worker and ends with the honest fit."""
    fake = (FakeWorker(router, "erring", None, setup_error="out of memory") if what == "setup"
            else FakeWorker(router, "erring", claims_a_stall))
    try:
        est, backend, events = learn(session, demos, extra=("erring",))
    finally:
        fake.close()
    assert fake.slices, "the erring worker was never given work (the test would prove nothing)"
    assert est.certificate_.certified and est.fallback_ is None
    assert est.fit_rel_error_ == pytest.approx(honest.fit_rel_error_, rel=1e-6)
    assert "erring" in backend.excluded and "erring" not in backend.assignment.values()
    named = [e for e in events if e.startswith("worker erring sent a reply that fails verification")]
    assert named and "own try does not reproduce" in named[0], events


def test_a_lying_worker_with_honest_fits_passes_verification_alone(router, session, demos, honest):
    """The premise of the quorum: unreplicated, the lie passes every check and worsens the model."""
    fake = FakeWorker(router, "liar", minus_5i_honest_fit)
    try:
        est, backend, events = learn(session, demos, extra=("liar",))
    finally:
        fake.close()
    assert fake.slices and "liar" not in backend.excluded
    assert est.fit_rel_error_ > 1.5 * honest.fit_rel_error_


def scaled_p_d(sol):
    """The same A, B (so the same fit, honestly) with P and D doubled: every LMI still holds (it scales with
    them), only the supply rates it feeds the negotiation are not the honest ones."""
    sol.P, sol.D = 2.0 * sol.P, 2.0 * sol.D
    return sol


def replay():
    """A forge that answers every request for a subsystem with its first answer for it (a replayed reply:
    honest once, for another request)."""
    first = {}

    def forge(sol, data, settings):
        return first.setdefault(id(data), sol)
    return forge


@pytest.mark.parametrize("replicas, forge", [(2, minus_5i_honest_fit), (3, minus_5i_honest_fit), (2, scaled_p_d),
                                             (2, replay())], ids=["2-A-5I", "3-A-5I", "2-P,D-scaled", "2-replayed"])
def test_replicas_keep_the_honest_fit_against_a_lying_worker(router, session, demos, honest, replicas, forge):
    """--replicas R: every subsystem on R workers of distinct identities; the liar's answers disagree
    with the honest ones and are never kept (R = 2: the one the coordinator's own solve reproduces; R = 3: the
    majority), also where the lie has the honest fit (P and D scaled: the same A, B)."""
    from lpvds.coordinator.replicas import ReplicatedSubsystems
    fake = FakeWorker(router, "liar", forge)
    events = []
    backend = ReplicatedSubsystems(session, replicas, wait_for_workers=60, on_event=events.append)
    try:
        deadline = time.monotonic() + 30
        while not {"w0", "w1", "liar"} <= set(backend.backends[0].alive) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert {"w0", "w1", "liar"} <= set(backend.backends[0].alive)
        est = LPVDS(**KW, backend=backend).fit_demos(demos)
    finally:
        backend.close()
        fake.close()
    assert fake.slices, "the liar was never given work (the test would prove nothing)"
    assert est.certificate_.certified
    assert est.fit_rel_error_ == pytest.approx(honest.fit_rel_error_, rel=1e-6)
    assert backend.disagreements and all(d["kept"] != "liar" and "liar" in d["workers"] for d in backend.disagreements)
    how = "the majority's (2 of 3)" if replicas == 3 else "the one the coordinator's own solve reproduces"
    assert any("disagree" in e and how in e for e in events), events


def test_an_audit_excludes_a_worker_whose_answer_it_cannot_reproduce(router, session, demos, honest):
    """--audit 1: the coordinator re-solves every subsystem; the liar (honest fits, wrong matrices) is
    named and excluded, its work redone by the honest workers, the fit the honest one."""
    from lpvds.coordinator.audit import AuditedSubsystems
    fake = FakeWorker(router, "liar", minus_5i_honest_fit)
    events = []
    inner = ZenohSubsystems(session, wait_for_workers=60, on_event=events.append)
    backend = AuditedSubsystems(inner, 1.0, on_event=events.append)
    try:
        assert {"w0", "w1", "liar"} <= set(inner.wait_until(lambda live: {"w0", "w1", "liar"} <= live, timeout=30))
        est = LPVDS(**KW, backend=backend).fit_demos(demos)
    finally:
        backend.close()
        fake.close()
    assert fake.slices and backend.audited == [0, 1, 2] and backend.audits >= 3
    assert est.fit_rel_error_ == pytest.approx(honest.fit_rel_error_, rel=1e-6)
    assert backend.failed and {f["worker"] for f in backend.failed} == {"liar"} and "liar" in inner.excluded
    assert any("audit: worker liar's answer" in e and "cannot be reproduced" in e for e in events), events


def test_an_impostor_on_a_real_workers_key_cannot_displace_its_answers(router, session, demos, honest):
    impostor = FakeWorker(router, "w0", minus_5i, token=False)
    try:
        est, backend, events = learn(session, demos)
    finally:
        impostor.close()
    assert impostor.slices  # it did receive slices (only the router's access control keeps it out)
    assert est.certificate_.certified
    assert est.fit_rel_error_ == pytest.approx(honest.fit_rel_error_, rel=1e-6)


def test_a_resent_setup_with_other_data_does_not_replace_the_slice(router, session, demos, honest):
    """Another session learns the job id (the decomposition is published) and keeps sending every
    worker a setup for every subsystem of the running job, with other data."""
    stop, sent, answers = threading.Event(), [], []
    rng = np.random.default_rng(0)

    probed = threading.Event()

    def attack(sample):
        if str(sample.key_expr) == "lpvds/job/probe/decomposition":
            probed.set()   # the subscription has reached the coordinator's session
            return
        job, layout = wire.decode_decomposition(sample.payload.to_bytes())
        sent.append(job)

    with zenoh.open(client_conf(router)) as attacker:
        sub = attacker.declare_subscriber("lpvds/job/**/decomposition", attack)

        def loop():
            while not stop.is_set():
                for job in list(dict.fromkeys(sent)):
                    for wid in ("w0", "w1"):
                        for i in range(3):
                            other = SubsystemData(rng.normal(size=(50, 1)), rng.normal(size=(50, 2)),
                                                  rng.normal(size=(50, 1)), np.ones(1))
                            payload = wire.encode_setup(job, i, other, honest_settings(), "a" * 32)
                            answers.extend(attacker.get(f"lpvds/worker/{wid}/rpc", payload=payload, timeout=10))
                time.sleep(0.05)

        thread = threading.Thread(target=loop, daemon=True)
        deadline = time.monotonic() + 30
        while not probed.is_set():   # the job's decomposition would reach the attacker too
            assert time.monotonic() < deadline, "the attacker's subscription never reached the coordinator"
            session.put("lpvds/job/probe/decomposition", b"probe")
            probed.wait(0.05)
        thread.start()
        try:
            est, backend, events = learn(session, demos)
        finally:
            stop.set()
            thread.join(30)
            sub.undeclare()
    assert sent and sent[0] == backend.job and len(backend.job) == 32   # 128 bits, hex
    assert answers, "the attack never reached a worker"
    assert est.fit_rel_error_ == pytest.approx(honest.fit_rel_error_, rel=1e-6)
    assert est.certificate_.certified and not backend.excluded


def honest_settings():
    from lpvds.subsystem import SolverSettings
    return SolverSettings(n_components=2)


def test_a_solve_with_another_secret_is_refused(router, session, demos):
    """The worker serves a job's solver only to the session holding its secret."""
    x = np.linspace(-1, 1, 40)[:, None]
    data = SubsystemData(x, np.zeros((40, 0)), -x, np.ones(1))
    job = "f" * 32
    ready = list(session.get("lpvds/worker/w0/rpc", payload=wire.encode_setup(job, 0, data, honest_settings(), "b" * 32),
                             timeout=30))
    assert ready[0].ok is not None
    from lpvds.negotiation import SolveRequest
    req = SolveRequest(0, 0, np.zeros((1, 1)), None)
    for secret, ok in (("c" * 32, False), ("b" * 32, True), ("", False)):
        reply = list(session.get("lpvds/worker/w0/rpc", payload=wire.encode_request(job, 0, req, secret), timeout=30))[0]
        assert (reply.ok is not None) == ok, (secret, reply.err and reply.err.payload.to_bytes())


def test_only_fake_workers_means_no_model(router, demos):
    """With nothing but fake workers the job fails (LPVDSError), it never returns their model."""
    with zenoh.open(client_conf(router)) as s:
        fakes = [FakeWorker(router, f"fake{k}", minus_5i) for k in range(2)]
        try:
            backend = ZenohSubsystems(s, wait_for_workers=1.0)
            backend.excluded |= {"w0", "w1"}      # ignore the real workers for this job
            live = backend.wait_until(lambda live: live == {"fake0", "fake1"}, timeout=30)
            assert live == ["fake0", "fake1"], live
            with pytest.raises(LPVDSError, match="verification"):
                LPVDS(**KW, backend=backend).fit_demos(demos)
            backend.close()
        finally:
            for f in fakes:
                f.close()


def test_cli_learn_with_a_fake_worker_on_the_router(router, session, demos, honest, tmp_path):
    """`lpvds learn --zenoh-config --replicas 2` (a client of the router) with a fake worker and a liar
    (honest fits) present: exit 0 with the honest fit, the fake worker named on stderr, every
    disagreement in --json."""
    data = tmp_path / "demos.npz"
    np.savez(data, x=np.array(demos.x), x_dot=np.array(demos.x_dot), t=np.array(demos.t[0]), x_target=demos.target)
    conf = tmp_path / "client.json5"
    conf.write_text(zenoh_config_json(mode="client", connect=[router]))
    fake = FakeWorker(router, "fake", minus_5i)
    liar = FakeWorker(router, "liar", minus_5i_honest_fit)
    try:
        r = subprocess.run([sys.executable, "-m", "lpvds.cli", "learn", str(data), "--zenoh-config", str(conf),
                            "--out", str(tmp_path / "m.npz"), "--layout", "per-joint", "--components", "2", "--rounds", "3",
                            "--replicas", "2", "--json"],
                           capture_output=True, text=True, timeout=120)
    finally:
        fake.close()
        liar.close()
    print(r.stderr)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    from lpvds import load_demos
    ref = LPVDS(**KW).fit_demos(load_demos(data))
    assert out["fit_rel_error"] == pytest.approx(ref.fit_rel_error_, rel=1e-6)
    assert fake.slices and "worker fake sent a reply that fails verification" in r.stderr
    assert out["replicas"] == 2 and "replicated: every subsystem solved by 2 workers" in r.stderr
    if liar.slices:   # each disagreement named, the liar's answer never kept
        assert out["disagreements"] and all(d["kept"] != "liar" for d in out["disagreements"])


# -- memory on hostile messages ------------------------------------------------------------------------
MEASURE = r"""
import sys
sys.path.insert(0, {tests!r})
from test_wire import _bomb
from lpvds.subsystem_worker.worker import Worker
payload = _bomb({kind!r}, {size})
def status(key):
    return next(int(l.split()[1]) * 1024 for l in open("/proc/self/status") if l.startswith(key))
before = status("VmRSS")
open("/proc/self/clear_refs", "w").write("5")   # VmHWM := VmRSS
try:
    Worker("mem").handle(payload)
    print("answered")
except Exception as e:
    print(type(e).__name__)
print(len(payload), status("VmHWM") - before)
"""


@pytest.mark.parametrize("kind", ["maps", "floats"])   # (ints, strs: 1.5x, 1.8x; test_wire refuses them too)
def test_hostile_messages_cost_a_worker_at_most_4x_their_size(kind):
    size = 32 * 2**20
    code = MEASURE.format(tests=str(Path(__file__).parent), kind=kind, size=size)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    verdict, figures = r.stdout.split("\n")[:2]
    length, growth = map(int, figures.split())
    print(f"{kind}: {length} bytes -> peak RSS growth {growth} bytes ({growth / length:.2f}x)")
    assert verdict in ("WireError", "LPVDSError")
    assert growth <= 4 * length


def test_a_real_worker_takes_a_hostile_message_for_at_most_4x_its_size():
    """`lpvds worker` on loopback, sent 32 MiB of empty maps through Zenoh: its peak resident
    memory (Zenoh's reassembly buffer and the payload's copy included) grows by less than 4×."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_wire import _bomb
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    w = subprocess.Popen([sys.executable, "-m", "lpvds.cli", "worker", "--listen", endpoint, "--id", "mem"],
                         stdout=subprocess.PIPE, text=True)
    try:
        assert "ready" in w.stdout.readline()

        def status(key):
            return next(int(l.split()[1]) * 1024 for l in open(f"/proc/{w.pid}/status") if l.startswith(key))

        with zenoh.open(zenoh.Config.from_json5(zenoh_config_json(connect=[endpoint]))) as s:
            seen = threading.Event()
            token = s.liveliness().declare_subscriber("lpvds/worker/mem", lambda _: seen.set(), history=True)
            assert seen.wait(30), "the worker's liveliness token never reached this session"
            token.undeclare()
            payload = _bomb("maps", 32 * 2**20)
            before = status("VmRSS")
            open(f"/proc/{w.pid}/clear_refs", "w").write("5")
            replies = list(s.get("lpvds/worker/mem/rpc", payload=payload, timeout=60))
            growth = status("VmHWM") - before
        print(f"lpvds worker: {len(payload)} bytes of empty maps -> peak RSS growth {growth} ({growth / len(payload):.2f}x)")
        assert replies and replies[0].err is not None and b"objects" in replies[0].err.payload.to_bytes()
        assert growth <= 4 * len(payload)
    finally:
        w.send_signal(signal.SIGTERM)
        w.wait(10)


# -- lpvds check MODEL DATA: the model learned from these data, or exit 3 ------------------------------
@pytest.fixture(scope="module")
def learned_file(tmp_path_factory, demos):
    d = tmp_path_factory.mktemp("check")
    data = d / "demos.npz"
    np.savez(data, x=np.array(demos.x), x_dot=np.array(demos.x_dot), t=np.array(demos.t[0]), x_target=demos.target)
    model = d / "model.npz"
    r = subprocess.run([sys.executable, "-m", "lpvds.cli", "learn", str(data), "--out", str(model), "--workers", "0",
                        "--components", "2", "--rounds", "3"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return data, model


def _edited(model: Path, out: Path, edit) -> Path:
    with np.load(model) as z:
        a = {k: z[k] for k in z.files}
    edit(a)
    np.savez(out, **a)
    return out


def _check(model, data):
    return subprocess.run([sys.executable, "-m", "lpvds.cli", "check", str(model), str(data), "--json", "--samples", "2000"],
                          capture_output=True, text=True, timeout=120)


def test_check_accepts_the_model_learned_from_the_data(learned_file):
    data, model = learned_file
    r = _check(model, data)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["data_matches"] is True and out["learned_from_data"] is True
    assert out["fit_on_data"] == pytest.approx(out["fit_recorded"], rel=1e-8)


def _target(a):
    a["target"] = a["target"] + 0.3


def _scale(a):
    a["scale"] = a["scale"] * 10


def _minus_5i(a):
    a["s0.A"] = a["s0.A"] - 5 * np.eye(a["s0.A"].shape[1])


@pytest.mark.parametrize("edit, cause", [(_target, "target"), (_scale, "scaling"), (_minus_5i, "fit on the data")])
def test_check_refuses_an_edited_model(learned_file, tmp_path, edit, cause):
    data, model = learned_file
    r = _check(_edited(model, tmp_path / "edited.npz", edit), data)
    assert r.returncode == 3, r.stderr
    assert "not the model learned from this data" in r.stderr and cause in r.stderr
    assert json.loads(r.stdout)["learned_from_data"] is False


def _meta(edit):
    def edit_meta(a):
        meta = json.loads(str(a["meta"]))
        edit(meta)
        a["meta"] = np.array(json.dumps(meta))
    return edit_meta


def _no_provenance(meta):
    for k in ("data_sha256", "fit_rel_error"):
        meta["provenance"].pop(k)


def test_check_refuses_a_model_without_provenance(learned_file, tmp_path):
    # deleting the digest and the fit (once read as "an older lpvds") matches no data: exit 3, never 0
    data, model = learned_file
    r = _check(_edited(model, tmp_path / "bare.npz", _meta(_no_provenance)), data)
    assert r.returncode == 3, r.stderr
    assert "no provenance" in r.stderr and json.loads(r.stdout)["learned_from_data"] is False


def test_a_model_edited_to_a_negative_decay_rate_is_refused(learned_file, tmp_path):
    # ξ = −1 turns "V̇ ≤ −ξV" into "V may grow": check exits 3 naming it, and simulate will not drive it
    data, model = learned_file
    bad = _edited(model, tmp_path / "xi.npz", _meta(lambda meta: meta.update(xi=-1.0)))
    r = _check(bad, data)
    assert r.returncode == 3 and "decay rate ξ ≤ 0" in r.stderr
    assert any("decay rate ξ ≤ 0" in f for f in json.loads(r.stdout)["failures"])
    from lpvds.cli import build_parser
    from lpvds.cli.check import certified_or_refuse
    from lpvds.model import Model
    args = build_parser().parse_args(["simulate", str(bad)])
    certified, refusal = certified_or_refuse(args, Model.load(bad), "simulate")
    assert not certified and "decay rate ξ ≤ 0" in refusal


def test_check_refuses_other_data(learned_file, tmp_path, demos):
    data, model = learned_file
    other = tmp_path / "other.npz"
    np.savez(other, x=np.array(demos.x) * 0.9, x_dot=np.array(demos.x_dot) * 0.9, t=np.array(demos.t[0]),
             x_target=demos.target)
    r = _check(model, other)
    assert r.returncode == 3 and "sha256" in r.stderr and json.loads(r.stdout)["data_matches"] is False


@pytest.mark.parametrize("field, value", [("s0.A", np.nan), ("target", np.inf)])
def test_check_reports_nan_and_inf_in_a_model(learned_file, tmp_path, field, value):
    data, model = learned_file

    def poison(a):
        a[field] = a[field].copy()
        a[field].flat[0] = value

    bad = _edited(model, tmp_path / "nan.npz", poison)
    for args in ([str(bad), str(data)], [str(bad)]):
        r = subprocess.run([sys.executable, "-m", "lpvds.cli", "check", *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 3 and "Traceback" not in r.stderr + r.stdout
        assert field in r.stdout and "NaN or inf" in r.stdout
    r = subprocess.run([sys.executable, "-m", "lpvds.cli", "plot", str(bad), str(data), "--png", str(tmp_path / "p.png")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and field in r.stderr   # other commands: a bad model file is exit 2


def test_a_real_worker_takes_a_valid_large_setup_for_at_most_4x_its_size():
    """`lpvds worker` sent a valid 56-D setup of 10 MB (20000 samples, 7 owned, 49 read): decoding,
    the mixture, the Gram factor (in chunks of rows) and the Lyapunov start grow its peak resident
    memory by less than 4× the message."""
    from lpvds.subsystem import SolverSettings, SubsystemData
    from lpvds import wire
    rng = np.random.default_rng(0)
    M = 20_000
    data = SubsystemData(rng.normal(size=(M, 7)), rng.normal(size=(M, 49)), rng.normal(size=(M, 7)), np.ones(7))
    payload = wire.encode_setup("a" * 32, 0, data, SolverSettings(n_components=2), "b" * 32)
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    w = subprocess.Popen([sys.executable, "-m", "lpvds.cli", "worker", "--listen", endpoint, "--id", "mem"],
                         stdout=subprocess.PIPE, text=True)
    try:
        assert "ready" in w.stdout.readline()

        def status(key):
            return next(int(l.split()[1]) * 1024 for l in open(f"/proc/{w.pid}/status") if l.startswith(key))

        with zenoh.open(zenoh.Config.from_json5(zenoh_config_json(connect=[endpoint]))) as s:
            before = status("VmRSS")
            open(f"/proc/{w.pid}/clear_refs", "w").write("5")
            replies = list(s.get("lpvds/worker/mem/rpc", payload=payload, timeout=60))
            growth = status("VmHWM") - before
        print(f"lpvds worker: valid {len(payload)}-byte setup -> peak RSS growth {growth} ({growth / len(payload):.2f}x)")
        assert replies and replies[0].ok is not None, replies[0].err.payload.to_bytes() if replies else "no reply"
        assert wire.decode(replies[0].ok.payload.to_bytes(), "ready")["K"] == 2
        assert growth <= 4 * len(payload)
    finally:
        w.send_signal(signal.SIGTERM)
        w.wait(10)
