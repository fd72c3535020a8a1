"""A subsystem worker: solves subsystems' problems for whichever coordinator asks, over Zenoh.

It announces itself with the liveliness token ``lpvds/worker/<id>`` and answers queries on
``lpvds/worker/<id>/rpc``: a ``setup`` message (a subsystem's data slice and settings) builds a
:class:`lpvds.subsystem.SubsystemSolver` (mixture, Gram factor, compiled SDP), kept for later
rounds of that job and answered only to the session that sent it (its secret); a ``solve``
message is answered with the solution. Failures are answered with
``reply_err`` and a readable reason; the worker itself keeps running. SIGTERM/SIGINT stop it.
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
from lpvds.errors import LPVDSError
from lpvds.subsystem import SubsystemSolver

KEY_PREFIX = "lpvds/worker"
MAX_JOBS = 16  # solvers of the oldest jobs (sessions) are dropped beyond this many
MIN_SECRET = 32  # hex digits: 128 bits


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
        solver = self.solvers.get((job, r.subsystem, self._owner(secret)))
        if solver is None:
            raise LPVDSError(f"worker {self.id} has no setup for job {job} subsystem {r.subsystem}"
                             " (from this session)")
        m = solver.n + solver.p
        if r.center.shape != (m, m) or (r.P is not None and r.P.shape != (solver.n, solver.n)):
            raise LPVDSError(f"solve request shapes do not match subsystem {r.subsystem} (n={solver.n}, p={solver.p})")
        sol = solver.solve_refined(r.center, r.P, r.cap) if r.refine_p else solver.solve(r.center, r.P, r.cap)
        return wire.encode_solution(job, attempt, r.subsystem, r.round, sol)


def serve(conf, *, worker_id: str | None = None, stop: threading.Event | None = None, log=print,
          threads: int = 1, retry_s: float = 0.5) -> None:
    """Run a worker until ``stop`` is set (or SIGTERM/SIGINT when run as the main thread).

    conf: a zenoh.Config (coordinator.zenoh_config). Started before its router, the worker says
    so in one line and connects when the router comes up (checking every retry_s [s]); a stop
    meanwhile ends it cleanly.
    threads: BLAS threads of this process (workers are the parallelism: one per core, one thread
    each, is the deployment this default is for). The solvers are imported and warmed before the
    worker announces itself (a forked worker has them already): its first setup is then quick, and
    costs the memory of its slice, not that of the imports."""
    from threadpoolctl import threadpool_limits

    from coordinator.zenoh_config import open_session
    from lpvds.learner import import_solvers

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
    with session:
        token = session.liveliness().declare_token(f"{KEY_PREFIX}/{worker.id}")
        queryable = session.declare_queryable(f"{KEY_PREFIX}/{worker.id}/rpc", inbox.put)  # no polling
        log(f"lpvds worker {worker.id}: ready on {KEY_PREFIX}/{worker.id}/rpc", flush=True)
        while not stop.is_set():
            try:
                query = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                query.reply(query.key_expr, worker.handle(payload))
            except LPVDSError as e:
                query.reply_err(str(e).encode())
            except Exception as e:  # a bug or a solver crash must not take the worker down
                query.reply_err(f"worker {worker.id}: {type(e).__name__}: {e}".encode())
            finally:
                worker.handled += 1
                del query  # finalises the query: the coordinator's reply channel closes
        token.undeclare()
        queryable.undeclare()
    log(f"lpvds worker {worker.id}: stopped after {worker.handled} queries", flush=True)
