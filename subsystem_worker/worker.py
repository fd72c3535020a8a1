"""A subsystem worker: solves subsystems' problems for whichever coordinator asks, over Zenoh.

It announces itself with the liveliness token ``lpvds/worker/<id>`` and answers queries on
``lpvds/worker/<id>/rpc``: a ``setup`` message (a subsystem's data slice and settings) builds a
:class:`lpvds.subsystem.SubsystemSolver` (mixture, Gram factor, compiled SDP), kept for later
rounds of that job and answered only to the session that sent it (its secret); a ``solve``
message is answered with the solution. Failures are answered with
``reply_err`` and a readable reason; the worker itself keeps running. SIGTERM/SIGINT stop it.

While it holds queries (queued or being answered) it publishes a heartbeat on
``lpvds/worker/<id>/progress`` every ``heartbeat_s`` (1 s): queries answered so far, queries
waiting, the jobs they belong to (by the tag a coordinator attaches to its query: never a job
id, which other coordinators must not learn) and the subsystem it is working on and for how long (:func:`lpvds.wire.encode_progress`). A coordinator
tells a busy worker from a missing one by these: it waits for a worker as long as its
heartbeats keep coming (:mod:`coordinator.backend`). The heartbeat is sent by its own thread,
so a solve that holds the interpreter (a C call that keeps the GIL) shows as silence.
"""

from __future__ import annotations

import hashlib
import os
import queue
import signal
import socket
import threading
import time
from collections import OrderedDict

from lpvds import wire
from lpvds.transport import keys
from lpvds.errors import LPVDSError
from lpvds.subsystem import SubsystemSolver

MAX_JOBS = 16  # solvers of the oldest jobs (sessions) are dropped beyond this many
MIN_SECRET = 32  # hex digits: 128 bits
HEARTBEAT_S = 1.0  # seconds between heartbeats while the worker holds queries


def attached_tag(query) -> str:
    """The job tag a coordinator attached to its query ("" when none, or not a short ASCII word)."""
    try:
        att = query.attachment
        raw = b"" if att is None else att.to_bytes()
    except Exception:  # noqa: BLE001 - whatever a peer attached
        return ""
    return raw.decode("ascii") if len(raw) <= 64 and raw.isascii() and raw.isalnum() else ""


class Worker:
    """The worker's state: solvers keyed by (job, subsystem, digest of the coordinator's secret),
    the most recent jobs kept.

    A setup builds a solver under its own secret: a setup sent for a running job by another
    session (another secret) builds a separate solver and never replaces the running one, and a
    solve is answered only from the solver set up with the same secret ("no setup" otherwise)."""

    def __init__(self, worker_id: str):
        self.id = worker_id
        self.solvers: OrderedDict[tuple[str, int, bytes], SubsystemSolver] = OrderedDict()
        self.handled = 0
        self.current: tuple[str, int, float] | None = None   # (job, subsystem, monotonic start) being answered

    @staticmethod
    def _owner(secret: str) -> bytes:
        return hashlib.sha256(secret.encode()).digest()

    def handle(self, payload: bytes) -> bytes:
        """One query's payload → the reply's payload. Raises LPVDSError with a readable reason."""
        msg = wire.decode(payload, ("setup", "solve"), writable=False)   # once, with limits (see lpvds.wire)
        if len(msg["secret"]) < MIN_SECRET:
            raise LPVDSError(f"worker {self.id}: a {msg['type']} message needs its session's secret "
                             f"(at least {MIN_SECRET} hex digits)")
        if msg["type"] == "setup":
            t0 = time.perf_counter()
            job, i, data, settings, secret = wire.setup_fields(msg)
            self.current = (job, i, time.monotonic())
            del msg
            key = (job, i, self._owner(secret))
            self.solvers[key] = solver = SubsystemSolver(data, settings)
            self.solvers.move_to_end(key)
            sessions = list(dict.fromkeys((j, o) for j, _, o in self.solvers))
            for old in sessions[:-MAX_JOBS]:
                for k in [k for k in self.solvers if (k[0], k[2]) == old]:
                    del self.solvers[k]
            return wire.encode_ready(job, i, solver.K, time.perf_counter() - t0)
        job, attempt, r, secret = wire.request_fields(msg)
        self.current = (job, r.subsystem, time.monotonic())
        solver = self.solvers.get((job, r.subsystem, self._owner(secret)))
        if solver is None:
            raise LPVDSError(f"worker {self.id} has no setup for job {job} subsystem {r.subsystem}"
                             " (from this session)")
        m = solver.n + solver.p
        if r.center.shape != (m, m) or (r.P is not None and r.P.shape != (solver.n, solver.n)):
            raise LPVDSError(f"solve request shapes do not match subsystem {r.subsystem} (n={solver.n}, p={solver.p})")
        sol = solver.solve_refined(r.center, r.P, r.cap) if r.refine_p else solver.solve(r.center, r.P, r.cap)
        return wire.encode_solution(job, attempt, r.subsystem, r.round, sol)


class _Holding:
    """The queries a worker holds, by job tag (queued in its inbox, or being answered), for its heartbeats."""

    def __init__(self):
        self._lock = threading.Lock()
        self.queued: dict[str, int] = {}
        self.answering: str | None = None

    def arrived(self, job: str) -> None:
        with self._lock:
            self.queued[job] = self.queued.get(job, 0) + 1

    def taken(self, job: str) -> None:
        with self._lock:
            self.queued[job] -= 1
            if not self.queued[job]:
                del self.queued[job]
            self.answering = job

    def done(self) -> None:
        with self._lock:
            self.answering = None

    def snapshot(self) -> tuple[int, list[str], str | None]:
        """(queries waiting, the tags of the jobs held, the tag of the one being answered or None)."""
        with self._lock:
            jobs = dict.fromkeys(j for j in [self.answering, *self.queued] if j)
            return sum(self.queued.values()), list(jobs), self.answering


def _heartbeats(session, worker: Worker, holding: _Holding, stop: threading.Event, every: float) -> None:
    """Publish a progress message every ``every`` seconds while the worker holds a query."""
    publisher = session.declare_publisher(keys.worker_progress(worker.id))
    seq = 0
    try:
        while not stop.wait(every):
            queued, jobs, answering = holding.snapshot()
            if not queued and answering is None:
                continue
            current = worker.current if answering is not None else None
            tag, sub, busy = ("", -1, 0.0) if current is None else (answering, current[1], time.monotonic() - current[2])
            seq += 1
            try:
                publisher.put(wire.encode_progress(worker.id, seq, worker.handled, queued, jobs, tag[:64], sub, busy))
            except Exception:  # noqa: BLE001 - the session is closing: the worker is stopping anyway
                return
    finally:
        try:
            publisher.undeclare()
        except Exception:  # noqa: BLE001
            pass


def serve(conf, *, worker_id: str | None = None, stop: threading.Event | None = None, log=print,
          threads: int = 1, retry_s: float = 0.5, heartbeat_s: float = HEARTBEAT_S) -> None:
    """Run a worker until ``stop`` is set (or SIGTERM/SIGINT when run as the main thread).

    conf: a zenoh.Config (transport.zenoh_config). Started before its router, the worker says
    so in one line and connects when the router comes up (checking every retry_s [s]); a stop
    meanwhile ends it cleanly.
    threads: BLAS threads of this process (workers are the parallelism: one per core, one thread
    each, is the deployment this default is for). The solvers are imported and warmed before the
    worker announces itself (a forked worker has them already): its first setup is then quick, and
    costs the memory of its slice, not that of the imports.
    heartbeat_s: seconds between heartbeats while it holds queries (module docstring)."""
    from threadpoolctl import threadpool_limits

    from lpvds.transport.zenoh_config import open_session
    from lpvds.subsystem import import_solvers

    threadpool_limits(threads)
    import_solvers()
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    worker = Worker(worker_id or f"{socket.gethostname()}-{os.getpid()}")
    inbox: queue.Queue = queue.Queue()
    session = open_session(conf, say=lambda msg: log(f"lpvds worker {worker.id}: {msg}", flush=True), stop=stop,
                           retry_s=retry_s)
    if session is None:  # stopped before the router came up
        log(f"lpvds worker {worker.id}: stopped before connecting", flush=True)
        return
    holding = _Holding()

    def arrive(query):  # on a Zenoh thread: note the query's job tag for the heartbeats, queue it (no polling)
        tag = attached_tag(query)
        holding.arrived(tag)
        inbox.put((tag, query))

    with session:
        # the queryable first: a coordinator that sees the token may query at once
        queryable = session.declare_queryable(keys.worker_rpc(worker.id), arrive)
        token = session.liveliness().declare_token(keys.worker(worker.id))
        beating = threading.Event()
        heart = threading.Thread(target=_heartbeats, args=(session, worker, holding, beating, heartbeat_s),
                                 name="lpvds-heartbeat", daemon=True)
        heart.start()
        log(f"lpvds worker {worker.id}: ready on {keys.worker_rpc(worker.id)}", flush=True)
        while not stop.is_set():
            try:
                tag, query = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            holding.taken(tag)
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                query.reply(query.key_expr, worker.handle(payload))
            except LPVDSError as e:
                query.reply_err(str(e).encode())
            except Exception as e:  # a bug or a solver crash must not take the worker down
                query.reply_err(f"worker {worker.id}: {type(e).__name__}: {e}".encode())
            finally:
                worker.handled += 1
                worker.current = None
                holding.done()
                del query  # finalises the query: the coordinator's reply channel closes
        beating.set()
        heart.join(5)
        token.undeclare()
        queryable.undeclare()
    log(f"lpvds worker {worker.id}: stopped after {worker.handled} queries", flush=True)
