"""bench/bench_mutation.py runs as the README types it (with the `mutation` extra), on a copy: the
checkout's core files are left as they were, and the table and the JSON agree."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("cosmic_ray", reason="the mutation extra (pip install -e '.[mutation]')")

ROOT = Path(__file__).resolve().parents[1]
#: as in the README's benchmark table (python: this interpreter)
README_COMMAND = "python bench/bench_mutation.py --modules composition --max-mutants 2"


def _digest():
    return hashlib.sha256((ROOT / "lpvds" / "composition.py").read_bytes()).hexdigest()


@pytest.mark.slow
def test_bench_mutation_as_typed(tmp_path):
    before = _digest()
    out = tmp_path / "mutation.json"
    args = README_COMMAND.split()[1:] + ["--json", str(out)]
    r = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert _digest() == before                     # the mutants lived in the copy only
    (row,) = json.loads(out.read_text())["modules"]
    assert row["module"] == "composition" and row["mutants"] == 2
    assert row["killed"] + row["survived"] + row["timeout"] + row["incompetent"] == 2
    assert len(row["survivors"]) == row["survived"] and all(s["diff"].startswith("---") for s in row["survivors"])
    line = next(l for l in r.stdout.splitlines() if l.startswith("composition "))
    assert line.split()[1:5] == [str(row[k]) for k in ("mutants", "killed", "survived", "timeout")]


def test_bad_module_is_refused():
    r = subprocess.run([sys.executable, "bench/bench_mutation.py", "--modules", "nosuch"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--modules: unknown module(s) nosuch" in r.stderr
