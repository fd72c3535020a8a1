"""One learn's subsystem solves over Zenoh, start to stop: the coordinator's session, the local
worker processes when asked for (``lpvds learn --workers N``), the learner run on the Zenoh backend,
and every process it started stopped again, whatever happens."""

from __future__ import annotations

import time
from collections.abc import Callable

from lpvds.coordinator.backend import WORKER_TIMEOUT_S
from lpvds.errors import LPVDSError
from lpvds.procs import on_stop


def fit_over_zenoh(learner, demos, conf=None, *, local_workers: int = 0, worker_timeout: float = WORKER_TIMEOUT_S,
                   say: Callable[[str], None] = lambda line: None, on_progress=None,
                   replicas: int | None = 1, audit: float = 0.0, owner: str = "local", fit=None) -> float:
    """``learner.fit_demos(demos)`` (or ``fit()``, e.g. an update) with its subsystems solved by workers over Zenoh.

    conf: the coordinator's zenoh.Config, reaching workers already running (they have
    ``worker_timeout`` seconds [s] to appear); None: start ``local_workers`` worker processes on a
    free loopback port (they get at least 60 s). say: one line per event; on_progress: the
    backend's per-subsystem progress callback. replicas: R ≥ 2 solves every subsystem on R workers of
    distinct identities and takes only answers they agree on (:mod:`coordinator.replicas`); None:
    2 when two identities come, else 1 (said); audit: the fraction of the subsystems this process
    re-solves to check the workers' answers (:mod:`coordinator.audit`; 0: none); owner: this
    coordinator's identity (its TLS name), under which its jobs' keys are. Returns the seconds [s] spent importing the solvers
    before forking local workers (0 without). Raises LPVDSError when no worker answers."""
    from lpvds.coordinator.backend import ZenohSubsystems
    from lpvds.coordinator.local_workers import LocalWorkers, free_loopback_port
    from lpvds.transport.zenoh_config import ZenohUnreachable, init_zenoh_logging, open_session, zenoh_config

    workers, wait, startup_s = None, worker_timeout, 0.0
    if conf is None:
        from lpvds.subsystem import import_solvers
        init_zenoh_logging()
        endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        conf, wait = zenoh_config(mode="peer", listen=[endpoint], role="coordinator"), max(worker_timeout, 60.0)
        startup_s = import_solvers()   # the forked workers inherit them
        workers = LocalWorkers(local_workers, endpoint, fork=True)   # before this process opens a session
        on_stop.append(workers.terminate)   # a stop signal stops them at once (they die with us anyway)
        say(f"started {local_workers} local workers on {endpoint}")

    def abandon():   # the job failed or was stopped: no graceful wait
        if workers is not None:
            on_stop.remove(workers.terminate)
            workers.stop(timeout=1.0)

    try:
        session = open_session(conf, say=say, timeout=wait)
    except ZenohUnreachable as e:
        abandon()
        raise LPVDSError(f"no subsystem workers answered within {wait:g} s: {e}") from None
    except BaseException:
        abandon()
        raise
    with session:
        try:
            if replicas == 1:
                backend = ZenohSubsystems(session, worker_timeout=worker_timeout, wait_for_workers=wait,
                                          on_event=say, on_progress=on_progress, settle=workers is None,
                                          owner=owner)
            else:
                from lpvds.coordinator.replicas import ReplicatedSubsystems
                backend = ReplicatedSubsystems(session, replicas or 2, worker_timeout=worker_timeout,
                                               wait_for_workers=wait, on_event=say, on_progress=on_progress,
                                               fallback_after=2.0 if replicas is None else None,
                                               settle=workers is None, owner=owner)
            if audit > 0:
                from lpvds.coordinator.audit import AuditedSubsystems
                backend = AuditedSubsystems(backend, audit, on_event=say)
            if workers is not None:
                _wait_for_local(backend, workers, wait)
            live = len(backend.live_workers())
            say(f"job {backend.job}: " + (f"{live} worker{'' if live == 1 else 's'} present" if live else
                                          "waiting for workers (they are given work as they come)"))
            learner.backend = backend
            try:
                (fit or (lambda: learner.fit_demos(demos)))()
            finally:
                backend.close()
        except BaseException:
            abandon()
            raise
        if workers is not None:
            on_stop.remove(workers.terminate)
            workers.stop()
    return startup_s


def _wait_for_local(backend, workers, wait: float) -> None:
    """Until every local worker still running has announced itself (so that the work spreads), or
    ``wait`` seconds; LPVDSError when all of them exited before the job began."""
    deadline = time.monotonic() + wait
    while (len(backend.live_workers()) < sum(p.poll() is None for p in workers.procs)
           and time.monotonic() < deadline):
        time.sleep(0.02)
    if not any(p.poll() is None for p in workers.procs):
        raise LPVDSError(f"the {len(workers.procs)} local workers exited (codes "
                         f"{', '.join(str(p.poll()) for p in workers.procs)}) before the job began")
