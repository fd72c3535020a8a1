"""Helpers for tests that run lpvds processes: read a process's output up to a line."""

from __future__ import annotations

import subprocess
import time


def wait_line(proc: subprocess.Popen, needle: str, timeout: float = 60.0) -> list[str]:
    """Lines of proc's (text, line-buffered) stdout up to the first that contains needle; raises
    AssertionError with what was seen when the output ends or the deadline passes."""
    seen, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line.rstrip("\n"))
        if needle in line:
            return seen
    raise AssertionError(f"no {needle!r} in {seen}")
