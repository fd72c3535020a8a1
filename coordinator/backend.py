"""Subsystems solved by remote workers: the coordinator's side of the wire.

``ZenohSubsystems`` is a backend for :class:`lpvds.learner.LPVDS`: ``start`` sends each
subsystem's data slice to a live worker (round-robin; more subsystems than workers is normal),
and calling it with a round's SolveRequests sends them all at once and collects the replies.
A worker that disappears (liveliness DELETE) or goes silent loses its subsystems to the other
workers, which get the slice again; every request carries (job, attempt) and an answer to a stale
attempt is ignored.

Busy is told from missing by the workers' heartbeats (:mod:`subsystem_worker.worker`: a progress
message every second while a worker holds queries). A query is waited for as long as its worker
shows a sign of life: a heartbeat that names this job, or a verified answer. ``worker_timeout``
[s] of silence (counted from the later of the query and the last sign of life) and the query
goes to another worker; when none is left the job fails with :class:`WorkerTimeout`, naming the
worker, the subsystem and how long it was silent. Heartbeats are claims, not proofs: one counts
only when it decodes (wire schema, size limit), names the worker whose key it comes on, comes
while that worker holds a live liveliness token and is not excluded, and lists this job; and
however many come, a query is not waited for longer than ``max_busy`` [s] (default 30 ×
worker_timeout) after its worker last delivered a verified answer (or after it was sent): a
worker, or someone speaking for it, that reports itself busy but delivers nothing is treated as
stalled. While a call lasts longer than ``progress_every`` [s], ``on_progress`` hears how many
of its subsystems are done (a :class:`lpvds.learner.SolveProgress`) every ``progress_every``.

No reply is trusted: every answer is decoded with limits (:mod:`lpvds.wire`) and checked by
:func:`lpvds.verify.verify_solution` against the slice this coordinator sent (shapes, finiteness,
every LMI by its eigenvalues, the budget, the fit recomputed). A worker whose reply fails is
named through ``on_event``, not used again for the job, and its subsystems go to another worker;
when none is left the job fails (LPVDSError), it never returns an unverified answer. Queries go
to every queryable on a worker's key (``QueryTarget.ALL``, no consolidation), so an impostor
that declares the same key cannot displace the real worker's answer: the first answer that
passes verification is taken. The job id and each subsystem's secret are 128 random bits.
Heartbeats name a job by its tag, another 128 random bits that travel only as the attachment of
this coordinator's queries: another coordinator that hears the heartbeats (the ACL lets every
coordinator subscribe to them) learns no job id, and cannot tell whose job a tag is.
"""

from __future__ import annotations

import itertools
import queue
import secrets
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

from lpvds import defaults, wire
from lpvds.errors import LPVDSError, SolverError, WireError
from lpvds.learner import SolveProgress
from lpvds.negotiation import SolveRequest
from lpvds.subsystem import SolverSettings, SubsystemData, SubsystemSolution
from lpvds.verify import ReplyRejected, SetupReference, max_components, verify_ready, verify_solution
from lpvds.transport import keys


class WorkerLost(Exception):
    """A worker died or timed out while holding a request (the request is re-sent elsewhere)."""


class WorkerUntrusted(WorkerLost):
    """A worker's answers failed verification: it is excluded for the job (and its work re-sent)."""


class WorkerSilent(WorkerLost):
    """A worker showed no sign of life for worker_timeout, or stalled past max_busy, holding a query."""


class WorkerTimeout(LPVDSError):
    """The job failed because its workers went silent (or stalled) and none was left to take their
    work. ``exit_code`` 4: the code ``lpvds learn`` exits with (lpvds.cli.EXIT_TIMEOUT)."""

    exit_code = 4


@dataclass
class _Pending:
    subsystem: int
    worker: str
    attempt: int
    token: int                    # tells this query's replies from those of earlier ones
    sent: float                   # monotonic time the query went out
    request: SolveRequest | None  # None: a setup
    cancel: object = None         # the query's zenoh.CancellationToken
    answered: bool = False
    rejected: list = field(default_factory=list)   # why replies to this query failed verification
    errors: list = field(default_factory=list)     # reply_err reasons


#: how long a worker holding a subsystem may stay silent (no heartbeat, no answer) [s] (`learn --worker-timeout`)
WORKER_TIMEOUT_S = defaults.WORKER_TIMEOUT_S


class ZenohSubsystems:
    """Backend over an open zenoh Session. worker_timeout [s]: silence (no heartbeat, no answer)
    after which a worker's query goes elsewhere; max_busy [s]: the longest a query is waited for
    after its worker last delivered (default 30 × worker_timeout); wait_for_workers [s] before a
    job without any live worker fails; accepts(worker id) -> bool: the workers it may use (all by
    default; a replica's share, :mod:`coordinator.replicas`); settle: before assigning, wait until
    no new worker has come for 1 s (at most 5 s) when there are fewer workers than subsystems (False:
    they are all here already); owner: the coordinator's identity (its TLS name; "local" without), under
    which its jobs' keys are; solve_alone: once every worker it may use is excluded, this process solves
    the job's remaining work itself instead of failing it (a replica, whose share a liar alone held: the
    other replicas' answers are still compared, with the coordinator's own); on_event(str) hears about
    losses and re-sends;
    on_progress(SolveProgress) hears, every progress_every [s] of a call that lasts longer, how
    many subsystems are done."""

    def __init__(self, session, *, worker_timeout: float = WORKER_TIMEOUT_S, max_busy: float | None = None,
                 wait_for_workers: float = 10.0, max_attempts: int = 6,
                 on_event: Callable[[str], None] | None = None,
                 on_progress: Callable[[SolveProgress], None] | None = None, progress_every: float = 2.0,
                 accepts: Callable[[str], bool] | None = None, settle: bool = True, owner: str = "local",
                 solve_alone: bool = False):
        if not worker_timeout > 0:
            raise LPVDSError(f"the worker time-out must be positive, got {worker_timeout!r} s")
        self.session = session
        self.worker_timeout = float(worker_timeout)
        self.max_busy = 30.0 * self.worker_timeout if max_busy is None else float(max_busy)
        self.wait_s = wait_for_workers
        self.on_progress = on_progress
        self.progress_every = progress_every
        self.max_attempts = max_attempts
        self.on_event = on_event or (lambda msg: None)
        self.accepts = accepts or (lambda worker: True)   # the workers this backend may use (a replica's share)
        self.settle = settle   # wait for workers that come together before assigning (False: they are all here)
        self.owner = owner     # the coordinator's identity: its jobs' keys are lpvds/job/OWNER/** (the ACL's)
        self.solve_alone, self.alone = solve_alone, False   # alone: no usable worker left, solved here
        self.job = secrets.token_hex(16)          # 128 random bits
        self.tag = secrets.token_hex(16)          # the job's name in heartbeats (the module docstring)
        self.alive: set[str] = set()
        self.excluded: set[str] = set()           # workers whose replies failed verification
        self.silenced: set[str] = set()           # workers that went silent holding a query (until they re-announce)
        self.rejections = 0
        self._lock = threading.Lock()
        self._presence = threading.Condition(self._lock)   # notified whenever a worker comes or goes
        self._heard: dict[str, float] = {}       # worker -> when its last counted heartbeat came (monotonic)
        self._delivered: dict[str, float] = {}   # worker -> when it last delivered a verified answer
        self._status: dict[str, dict] = {}       # worker -> its last counted heartbeat
        self.heartbeats = 0                      # counted
        self.heartbeats_ignored = 0              # undecodable, for another job, or not from a live worker
        self._heartbeat_sub = session.declare_subscriber(keys.ANY_PROGRESS, self._on_progress)
        # history: tokens already present are reported too (a get with a short timeout can miss them)
        self._subscriber = session.liveliness().declare_subscriber(keys.ANY_WORKER, self._on_liveliness, history=True)
        for reply in session.liveliness().get(keys.ANY_WORKER, timeout=0.5):
            if reply.ok is not None:
                self._add(str(reply.ok.key_expr))
        self.assignment: dict[int, str] = {}
        self.attempts: dict[int, int] = {}
        self.losses = 0
        self.timeouts = 0
        self._inbox: queue.Queue = queue.Queue()   # (token, reply or None when the query closed)
        self._tokens = itertools.count()
        self._setup_tokens: dict[int, tuple[int, int]] = {}   # token -> (subsystem, setup generation)
        self._generation: dict[int, int] = {}
        self._reference: dict[int, SetupReference] = {}

    # -- presence ----------------------------------------------------------------------------
    def _add(self, key: str):
        with self._lock:
            self.alive.add(key.rsplit("/", 1)[-1])
            self._presence.notify_all()

    def _on_liveliness(self, sample):
        import zenoh
        wid = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(wid)
                self.silenced.discard(wid)   # a worker that announces itself anew is heard again
            else:
                self.alive.discard(wid)
            self._presence.notify_all()

    def _on_progress(self, sample) -> None:
        """A heartbeat (on a Zenoh thread): counted only when it decodes, names the worker whose key it
        comes on, that worker is live and not excluded, and it lists this job."""
        parts = str(sample.key_expr).split("/")
        wid = parts[-2] if len(parts) >= 2 else ""
        try:
            if len(sample.payload) > wire.MAX_PROGRESS_BYTES:
                raise WireError("too long")
            msg = wire.decode_progress(sample.payload.to_bytes())
        except (WireError, Exception):  # noqa: BLE001 - whatever anyone publishes there
            with self._lock:
                self.heartbeats_ignored += 1
            return
        with self._lock:
            if msg["worker"] != wid or wid not in self.alive or wid in self.excluded or self.tag not in msg["jobs"]:
                self.heartbeats_ignored += 1
                return
            self.heartbeats += 1
            self._heard[wid] = time.monotonic()
            self._status[wid] = msg

    def live_workers(self) -> list[str]:
        """Workers present, not excluded for this job, and accepted (``accepts``)."""
        with self._lock:
            return sorted(w for w in self.alive - self.excluded if self.accepts(w))

    def wait_until(self, ready: Callable[[set[str]], bool], timeout: float) -> list[str]:
        """Block until ``ready(live workers)`` holds, woken by every liveliness change (no polling), or
        ``timeout`` [s] passes; returns the live workers then (sorted), ready or not."""
        deadline = time.monotonic() + timeout
        with self._presence:
            while (not ready(live := {w for w in self.alive - self.excluded if self.accepts(w)})
                   and (left := deadline - time.monotonic()) > 0):
                self._presence.wait(left)
            return sorted(live)

    def _wait_for_workers(self, lost: str | None = None) -> list[str]:
        """The live workers, once there is one within wait_s; lost: why the work in hand needs one (a
        worker holding it left): with none, that is a worker time-out (exit 4), not a missing worker."""
        if not (workers := self.wait_until(bool, self.wait_s)):
            if self.excluded:
                raise LPVDSError(f"no worker left whose replies pass verification (excluded for this job: "
                                 f"{', '.join(sorted(self.excluded))}); no model is written")
            if lost is not None:
                raise WorkerTimeout(f"{lost}; no other worker came within {self.wait_s:g} s to take its work, "
                                    f"no model is written")
            raise LPVDSError(f"no subsystem workers answered on {keys.ANY_WORKER} within {self.wait_s:g} s: "
                             f"start some with `lpvds worker --connect ENDPOINT`, or learn with --workers N")
        return workers

    def _settled(self, workers: list[str], n: int, quiet_s: float = 1.0, most_s: float = 5.0) -> list[str]:
        """The live workers once their set has not changed for quiet_s [s] (at most most_s after the first
        came), when there are more subsystems (n) than workers: workers that start together all get work,
        not all of it the first to announce itself."""
        t0 = last_change = time.monotonic()
        while len(workers) < n and time.monotonic() - t0 < most_s and time.monotonic() - last_change < quiet_s:
            now = self.wait_until(lambda live: len(live) > len(workers), min(quiet_s, most_s - (time.monotonic() - t0)))
            if len(now) > len(workers):
                workers, last_change = now, time.monotonic()
        return workers

    # -- the backend protocol ------------------------------------------------------------------
    def start(self, slices: Sequence[SubsystemData], settings: SolverSettings, layout=None, numbers=None) -> None:
        """Publish the decomposition on lpvds/job/<owner>/<job>/decomposition, then send every slice; numbers:
        the subsystems' numbers in messages (an update sends some of a layout's; default 0, 1, ...)."""
        self.slices, self.settings, self._solvers = list(slices), settings, {}
        self.numbers = list(numbers) if numbers is not None else list(range(len(self.slices)))
        self.secrets = {i: secrets.token_hex(16) for i in range(len(self.slices))}  # per subsystem, 128 bits
        if layout is not None:
            self.session.put(f"{keys.job(self.owner, self.job)}/decomposition", wire.encode_decomposition(self.job, layout))
        workers = self._wait_for_workers()
        if self.settle:
            workers = self._settled(workers, len(slices))
        self.assignment = {i: workers[i % len(workers)] for i in range(len(slices))}
        self.attempts = {i: 0 for i in range(len(slices))}
        self.setup_s = [msg["setup_s"] for msg in self._run([(i, None) for i in range(len(slices))])]

    def __call__(self, requests: Sequence[SolveRequest]) -> list[SubsystemSolution]:
        return self._run([(r.subsystem, r) for r in requests])

    def close(self) -> None:
        """Undeclare the reply and heartbeat subscribers (the session stays the caller's)."""
        self._subscriber.undeclare()
        self._heartbeat_sub.undeclare()

    def _number(self, i):
        """Subsystem i's number in messages (``start``'s numbers); i itself when it is none of this job's."""
        numbers = getattr(self, "numbers", [])
        return numbers[i] if isinstance(i, int) and 0 <= i < len(numbers) else i

    # -- queries ----------------------------------------------------------------------------------
    def _send(self, i: int, request: SolveRequest | None) -> _Pending:
        worker, attempt = self.assignment[i], self.attempts[i]
        payload = (wire.encode_setup(self.job, i, self.slices[i], self.settings, self.secrets[i]) if request is None
                   else wire.encode_request(self.job, attempt, request, self.secrets[i]))
        import zenoh
        token = next(self._tokens)
        cancel = zenoh.CancellationToken()
        if request is None:   # a new setup: what its replies must agree on starts afresh
            self._generation[i] = self._generation.get(i, -1) + 1
            self._reference[i] = SetupReference(set())
            self._setup_tokens[token] = (i, self._generation[i])
        handler = zenoh.handlers.Callback(lambda reply: self._inbox.put((token, reply)),
                                          lambda: self._inbox.put((token, None)))  # replies wake us: no polling
        # every queryable on the key gets the query and every answer comes back (no consolidation):
        # an impostor on a worker's key cannot displace the real answer, verification sorts them out.
        # The job's tag travels as the attachment: the worker's heartbeats name the jobs it holds by it.
        # Zenoh's own time-out only backs ours up (heartbeats keep a query alive up to max_busy).
        self.session.get(keys.worker_rpc(worker), handler, payload=payload,
                         timeout=self.max_busy + self.worker_timeout + 5.0, attachment=self.tag.encode(),
                         target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                         cancellation_token=cancel)
        return _Pending(i, worker, attempt, token, time.monotonic(), request, cancel)

    def _what(self, p: _Pending) -> str:
        return f"subsystem {self._number(p.subsystem)} ({'its setup' if p.request is None else f'round {p.request.round}'})"

    def _check(self, p: _Pending) -> None:
        """Raise WorkerLost when p's worker left, WorkerSilent when it was silent for worker_timeout
        or has delivered nothing for max_busy."""
        if p.worker in self.excluded:
            raise WorkerLost(f"worker {p.worker} is excluded for this job")
        if p.worker in self.silenced:
            raise WorkerSilent(f"worker {p.worker} went silent (above) holding {self._what(p)} too")
        if p.worker not in self.alive:
            raise WorkerLost(f"worker {p.worker} left")
        now = time.monotonic()
        with self._lock:
            heard, delivered = self._heard.get(p.worker, 0.0), self._delivered.get(p.worker, 0.0)
        silent = now - max(p.sent, heard, delivered)
        if silent > self.worker_timeout:
            if p.rejected:
                raise WorkerUntrusted("; ".join(dict.fromkeys(p.rejected)))
            raise WorkerSilent(f"worker {p.worker} went silent holding {self._what(p)}: no heartbeat or answer "
                               f"for {silent:.1f} s (worker time-out {self.worker_timeout:g} s)")
        busy = now - max(p.sent, delivered)
        if busy > self.max_busy:
            raise WorkerSilent(f"worker {p.worker} held {self._what(p)} for {busy:.0f} s, reporting itself busy "
                               f"without delivering an answer (at most {self.max_busy:g} s = 30 × the worker time-out)")

    def _interpret(self, p: _Pending, reply):
        """What reply (None: the query closed) means for p: the verified answer, or None to keep
        waiting (other queryables on the key may still answer); raises WorkerLost, WorkerUntrusted
        or LPVDSError once the query closed without a good answer."""
        if reply is None:
            if p.answered:
                return None
            if p.rejected:
                raise WorkerUntrusted("; ".join(dict.fromkeys(p.rejected)))
            for reason in p.errors:
                if reason == "Timeout":
                    raise WorkerSilent(f"worker {p.worker} did not answer {self._what(p)} within "
                                       f"{self.max_busy + self.worker_timeout + 5.0:g} s")
                if "has no setup" in reason:  # the worker restarted: give it the slice again
                    raise WorkerLost(reason)
            if p.errors:
                self._reproduce(p)
            raise WorkerLost(f"worker {p.worker} closed the query without answering")
        if reply.err is not None:
            try:
                reason = reply.err.payload.to_bytes()[:2000].decode(errors="replace")
            except Exception:
                reason = "an unreadable error"
            p.errors.append(reason)
            return None
        try:
            payload = reply.ok.payload.to_bytes()
            if p.request is None:
                job, i, K, setup_s = wire.decode_ready(payload)
                if (job, i) != (self.job, p.subsystem):
                    return None
                msg = {"job": job, "subsystem": i, "K": K, "setup_s": setup_s}
                verify_ready(msg, self.settings, len(self.slices[i].x))
                self._reference[i].K.add(K)
                return msg
            job, attempt, i, rnd, sol = wire.decode_solution(payload)
            if (job, attempt, i, rnd) != (self.job, p.attempt, p.subsystem, p.request.round):
                return None  # an answer to a stale attempt: ignore
            sol.lmi_max = verify_solution(sol, self.slices[i], self.settings, p.request, self._reference[i])
            return sol
        except (WireError, ReplyRejected) as e:
            p.rejected.append(f"{'undecodable reply' if isinstance(e, WireError) else 'subsystem %d' % p.subsystem}: {e}")
            return None

    def _reproduce(self, p: _Pending) -> None:
        """A worker's error is not trusted either: this coordinator does the same work itself (the setup,
        or the solve) on the slice it sent. Reproduced, the error is the subsystem's (a stalled SDP raises
        SolverError, which the learner answers with its retries and fallback; any other LPVDSError fails
        the job); not reproduced, the worker is excluded (WorkerUntrusted) and its work goes elsewhere. So
        a worker that answers errors can neither fail a job nor steer the learner into a fallback."""
        n, reason = self.numbers[p.subsystem], p.errors[0]
        try:
            if p.request is None:
                self._solver_here(p.subsystem)
            else:
                self.solve_here(p.request)
        except LPVDSError as e:
            why = f"subsystem {n} on worker {p.worker}: {reason} (this coordinator's own try fails too: {e})"
            raise (SolverError(why, "remote") if isinstance(e, SolverError) else LPVDSError(why)) from None
        raise WorkerUntrusted(f"worker {p.worker} answered subsystem {n} ({'its setup' if p.request is None else 'a solve'}) "
                              f"with an error that this coordinator's own try does not reproduce: {reason[:300]}")

    def _solver_here(self, i: int):
        """Subsystem i's solver in this process, on the slice this job sent (built once)."""
        from lpvds.subsystem import SubsystemSolver
        if i not in self._solvers:
            self._solvers[i] = SubsystemSolver(self.slices[i], self.settings)
        return self._solvers[i]

    def solve_here(self, request: SolveRequest) -> SubsystemSolution:
        """The request solved in this process (arbitration, an audit, a worker's error checked)."""
        sv = self._solver_here(request.subsystem)
        return sv.solve_refined(request.center, request.P, request.cap) if request.refine_p else \
            sv.solve(request.center, request.P, request.cap)

    def _late_ready(self, token: int, reply) -> None:
        """Another ready reply to a setup already answered (several queryables on one key): its K is
        also one the setup's later replies may have."""
        i, gen = self._setup_tokens[token]
        if reply is None or reply.ok is None or self._generation.get(i) != gen:
            return
        try:
            job, j, K, _ = wire.decode_ready(reply.ok.payload.to_bytes())
        except WireError:
            return
        if (job, j) == (self.job, i) and 1 <= K <= max_components(self.settings, len(self.slices[i].x)):
            self._reference[i].K.add(K)

    def _failed(self, i, k, p, items, needs_setup, launch, why: str, untrusted: bool = False,
                silent: bool = False) -> None:
        if p.cancel is not None:
            p.cancel.cancel()   # its late replies, if any, are not waited for
        self._reassign(p, why, untrusted, silent)
        if items[k][1] is not None:
            needs_setup.add(i)
        launch(i)

    def _reassign(self, p: _Pending, why: str, untrusted: bool = False, silent: bool = False) -> None:
        i = p.subsystem
        self.attempts[i] += 1
        self.losses += 1
        if silent:
            self.timeouts += 1
        if untrusted and p.worker not in self.excluded:
            self.rejections += 1
            with self._lock:
                self.excluded.add(p.worker)
            self.on_event(f"worker {p.worker} sent a reply that fails verification: {why}; not used again for this job")
            why = f"worker {p.worker} excluded"
        if self.attempts[i] > self.max_attempts:
            raise (WorkerTimeout if silent else LPVDSError)(f"subsystem {self.numbers[i]} failed on {self.attempts[i]} workers; "
                                                            f"last: {why}; no model is written")
        with self._lock:
            if silent:
                self.alive.discard(p.worker)  # treat a silent worker as gone for this job
                self.silenced.add(p.worker)
        if silent and not self.live_workers():
            raise WorkerTimeout(f"{why}; no other worker is left to take its work, no model is written "
                                f"(a slower worker: raise the time-out, lpvds learn --worker-timeout SECONDS)")
        if self.solve_alone and self.excluded and not self.live_workers():
            if not self.alone:
                self.on_event(f"{why}; no other worker may take its work: this coordinator solves it itself")
            self.alone = True
            return
        workers = self.live_workers() or self._wait_for_workers(lost=why)
        load = {w: sum(1 for v in self.assignment.values() if v == w) for w in workers}
        target = min(workers, key=lambda w: (w == p.worker, load[w], w))
        self.assignment = {k: (target if v == p.worker else v) for k, v in self.assignment.items()}
        self.assignment[i] = target
        self.on_event(f"{why}; subsystem {self.numbers[i]} goes to worker {target} (attempt {self.attempts[i]})")

    def _run(self, items: list[tuple[int, SolveRequest | None]]) -> list:
        answers: list = [None] * len(items)
        # one query at a time per subsystem (its solver state lives on one worker), all subsystems at once
        queues: dict[int, list[int]] = {}
        for k, (i, _) in enumerate(items):
            queues.setdefault(i, []).append(k)
        needs_setup = set()
        pending: dict[int, tuple[int, _Pending]] = {}

        def launch(i):
            if self.alone:   # no usable worker left (solve_alone): this subsystem's queue solved here
                pending.pop(i, None)
                for k in queues[i]:
                    req = items[k][1]
                    answers[k] = ({"job": self.job, "subsystem": i, "K": self._solver_here(i).K, "setup_s": 0.0}
                                  if req is None else self.solve_here(req))
                queues[i].clear()
                return
            k = queues[i][0]
            req = None if i in needs_setup else items[k][1]
            pending[i] = (k, self._send(i, req))

        t_call = last_report = time.monotonic()
        try:
            for i in queues:
                launch(i)
            while pending:
                self._wait_step(items, answers, queues, pending, needs_setup, launch)
                if self.on_progress is not None and time.monotonic() - last_report >= self.progress_every:
                    last_report = time.monotonic()
                    self.on_progress(self._progress(items, queues, pending, t_call))
        finally:
            for _, p in pending.values():   # a failed job: its queries are not waited for
                if p.cancel is not None:
                    p.cancel.cancel()
        return answers

    def _progress(self, items, queues, pending, t_call) -> SolveProgress:
        """How far this call is: subsystems done of those asked, and what each busy worker reports."""
        rounds = {r.round for _, r in items if r is not None}
        busy = []
        with self._lock:
            status = dict(self._status)
        for w in sorted({p.worker for _, p in pending.values()}):
            st = status.get(w)
            if st is not None and st["job"] == self.tag and st["subsystem"] >= 0:
                busy.append(f"{w} on subsystem {self._number(st['subsystem'])} for {st['busy_s']:.0f} s, {st['queued']} queued")
            elif st is None:
                busy.append(f"{w}: no heartbeat yet")
            else:
                busy.append(f"{w} busy with another job, {st['queued']} queued" if st["job"] not in ("", self.tag)
                            else f"{w} reading a message, {st['queued']} queued")
        return SolveProgress("setup" if not rounds else "round", min(rounds) if rounds else None,
                             sum(1 for q in queues.values() if not q), len(queues),
                             time.monotonic() - t_call, tuple(busy))

    def _wait_step(self, items, answers, queues, pending, needs_setup, launch) -> None:
        """Check every pending query's worker, then take one reply (or wait 50 ms for one)."""
        for i, (k, p) in list(pending.items()):
            try:
                self._check(p)
            except WorkerLost as e:
                self._failed(i, k, p, items, needs_setup, launch, str(e), isinstance(e, WorkerUntrusted),
                             isinstance(e, WorkerSilent))
        try:
            token, reply = self._inbox.get(timeout=0.05)
        except queue.Empty:
            return
        match = [(i, k, p) for i, (k, p) in pending.items() if p.token == token]
        if not match:  # a reply or close of a query already dealt with
            if token in self._setup_tokens:
                self._late_ready(token, reply)
            return
        i, k, p = match[0]
        try:
            out = self._interpret(p, reply)
        except WorkerLost as e:
            self._failed(i, k, p, items, needs_setup, launch, str(e), isinstance(e, WorkerUntrusted),
                         isinstance(e, WorkerSilent))
            return
        if out is None:
            return
        p.answered = True
        with self._lock:
            self._delivered[p.worker] = time.monotonic()   # a verified answer: the surest sign of life
        if p.rejected:  # a good answer and a bad one on the same key: someone else answers there
            self.on_event(f"a reply on worker {p.worker}'s key fails verification ({p.rejected[0]}) while another "
                          f"passes: another session answers on that key; the passing answer is used")
        if p.request is None:
            self.on_event(f"subsystem {self.numbers[i]} ready on worker {p.worker}: K = {out['K']}, "
                          f"mixture and Gram factor built in {out['setup_s']:.2f} s")
        if p.request is None and items[k][1] is not None:   # the re-sent setup is in place
            needs_setup.discard(i)
            launch(i)
            return
        answers[k] = out
        queues[i].pop(0)
        del pending[i]
        if queues[i]:
            launch(i)
