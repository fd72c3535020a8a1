"""Replication and a quorum: every subsystem solved by R workers of distinct identities, an answer
taken only when the R verified answers agree.

Verification (:func:`lpvds.verify.verify_solution`) proves an answer stable and honestly scored, not
good: a worker with a valid certificate can answer stable matrices far from the optimum with their fit
honestly recomputed. ``ReplicatedSubsystems`` runs R :class:`coordinator.backend.ZenohSubsystems`
side by side on one session, each with its own share of the workers: an identity (a worker id up to
its first ".", ``worker-2`` for ``worker-2.1``: the name its certificate gives it) is given, as it
first appears, to the replica that has the fewest, so no identity works on two replicas of one
subsystem. Every call sends the same requests to all R and compares the answers subsystem by subsystem
(:func:`lpvds.verify.disagreement`, the agreement tolerance). When they agree, the answer is taken; when
not, the disagreement is named (``on_event`` and ``disagreements``: the subsystem, the round, the
workers and their fits) and the answer kept is the majority's when more than half agree (R ≥ 3); else
the coordinator solves that request itself (it holds the slice it sent) and keeps the answer that agrees
with its own, or its own when none does. The best verified fit is no arbiter: a liar can answer the honest
A, B (the honest fit) with P and D scaled, which every check accepts but which steers the supply-rate
negotiation. So a liar cannot make the job end with a worse model, only cost a replica's and, where it
disagrees, this process's time.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence

from lpvds.errors import LPVDSError
from lpvds.negotiation import SolveRequest
from lpvds.subsystem import SolverSettings, SubsystemData, SubsystemSolution
from lpvds.verify import disagreement


def identity_of(worker: str) -> str:
    """The identity of a worker id: the id up to its first "." (``worker-2.1`` -> ``worker-2``)."""
    return worker.split(".", 1)[0]


class ReplicatedSubsystems:
    """R backends over one Zenoh session, workers of distinct identities per replica (module docstring).

    replicas: R ≥ 2; fallback_after [s]: when fewer than R identities are live this long after the first
    (the default "replicas when there are identities to replicate on"), run unreplicated on what there
    is, saying so (None: fail instead); the other keywords go to every ZenohSubsystems (on_progress to
    the first only)."""

    def __init__(self, session, replicas: int, *, on_event: Callable[[str], None] | None = None,
                 wait_for_workers: float = 10.0, on_progress=None, fallback_after: float | None = None, **kw):
        from lpvds.coordinator.backend import ZenohSubsystems
        if replicas < 2:
            raise LPVDSError(f"--replicas {replicas}: replication needs at least 2 (1: no replication)")
        self.replicas = replicas
        self.fallback_after = fallback_after
        self.wait_s = wait_for_workers
        self.on_event = on_event or (lambda msg: None)
        self._share: dict[str, int] = {}          # identity -> replica, given as identities first appear
        self._share_lock = threading.Lock()
        self.disagreements: list[dict] = []
        self.kept_by: dict[int, str] = {}          # subsystem -> the worker whose answer was taken last
        self.compared = 0                          # answers compared (subsystem solves, all rounds)
        self.backends = [ZenohSubsystems(session, wait_for_workers=wait_for_workers, on_event=self._tagged(r), solve_alone=True,
                                         on_progress=on_progress if r == 0 else None,
                                         accepts=lambda w, r=r: self.replica_of(w) == r, **kw)
                         for r in range(replicas)]

    def _tagged(self, r: int):
        return lambda msg: self.on_event(f"replica {r}: {msg}")

    def replica_of(self, worker: str) -> int:
        """The replica whose share the worker's identity is in (given now, to the smallest share, if new)."""
        who = identity_of(worker)
        with self._share_lock:
            if who not in self._share:
                sizes = [sum(1 for v in self._share.values() if v == r) for r in range(self.replicas)]
                self._share[who] = sizes.index(min(sizes))
            return self._share[who]

    # -- what the learner and the CLI read ----------------------------------------------------------
    @property
    def job(self) -> str:
        """The first replica's job id (the one the decomposition is published under)."""
        return self.backends[0].job

    @property
    def assignment(self) -> dict[int, str]:
        """subsystem -> "worker-1 + worker-2" (its workers in every replica)."""
        first = self.backends[0].assignment
        return {i: " + ".join(b.assignment.get(i, "?") for b in self.backends) for i in first}

    @property
    def losses(self) -> int:
        """Re-sends over every replica."""
        return sum(b.losses for b in self.backends)

    @property
    def excluded(self) -> set[str]:
        """The workers excluded in any replica."""
        return set().union(*(b.excluded for b in self.backends))

    def live_workers(self) -> list[str]:
        """The live workers of every replica's share."""
        return sorted(set().union(*(b.live_workers() for b in self.backends)))

    def identities(self) -> list[str]:
        """The distinct identities of the live workers, not excluded."""
        b = self.backends[0]
        with b._lock:
            alive = set(b.alive)
        return sorted({identity_of(w) for w in alive - self.excluded})

    # -- the backend protocol ------------------------------------------------------------------
    def start(self, slices: Sequence[SubsystemData], settings: SolverSettings, layout=None, numbers=None) -> None:
        """Once R identities are live (within wait_for_workers), every replica sends every slice (numbers: as
        ZenohSubsystems.start)."""
        self.numbers = list(numbers) if numbers is not None else list(range(len(slices)))
        deadline, first = time.monotonic() + self.wait_s, None
        while len(self.identities()) < self.replicas and time.monotonic() < deadline:
            if first is None and self.identities():
                first = time.monotonic()
            if first is not None and self.fallback_after is not None and time.monotonic() - first > self.fallback_after:
                break
            time.sleep(0.05)
        who = self.identities()
        if len(who) < self.replicas and self.fallback_after is not None and who:
            self.on_event(f"not replicated: {len(who)} worker identit{'y' if len(who) == 1 else 'ies'} "
                          f"({', '.join(who)}), {self.replicas} needed; every subsystem goes to one worker")
            share = {identity_of(w) for w in self.live_workers()}
            with self._share_lock:
                self._share.update({w: 0 for w in share})
            self.backends[1:], self.replicas = [], 1
        elif len(who) < self.replicas:
            raise LPVDSError(f"--replicas {self.replicas}: {len(who)} worker identit{'y' if len(who) == 1 else 'ies'} "
                             f"({', '.join(who) or 'none'}) came within {self.wait_s:g} s; every subsystem needs "
                             f"{self.replicas} workers of distinct identities (start more, or --replicas 1)")
        for w in self.live_workers():
            self.replica_of(w)
        self._parallel(lambda r, b: b.start(slices, settings, layout if r == 0 else None, numbers))
        self.setup_s = self.backends[0].setup_s

    def __call__(self, requests: Sequence[SolveRequest]) -> list[SubsystemSolution]:
        answers = self._parallel(lambda r, b: b(requests))
        return [self._agreed(req, [a[k] for a in answers]) for k, req in enumerate(requests)]

    def close(self) -> None:
        """Close every replica's backend."""
        for b in self.backends:
            b.close()

    # -- the quorum ------------------------------------------------------------------------------
    def _parallel(self, call) -> list:
        with ThreadPoolExecutor(self.replicas) as pool:
            futures = [pool.submit(call, r, b) for r, b in enumerate(self.backends)]
            return [f.result() for f in futures]

    def _agreed(self, request: SolveRequest, sols: list[SubsystemSolution]) -> SubsystemSolution:
        """The answer taken for one subsystem: all agree -> the first; else the majority's, else the best fit."""
        i = request.subsystem
        self.compared += 1
        clusters: list[list[int]] = []
        for r, sol in enumerate(sols):
            for c in clusters:
                if disagreement(sols[c[0]], sol) is None:
                    c.append(r)
                    break
            else:
                clusters.append([r])
        workers = [b.assignment.get(i, "?") for b in self.backends]
        if len(clusters) == 1:
            self.kept_by[i] = workers[0]
            return sols[0]
        majority = max(clusters, key=len)
        if len(majority) * 2 > len(sols):
            kept, how = min(majority, key=lambda r: sols[r].fit), f"the majority's ({len(majority)} of {len(sols)})"
            chosen = sols[kept]
        else:   # no majority: this process solves the request itself and takes the answer that agrees with it
            own = self.solve_here(request)
            agree = [r for r, sol in enumerate(sols) if disagreement(own, sol) is None]
            kept = agree[0] if agree else None
            chosen = sols[kept] if agree else own
            how = "the one the coordinator's own solve reproduces" if agree else "the coordinator's own solve (none reproduced it)"
        why = disagreement(sols[clusters[0][0]], sols[clusters[1][0]])
        who = workers[kept] if kept is not None else "coordinator"
        self.kept_by[i] = who
        self.disagreements.append({"subsystem": self.numbers[i], "round": request.round, "workers": workers,
                                   "fits": [float(s.fit) for s in sols], "kept": who, "why": why})
        self.on_event(f"subsystem {self.numbers[i]} round {request.round}: workers {', '.join(workers)} disagree ({why}; fits "
                      f"{', '.join(f'{s.fit:.4g}' for s in sols)}): kept {who}'s, {how}")
        return chosen

    def solve_here(self, request: SolveRequest) -> SubsystemSolution:
        """The request solved in this process, on the slice this job sent (the first replica's solver)."""
        return self.backends[0].solve_here(request)
