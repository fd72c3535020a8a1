"""The core package loads none of the process-level stacks (zenoh, rerun, pinocchio)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = ("zenoh", "rerun", "rerun_bindings", "pinocchio", "pin")

SCRIPT = r"""
import importlib, json, pkgutil, sys
import lpvds, lpvds.learner, lpvds.model, lpvds.certificate
PROCESSES = ("lpvds.coordinator", "lpvds.runtime", "lpvds.subsystem_worker", "lpvds.transport")   # not the core: they use zenoh etc.
names = sorted(m.name for m in pkgutil.walk_packages(lpvds.__path__, "lpvds.")
               if not m.name.endswith(".__main__")   # `python -m` entry points run, not imported
               and not m.name.startswith(PROCESSES))
for name in names:
    importlib.import_module(name)
loaded = sorted({m.split(".")[0] for m in sys.modules})
print(json.dumps({"modules": names, "loaded": loaded}))
"""


def _run() -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env,
                         cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_core_imports_no_process_stacks():
    res = _run()
    # every module of the package was imported (the walk found them all)
    on_disk = {f"lpvds.{p.stem}" for p in (ROOT / "lpvds").glob("*.py") if p.stem != "__init__"}
    assert on_disk <= set(res["modules"])
    assert {"lpvds.learner", "lpvds.model", "lpvds.certificate"} <= set(res["modules"])
    leaked = sorted(set(FORBIDDEN) & set(res["loaded"]))
    assert not leaked, f"importing lpvds loaded {leaked}"


def test_help_and_version_import_no_numpy_no_solvers():
    """`lpvds --help` (every command's parser) and `lpvds --version` answer without importing numpy, scipy,
    scikit-learn, cvxpy, zenoh or rerun: the flags' defaults come from lpvds.defaults."""
    import subprocess
    import sys
    code = ("import sys\nfrom lpvds.cli import build_parser, main\nbuild_parser()\nmain(['--version'])\n"
            "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'numpy', 'scipy', 'sklearn', 'cvxpy', 'zenoh', 'rerun'})\n"
            "assert not heavy, heavy\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]


def test_the_worker_imports_neither_the_learner_nor_the_coordinator():
    """What ``lpvds worker`` loads to serve (its command, the worker loop, the session and the solver's warm-up):
    the subsystem solver and the transport, not the learner, the coordinator, Rerun or Pinocchio."""
    code = ("import sys\nimport lpvds.cli.worker\nfrom lpvds.subsystem_worker.worker import serve\n"
            "from lpvds.transport.zenoh_config import open_session\nfrom lpvds.subsystem import import_solvers\n"
            "from lpvds.cli.common import zenoh_conf\n"
            "bad = sorted(m for m in sys.modules if m.startswith(('lpvds.learner', 'lpvds.coordinator', 'lpvds.runtime',"
            " 'rerun', 'pinocchio', 'lpvds.selection', 'lpvds.speed')))\nassert not bad, bad\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr[-2000:]
