"""Every key expression the coordinator, the workers and the runtime use (strings only; no Zenoh).

A worker announces the liveliness token ``worker(id)``, answers queries on ``worker_rpc(id)`` and
publishes heartbeats on ``worker_progress(id)``; a coordinator puts its job's decomposition under
``job(owner, job_id)``; models go out on ``model(name)``, and a runtime takes targets and pushes and
publishes its status on ``runtime(name, what)``. The routers' access control (``tls.acl_config``) is
written in the same terms.
"""

from __future__ import annotations

#: every worker's keys are under this prefix
WORKERS = "lpvds/worker"
#: every coordinator's job keys are under this prefix, then the coordinator's identity
JOBS = "lpvds/job"
#: any worker's liveliness token, any worker's heartbeats
ANY_WORKER, ANY_PROGRESS = f"{WORKERS}/*", f"{WORKERS}/*/progress"


def worker(wid: str) -> str:
    """The liveliness token of worker ``wid``."""
    return f"{WORKERS}/{wid}"


def worker_rpc(wid: str) -> str:
    """Where worker ``wid`` answers setup and solve queries."""
    return f"{WORKERS}/{wid}/rpc"


def worker_progress(wid: str) -> str:
    """Where worker ``wid`` publishes its heartbeats."""
    return f"{WORKERS}/{wid}/progress"


def job(owner: str, job_id: str) -> str:
    """The keys of coordinator ``owner``'s job ``job_id`` (its decomposition is ``job(...)/decomposition``)."""
    return f"{JOBS}/{owner}/{job_id}"


def model(name: str) -> str:
    """Where certified models named ``name`` are published."""
    return f"lpvds/model/{name}"


def runtime(name: str, what: str) -> str:
    """A runtime's ``what`` (target, push, status) for the models named ``name``."""
    return f"lpvds/runtime/{name}/{what}"
