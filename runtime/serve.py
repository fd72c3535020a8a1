"""The Rerun web viewer served by the ``rerun`` CLI on 127.0.0.1 (the SDK's servers bind every interface)."""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from lpvds.errors import LPVDSError
from lpvds.procs import child_preexec


# Analytics off for every rerun CLI process (viewer, `rerun rrd ...`). TELEMETRY_ENABLED=false turns off
# its performance telemetry (re_perf_telemetry) only: rerun 0.41 still writes analytics_enabled: true to
# ~/.config/rerun/analytics.json and queues a "cli_command_invoked" event for tel.rerun.io, unless it
# sees CI in its environment (then re_analytics does not start). Neither changes the user's own config.
NO_ANALYTICS = {"TELEMETRY_ENABLED": "false", "CI": "1"}


def rerun_env(env: dict | None = None) -> dict:
    """``env`` (default: this process's) with Rerun's analytics and telemetry off, for a rerun CLI process."""
    return {**(os.environ if env is None else env), **NO_ANALYTICS}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rerun_cli() -> str:
    """The rerun viewer binary itself (shipped in rerun-sdk's rerun_cli package), else the `rerun`
    wrapper script, which runs that binary as its own child."""
    try:
        spec = importlib.util.find_spec("rerun_cli")
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin:
        binary = Path(spec.origin).with_name("rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


class WebViewer:
    """``rerun --serve-web --bind 127.0.0.1``: grpc_url for the SDK, web_url for a browser.

    The viewer is the rerun binary itself, in its own process group, with a parent-death signal:
    it ends with ``stop()``, and with this process however that ends (even SIGKILL)."""

    def __init__(self, grpc_port: int | None = None, web_port: int | None = None):
        self.grpc_port, self.web_port = grpc_port or _free_port(), web_port or _free_port()
        env = rerun_env()
        self.proc = subprocess.Popen([rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--port", str(self.grpc_port),
                                      "--web-viewer-port", str(self.web_port)], env=env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
                                     start_new_session=True,  # its own group: stop() ends all of it
                                     preexec_fn=child_preexec())  # and it dies with this process
        deadline = time.monotonic() + 20
        while True:
            try:
                socket.create_connection(("127.0.0.1", self.grpc_port), timeout=0.2).close()
                break
            except OSError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    self.stop()
                    raise LPVDSError(f"the rerun web viewer ({rerun_cli()}) did not start") from None
                time.sleep(0.1)

    @property
    def grpc_url(self) -> str:
        """Where a recording streams to (rerun+http on 127.0.0.1)."""
        return f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"

    @property
    def web_url(self) -> str:
        """The web viewer's address for a browser (http on 127.0.0.1)."""
        return f"http://127.0.0.1:{self.web_port}/?url={self.grpc_url}"

    def terminate(self) -> None:
        """SIGTERM to the viewer's group; returns at once (a signal handler may call it)."""
        if self.proc.returncode is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except (ProcessLookupError, PermissionError):
                pass

    def stop(self) -> None:
        """End the viewer (SIGTERM, then SIGKILL after 5 s) and reap it; idempotent."""
        if self.proc.returncode is not None:
            return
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
