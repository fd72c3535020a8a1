"""Child processes that die with their parent, and stop signals turned into an exception.

``die_with_parent`` (in a forked child) and ``child_preexec`` (a ``preexec_fn`` for Popen) give a
child a parent-death signal: Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, with the race after fork
handled (a parent that died before the call is noticed by ``getppid()``). Local workers and the
Rerun web viewer are started this way, so that even a SIGKILLed ``lpvds`` leaves none behind.

``stop_on_signals`` makes SIGTERM and SIGHUP raise :class:`Stopped` in the main thread, so that the
``finally`` blocks that stop workers and viewers run and no partial output is written; the CLI then
exits with 128 + the signal number (143 for SIGTERM, 129 for SIGHUP; Ctrl-C stays 130).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
from typing import Callable

PR_SET_PDEATHSIG = 1
_PRCTL: list = []  # libc's prctl, looked up in the parent: a child between fork and exec only calls it


def _prctl():
    if not _PRCTL:
        fn = None
        if sys.platform.startswith("linux"):
            try:
                fn = ctypes.CDLL(None, use_errno=True).prctl
            except (OSError, AttributeError):
                fn = None
        _PRCTL.append(fn)
    return _PRCTL[0]


def die_with_parent(parent_pid: int, sig: int = signal.SIGKILL) -> None:
    """In a freshly forked child: have the kernel send ``sig`` when the parent dies (Linux), and
    end now if it already has (then the child was re-parented: ``getppid()`` is no longer
    ``parent_pid``). Where prctl is missing only that check is done. The parent should call
    ``_prctl()`` before forking (``child_preexec`` does), so that the child loads no library."""
    prctl = _prctl()
    if prctl is not None:
        prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), sig)
        os._exit(1)


def child_preexec() -> Callable[[], None]:
    """A ``preexec_fn`` for subprocess.Popen: the child gets SIGKILL when this process dies."""
    _prctl()
    parent = os.getpid()
    return lambda: die_with_parent(parent)


def children(pid: int) -> list[int]:
    """Pids whose parent is ``pid`` (from /proc/*/stat; Linux), zombies left out."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                stat = fh.read()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(entry))
    return sorted(out)


def alive(pid: int) -> bool:
    """The process exists and is not a zombie (Linux /proc; elsewhere kill(pid, 0))."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            stat = fh.read()
        return stat[stat.rindex(")") + 2] != "Z"
    except FileNotFoundError:
        return False
    except OSError:
        try:
            os.kill(pid, 0)
            return True
        except ProcessLookupError:
            return False
        except PermissionError:
            return True


def new_file_mode() -> int:
    """The mode open() gives a new file: 0o666 less this process's umask (tempfile.mkstemp makes
    0o600 files; products written through it are chmod-ed to this before their rename)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # elsewhere: read it by setting it (and put it back at once)
    os.umask(mask)
    return 0o666 & ~mask


# -- stop signals -----------------------------------------------------------------------------------
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)   # Ctrl-C stops the workers at once too
GRACE_S = 8.0  # after a stop signal, cleanup longer than this ends the process at once
on_stop: list[Callable[[], None]] = []  # quick, non-blocking actions run first (e.g. SIGTERM to workers)


class Stopped(BaseException):
    """A stop signal (SIGTERM, SIGHUP, SIGINT) received; ``exit_code`` is 128 + its number."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum

    @property
    def name(self) -> str:
        """The signal's name, e.g. "SIGTERM"."""
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        """128 + the signal's number (the shell's convention)."""
        return 128 + self.signum


@contextlib.contextmanager
def stop_on_signals():
    """Within the block, SIGTERM, SIGHUP and SIGINT run ``on_stop`` and raise Stopped in the main thread. A
    second signal, or a cleanup that lasts GRACE_S, ends the process with the exit code at once.
    Outside the main thread this does nothing (signals are the main thread's)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    done, fired = threading.Event(), []

    def exit_later(code):
        if not done.wait(GRACE_S):
            os._exit(code)

    def handler(signum, frame):
        for action in list(on_stop):
            try:
                action()
            except Exception:
                pass
        if fired:
            os._exit(128 + signum)
        fired.append(signum)
        threading.Thread(target=exit_later, args=(128 + signum,), daemon=True).start()
        raise Stopped(signum)

    old = {s: signal.signal(s, handler) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        done.set()
