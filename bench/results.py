"""bench/RESULTS.md, written by the benches: one section per bench, replaced whenever it runs again.

    from results import record
    record("distributed", table_lines, "python bench/bench_distributed.py")

Each section holds the command, the machine (CPU model, cores, memory), the date, and the table as the
bench printed it.
"""

from __future__ import annotations

import datetime as dt
import os
import platform
import re
import sys
from pathlib import Path

#: the file the benches write: bench/RESULTS.md, or $LPVDS_RESULTS when set (the tests' runs write elsewhere)
RESULTS = Path(os.environ.get("LPVDS_RESULTS") or Path(__file__).resolve().parent / "RESULTS.md")
HEAD = "# Measured results\n\nWritten by the benches under `bench/` (each section by the command it names).\n"


def machine() -> str:
    """'CPU model, N cores, M GiB' of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2 ** 30
    except (ValueError, OSError):
        mem = float("nan")
    return f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB, Python {platform.python_version()}"


def record(section: str, lines: list[str], command: str | None = None) -> Path:
    """Replace (or add) ``## section`` in bench/RESULTS.md with the table ``lines``; atomically."""
    command = command or "python " + " ".join([Path(sys.argv[0]).as_posix().split("/main/")[-1], *sys.argv[1:]])
    body = (f"## {section}\n\n`{command}` on {machine()}, {dt.date.today().isoformat()}:\n\n```\n"
            + "\n".join(lines) + "\n```\n")
    text = RESULTS.read_text() if RESULTS.is_file() else HEAD
    pattern = re.compile(rf"^## {re.escape(section)}\n.*?(?=^## |\Z)", re.S | re.M)
    text = pattern.sub(lambda m: body + "\n", text) if pattern.search(text) else text.rstrip("\n") + "\n\n" + body
    tmp = RESULTS.with_name(f".{RESULTS.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, RESULTS)
    return RESULTS
