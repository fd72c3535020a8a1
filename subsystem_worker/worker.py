"""A subsystem worker: solves subsystems' problems for whichever coordinator asks, over Zenoh.

It announces itself with the liveliness token ``lpvds/worker/<id>`` and answers queries on
``lpvds/worker/<id>/rpc``: a ``setup`` message (a subsystem's data slice and settings) builds a
:class:`lpvds.subsystem.SubsystemSolver` (mixture, Gram factor, compiled SDP), kept for later
rounds of that job; a ``solve`` message is answered with the solution. Failures are answered with
``reply_err`` and a readable reason; the worker itself keeps running. SIGTERM/SIGINT stop it.
"""

from __future__ import annotations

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
MAX_JOBS = 16  # solvers of the oldest jobs are dropped beyond this many


class Worker:
    """The worker's state: solvers keyed by (job, subsystem), most recent jobs kept."""

    def __init__(self, worker_id: str):
        self.id = worker_id
        self.solvers: OrderedDict[tuple[str, int], SubsystemSolver] = OrderedDict()
        self.handled = 0

    def handle(self, payload: bytes) -> bytes:
        """One query's payload → the reply's payload. Raises LPVDSError with a readable reason."""
        kind = wire.decode(payload).get("type")
        if kind == "setup":
            t0 = time.perf_counter()
            job, i, data, settings = wire.decode_setup(payload)
            self.solvers[(job, i)] = solver = SubsystemSolver(data, settings)
            self.solvers.move_to_end((job, i))
            jobs = list(dict.fromkeys(j for j, _ in self.solvers))
            for old in jobs[:-MAX_JOBS]:
                for key in [k for k in self.solvers if k[0] == old]:
                    del self.solvers[key]
            return wire.encode_ready(job, i, solver.K, time.perf_counter() - t0)
        if kind == "solve":
            job, attempt, r = wire.decode_request(payload)
            solver = self.solvers.get((job, r.subsystem))
            if solver is None:
                raise LPVDSError(f"worker {self.id} has no setup for job {job} subsystem {r.subsystem}")
            m = solver.n + solver.p
            if r.center.shape != (m, m) or (r.P is not None and r.P.shape != (solver.n, solver.n)):
                raise LPVDSError(f"solve request shapes do not match subsystem {r.subsystem} (n={solver.n}, p={solver.p})")
            sol = solver.solve_refined(r.center, r.P, r.cap) if r.refine_p else solver.solve(r.center, r.P, r.cap)
            return wire.encode_solution(job, attempt, r.subsystem, r.round, sol)
        raise LPVDSError(f"a worker answers setup and solve messages, not {kind!r}")


def serve(conf, *, worker_id: str | None = None, stop: threading.Event | None = None, log=print,
          threads: int = 1) -> None:
    """Run a worker until ``stop`` is set (or SIGTERM/SIGINT when run as the main thread).

    threads: BLAS threads of this process (workers are the parallelism: one per core, one thread
    each, is the deployment this default is for)."""
    import zenoh
    from threadpoolctl import threadpool_limits

    threadpool_limits(threads)
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    worker = Worker(worker_id or f"{socket.gethostname()}-{os.getpid()}")
    inbox: queue.Queue = queue.Queue()
    with zenoh.open(conf) as session:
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
