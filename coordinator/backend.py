"""Subsystems solved by remote workers: the coordinator's side of the wire.

``ZenohSubsystems`` is a backend for :class:`lpvds.learner.LPVDS`: ``start`` sends each
subsystem's data slice to a live worker (round-robin; more subsystems than workers is normal),
and calling it with a round's SolveRequests sends them all at once and collects the replies.
A worker that disappears (liveliness DELETE) or does not answer in time loses its subsystems to
the other workers, which get the slice again; every request carries (job, attempt) and an answer
to a stale attempt is ignored.
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Callable, Sequence

from lpvds import wire
from lpvds.errors import LPVDSError, WireError
from lpvds.negotiation import SolveRequest
from lpvds.subsystem import SolverSettings, SubsystemData, SubsystemSolution
from subsystem_worker.worker import KEY_PREFIX


class WorkerLost(Exception):
    """A worker died or timed out while holding a request (the request is re-sent elsewhere)."""


@dataclass
class _Pending:
    subsystem: int
    worker: str
    attempt: int
    token: int                    # tells this query's replies from those of earlier ones
    deadline: float
    request: SolveRequest | None  # None: a setup
    answered: bool = False


class ZenohSubsystems:
    """Backend over an open zenoh Session. request_timeout [s] per query; wait_for_workers [s]
    before a job without any live worker fails; on_event(str) hears about losses and re-sends."""

    def __init__(self, session, *, request_timeout: float = 60.0, wait_for_workers: float = 10.0,
                 max_attempts: int = 6, on_event: Callable[[str], None] | None = None):
        self.session = session
        self.request_timeout = request_timeout
        self.wait_s = wait_for_workers
        self.max_attempts = max_attempts
        self.on_event = on_event or (lambda msg: None)
        self.job = uuid.uuid4().hex[:12]
        self.alive: set[str] = set()
        self._lock = threading.Lock()
        self._subscriber = session.liveliness().declare_subscriber(f"{KEY_PREFIX}/*", self._on_liveliness)
        for reply in session.liveliness().get(f"{KEY_PREFIX}/*", timeout=0.5):
            if reply.ok is not None:
                self._add(str(reply.ok.key_expr))
        self.assignment: dict[int, str] = {}
        self.attempts: dict[int, int] = {}
        self.losses = 0
        self._inbox: queue.Queue = queue.Queue()   # (token, reply or None when the query closed)
        self._tokens = itertools.count()
        self.solvers = None  # no local solvers: the coupled method needs them in one process

    # -- presence ----------------------------------------------------------------------------
    def _add(self, key: str):
        with self._lock:
            self.alive.add(key.rsplit("/", 1)[-1])

    def _on_liveliness(self, sample):
        import zenoh
        wid = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(wid)
            else:
                self.alive.discard(wid)

    def live_workers(self) -> list[str]:
        with self._lock:
            return sorted(self.alive)

    def _wait_for_workers(self) -> list[str]:
        deadline = time.monotonic() + self.wait_s
        while not (workers := self.live_workers()):
            if time.monotonic() > deadline:
                raise LPVDSError(f"no subsystem workers answered on {KEY_PREFIX}/* within {self.wait_s:g} s: "
                                 f"start some with `lpvds worker --connect ENDPOINT`, or learn with --workers N")
            time.sleep(0.02)
        return workers

    # -- the backend protocol ------------------------------------------------------------------
    def start(self, slices: Sequence[SubsystemData], settings: SolverSettings, layout=None) -> None:
        """Publish the decomposition on lpvds/job/<job>/decomposition, then send every slice."""
        self.slices, self.settings = list(slices), settings
        if layout is not None:
            self.session.put(f"lpvds/job/{self.job}/decomposition", wire.encode_decomposition(self.job, layout))
        workers = self._wait_for_workers()
        self.assignment = {i: workers[i % len(workers)] for i in range(len(slices))}
        self.attempts = {i: 0 for i in range(len(slices))}
        self.setup_s = [msg["setup_s"] for msg in self._run([(i, None) for i in range(len(slices))])]

    def __call__(self, requests: Sequence[SolveRequest]) -> list[SubsystemSolution]:
        return self._run([(r.subsystem, r) for r in requests])

    def close(self) -> None:
        self._subscriber.undeclare()

    # -- queries ----------------------------------------------------------------------------------
    def _send(self, i: int, request: SolveRequest | None) -> _Pending:
        worker, attempt = self.assignment[i], self.attempts[i]
        payload = (wire.encode_setup(self.job, i, self.slices[i], self.settings) if request is None
                   else wire.encode_request(self.job, attempt, request))
        import zenoh
        token = next(self._tokens)
        handler = zenoh.handlers.Callback(lambda reply: self._inbox.put((token, reply)),
                                          lambda: self._inbox.put((token, None)))  # replies wake us: no polling
        self.session.get(f"{KEY_PREFIX}/{worker}/rpc", handler, payload=payload, timeout=self.request_timeout)
        return _Pending(i, worker, attempt, token, time.monotonic() + self.request_timeout + 1.0, request)

    def _check(self, p: _Pending) -> None:
        """Raise WorkerLost when p's worker left or its deadline passed."""
        if p.worker not in self.alive:
            raise WorkerLost(f"worker {p.worker} left")
        if time.monotonic() > p.deadline:
            raise WorkerLost(f"worker {p.worker} did not answer within {self.request_timeout:g} s")

    def _interpret(self, p: _Pending, reply):
        """What reply (None: the query closed) means for p: the answer, or None to keep waiting;
        raises WorkerLost or LPVDSError."""
        if reply is None:
            if p.answered:
                return None
            raise WorkerLost(f"worker {p.worker} closed the query without answering")
        if reply.err is not None:
            reason = reply.err.payload.to_bytes().decode(errors="replace")
            if reason == "Timeout":
                raise WorkerLost(f"worker {p.worker} did not answer within {self.request_timeout:g} s")
            if "has no setup" in reason:  # the worker restarted: give it the slice again
                raise WorkerLost(reason)
            raise LPVDSError(f"subsystem {p.subsystem} on worker {p.worker}: {reason}")
        payload = reply.ok.payload.to_bytes()
        try:
            if p.request is None:
                msg = wire.decode(payload, "ready")
                if (msg["job"], msg["subsystem"]) != (self.job, p.subsystem):
                    return None
                return msg
            job, attempt, i, rnd, sol = wire.decode_solution(payload)
        except WireError as e:
            raise LPVDSError(f"subsystem {p.subsystem}: worker {p.worker} sent a bad reply ({e})") from None
        if (job, attempt, i, rnd) != (self.job, p.attempt, p.subsystem, p.request.round):
            return None  # an answer to a stale attempt: ignore
        return sol

    def _failed(self, i, k, p, items, needs_setup, launch, why: str) -> None:
        self._reassign(p, why)
        if items[k][1] is not None:
            needs_setup.add(i)
        launch(i)

    def _reassign(self, p: _Pending, why: str) -> None:
        i = p.subsystem
        self.attempts[i] += 1
        self.losses += 1
        if self.attempts[i] > self.max_attempts:
            raise LPVDSError(f"subsystem {i} failed on {self.attempts[i]} workers; last: {why}")
        with self._lock:
            if p.worker in self.alive and "did not answer" in why:
                self.alive.discard(p.worker)  # treat a silent worker as gone for this job
        workers = self.live_workers() or self._wait_for_workers()
        load = {w: sum(1 for v in self.assignment.values() if v == w) for w in workers}
        target = min(workers, key=lambda w: (w == p.worker, load[w], w))
        self.assignment = {k: (target if v == p.worker else v) for k, v in self.assignment.items()}
        self.assignment[i] = target
        self.on_event(f"{why}; subsystem {i} goes to worker {target} (attempt {self.attempts[i]})")

    def _run(self, items: list[tuple[int, SolveRequest | None]]) -> list:
        answers: list = [None] * len(items)
        # one query at a time per subsystem (its solver state lives on one worker), all subsystems at once
        queues: dict[int, list[int]] = {}
        for k, (i, _) in enumerate(items):
            queues.setdefault(i, []).append(k)
        needs_setup = set()
        pending: dict[int, tuple[int, _Pending]] = {}

        def launch(i):
            k = queues[i][0]
            req = None if i in needs_setup else items[k][1]
            pending[i] = (k, self._send(i, req))

        for i in queues:
            launch(i)
        while pending:
            for i, (k, p) in list(pending.items()):
                try:
                    self._check(p)
                except WorkerLost as e:
                    self._failed(i, k, p, items, needs_setup, launch, str(e))
            try:
                token, reply = self._inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            match = [(i, k, p) for i, (k, p) in pending.items() if p.token == token]
            if not match:
                continue  # a reply or close of a query already dealt with
            i, k, p = match[0]
            try:
                out = self._interpret(p, reply)
            except WorkerLost as e:
                self._failed(i, k, p, items, needs_setup, launch, str(e))
                continue
            if out is None:
                continue
            p.answered = True
            if p.request is None:
                self.on_event(f"subsystem {i} ready on worker {p.worker}: K = {out['K']}, "
                              f"mixture and Gram factor built in {out['setup_s']:.2f} s")
            if p.request is None and items[k][1] is not None:   # the re-sent setup is in place
                needs_setup.discard(i)
                launch(i)
                continue
            answers[k] = out
            queues[i].pop(0)
            del pending[i]
            if queues[i]:
                launch(i)
        return answers
