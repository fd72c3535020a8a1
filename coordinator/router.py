"""The Zenoh router of a deployment (``lpvds router``): a Python session in router mode, since no
``zenohd`` binary is needed; it routes until ``stop`` is set."""

from __future__ import annotations

import threading
from collections.abc import Callable


def run_router(conf, stop: threading.Event, *, ready: Callable[[list[str]], None] = lambda listening: None) -> None:
    """Route with the zenoh.Config ``conf`` (mode router) until ``stop`` is set. Other routers it
    connects to are joined when they come up, never waited for. ready(endpoints) once listening."""
    from lpvds.transport.zenoh_config import endpoints_of, open_session
    if endpoints_of(conf, "connect"):
        conf.insert_json5("connect/timeout_ms", "0")
        conf.insert_json5("connect/exit_on_failure", "false")
    with open_session(conf, wait=False):
        ready(endpoints_of(conf, "listen"))
        stop.wait()
