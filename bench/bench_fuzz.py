"""The wire fuzzers under the thorough profile (five times the suite's examples): each fuzzer's result and time.

    python bench/bench_fuzz.py

Runs ``python -m pytest tests/test_wire.py`` with ``LPVDS_FUZZ=thorough`` (tests/fuzzing.py) and prints
pytest's per-test durations.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    env = dict(os.environ, LPVDS_FUZZ="thorough")
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--durations=0",
                        str(ROOT / "tests" / "test_wire.py")], cwd=ROOT, env=env)
    return r.returncode


if __name__ == "__main__":
    sys.exit(main())
