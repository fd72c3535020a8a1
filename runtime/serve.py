"""The Rerun web viewer served by the ``rerun`` CLI on 127.0.0.1 (the SDK's servers bind every interface)."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


class WebViewer:
    """``rerun --serve-web --bind 127.0.0.1``: grpc_url for the SDK, web_url for a browser."""

    def __init__(self, grpc_port: int | None = None, web_port: int | None = None):
        self.grpc_port, self.web_port = grpc_port or _free_port(), web_port or _free_port()
        env = dict(os.environ, TELEMETRY_ENABLED="false")
        self.proc = subprocess.Popen([rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--port", str(self.grpc_port),
                                      "--web-viewer-port", str(self.web_port)], env=env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     start_new_session=True)  # `rerun` is a wrapper: stop its whole group
        deadline = time.monotonic() + 20
        while True:
            try:
                socket.create_connection(("127.0.0.1", self.grpc_port), timeout=0.2).close()
                break
            except OSError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("the rerun web viewer did not start") from None
                time.sleep(0.1)

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"

    @property
    def web_url(self) -> str:
        return f"http://127.0.0.1:{self.web_port}/?url={self.grpc_url}"

    def stop(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                return
            try:
                self.proc.wait(5)
                return
            except subprocess.TimeoutExpired:
                continue
