"""Audits: the coordinator re-solves a random fraction of the subsystems itself and excludes a worker
whose answer it cannot reproduce.

``AuditedSubsystems(backend, fraction)`` wraps a Zenoh backend (:class:`coordinator.backend.ZenohSubsystems`
or :class:`coordinator.replicas.ReplicatedSubsystems`): ``start`` draws ⌈fraction × N⌉ of the N
subsystems (seeded by the job id: not known to a worker beforehand) and builds their solvers here; every
call then solves the audited subsystems' requests here too and compares each worker's answer with its own
(:func:`lpvds.verify.disagreement`, the tolerance replicas agree within). A worker that disagrees is named,
excluded for the job (its subsystems go to other workers) and the coordinator's own answer is used.
"""

from __future__ import annotations

import math
import zlib
from typing import Callable, Sequence

import numpy as np

from lpvds.errors import LPVDSError
from lpvds.negotiation import SolveRequest
from lpvds.subsystem import SolverSettings, SubsystemData, SubsystemSolution
from lpvds.verify import disagreement


class AuditedSubsystems:
    """``backend`` with a fraction (0 < F ≤ 1) of its subsystems re-solved here (module docstring)."""

    def __init__(self, backend, fraction: float, *, on_event: Callable[[str], None] | None = None):
        if not 0 < fraction <= 1:
            raise LPVDSError(f"--audit {fraction}: a fraction in (0, 1] of the subsystems")
        self.backend, self.fraction = backend, float(fraction)
        self.on_event = on_event or (lambda msg: None)
        self.audited: list[int] = []
        self.audits = 0                 # answers compared
        self.failed: list[dict] = []    # {"subsystem", "round", "worker", "why"}

    def __getattr__(self, name):        # job, assignment, losses, live_workers, replicas, ...: the backend's
        return getattr(self.backend, name)

    def start(self, slices: Sequence[SubsystemData], settings: SolverSettings, layout=None, numbers=None) -> None:
        """The backend's start, then the audited subsystems drawn (solved here by the backend's solve_here; numbers: as
        ZenohSubsystems.start)."""
        self.backend.start(slices, settings, layout, numbers)
        self.numbers = list(numbers) if numbers is not None else list(range(len(slices)))
        n = len(slices)
        rng = np.random.default_rng(zlib.crc32(self.backend.job.encode()))
        self.audited = sorted(int(i) for i in rng.choice(n, size=max(1, math.ceil(self.fraction * n)), replace=False))
        self.on_event(f"audit: subsystem{'s' if len(self.audited) > 1 else ''} "
                      f"{', '.join(str(self.numbers[i]) for i in self.audited)} of {n} re-solved by the coordinator")

    def __call__(self, requests: Sequence[SolveRequest]) -> list[SubsystemSolution]:
        answers = list(self.backend(requests))
        for k, r in enumerate(requests):
            if r.subsystem not in self.audited:
                continue
            own = self.backend.solve_here(r)
            self.audits += 1
            why = disagreement(own, answers[k])
            if why is None:
                continue
            worker = self.answered_by(r.subsystem)
            self.failed.append({"subsystem": r.subsystem, "round": r.round, "worker": worker, "why": why})
            self.exclude(worker)
            self.on_event(f"audit: worker {worker}'s answer for subsystem {self.numbers[r.subsystem]} round {r.round} cannot be "
                          f"reproduced ({why}); the coordinator's own is used and {worker} is not used again for this job")
            answers[k] = own
        return answers

    def answered_by(self, i: int) -> str:
        """The worker whose answer for subsystem i the backend returned last."""
        kept = getattr(self.backend, "kept_by", None)
        return kept[i] if kept is not None and i in kept else self.backend.assignment.get(i, "?")

    def exclude(self, worker: str) -> None:
        """Exclude ``worker`` for the job in every backend (its subsystems go to other workers)."""
        for b in getattr(self.backend, "backends", [self.backend]):
            with b._lock:
                b.excluded.add(worker)

    def close(self) -> None:
        """Close the backend."""
        self.backend.close()
