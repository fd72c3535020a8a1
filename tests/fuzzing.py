"""How many examples each fuzzer draws. The ``ci`` profile (the default, the suite's) draws a fifth of what
the ``thorough`` one draws (``LPVDS_FUZZ=thorough``; ``python bench/bench_fuzz.py`` runs the fuzzers so)."""

from __future__ import annotations

import os

PROFILE = os.environ.get("LPVDS_FUZZ", "ci")
if PROFILE not in ("ci", "thorough"):
    raise ValueError(f"LPVDS_FUZZ={PROFILE!r}: ci or thorough")


def examples(thorough: int) -> int:
    """The examples a fuzzer draws: ``thorough`` under the thorough profile, a fifth of it (at least 200) under ci."""
    return thorough if PROFILE == "thorough" else max(200, thorough // 5)
