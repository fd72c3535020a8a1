"""Local worker processes for the embedded default (``lpvds learn --workers N``)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalWorkers:
    """N ``lpvds worker`` processes connecting to ``endpoint``; stopped (SIGTERM, then SIGKILL) on exit."""

    def __init__(self, n: int, endpoint: str, *, prefix: str = "local"):
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
        self.procs = [subprocess.Popen([sys.executable, "-m", "lpvds.cli", "worker", "--connect", endpoint,
                                        "--id", f"{prefix}-{os.getpid()}-{k}", "--quiet"],
                                       env=env, stdin=subprocess.DEVNULL)
                      for k in range(n)]

    def stop(self, timeout: float = 5.0) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
