"""Local worker processes for the embedded default (``lpvds learn --workers N``).

They die with their coordinator whatever stops it: each gets a parent-death signal (Linux
``prctl(PR_SET_PDEATHSIG, SIGKILL)``, so that even a SIGKILLed coordinator leaves none behind),
and ``LocalWorkers.stop`` (SIGTERM, then SIGKILL) runs on every orderly exit.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

from lpvds.procs import _prctl, child_preexec, die_with_parent


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Forked:
    """A forked child, with the part of Popen's interface that LocalWorkers uses."""

    def __init__(self, pid: int):
        self.pid, self.returncode = pid, None

    def poll(self):
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def send_signal(self, sig):
        if self.poll() is None:
            os.kill(self.pid, sig)

    def kill(self):
        self.send_signal(signal.SIGKILL)

    def wait(self, timeout=None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
            time.sleep(0.01)
        return self.returncode


class LocalWorkers:
    """N worker processes connecting to ``endpoint``; stopped (SIGTERM, then SIGKILL) on exit.

    ``fork=True`` (Linux) forks this process, whose numpy, scipy, cvxpy and scikit-learn are
    already imported, so that workers are ready in milliseconds; it must be called before this
    process opens a Zenoh session. Otherwise each worker is a fresh ``lpvds worker`` process.
    """

    def __init__(self, n: int, endpoint: str, *, prefix: str = "local", fork: bool = False):
        self.procs = []
        for k in range(n):
            wid = f"{prefix}-{os.getpid()}-{k}"
            if fork and hasattr(os, "fork"):
                parent = os.getpid()
                _prctl()
                pid = os.fork()
                if pid == 0:  # the worker
                    code = 1
                    try:
                        die_with_parent(parent)
                        # the coordinator's handlers are not the worker's: serve() sets SIGTERM/SIGINT
                        try:
                            signal.signal(signal.SIGHUP, signal.SIG_DFL)
                            signal.signal(signal.SIGTERM, signal.SIG_DFL)
                            signal.signal(signal.SIGINT, signal.default_int_handler)
                        except ValueError:  # forked from another thread: nothing was installed
                            pass
                        from lpvds.transport.zenoh_config import zenoh_config
                        from lpvds.subsystem_worker.worker import serve
                        serve(zenoh_config(connect=[endpoint], role="worker"), worker_id=wid,
                              log=lambda *a, **kw: None, retry_s=0.02)  # the coordinator listens in a moment
                        code = 0
                    except Exception as e:  # say why, in one line (the coordinator notices the exit)
                        print(f"lpvds worker {wid}: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
                    finally:
                        os._exit(code)
                self.procs.append(_Forked(pid))
            else:
                env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
                self.procs.append(subprocess.Popen([sys.executable, "-m", "lpvds.cli", "worker", "--connect", endpoint,
                                                    "--id", wid, "--quiet"], env=env, stdin=subprocess.DEVNULL,
                                                   preexec_fn=child_preexec()))

    def terminate(self) -> None:
        """SIGTERM to every worker still running; returns at once (a signal handler may call it)."""
        for p in self.procs:
            try:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            except (ProcessLookupError, ChildProcessError):
                pass

    def kill(self) -> None:
        """SIGKILL to every worker still running; returns at once."""
        for p in self.procs:
            try:
                if p.poll() is None:
                    p.kill()
            except (ProcessLookupError, ChildProcessError):
                pass

    def stop(self, timeout: float = 5.0) -> None:
        """SIGTERM to every worker, then wait up to ``timeout`` [s] each before SIGKILL."""
        self.terminate()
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
