"""README code blocks that tests/test_readme.py and the other tests do not run: each run here as
written, from a folder laid out as a clone (lpvds/examples/ reachable) or after `lpvds examples .`.
The commands proposed for the README are run as typed in tests/test_cli_hygiene.py."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lpvds.examples import OPENBOX

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
ENV = dict(os.environ, TELEMETRY_ENABLED="false",
           PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")

EXAMPLES = "lpvds examples ."   # the command proposed for the README (tests/test_cli_hygiene.py runs it too)


def blocks(lang: str) -> list[str]:
    """The README's code blocks of ``lang``, then those of every page of docs/."""
    pages = [README, *sorted((ROOT / "docs").glob("*.md"))]
    return [b for page in pages for b in re.findall(rf"```{lang}\n(.*?)```", page.read_text(), re.S)]


def sh(cmd: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "-c", cmd], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=timeout)


def test_python_block_runs_as_written_after_lpvds_examples(tmp_path):
    """The Python block, unchanged, in a folder where `lpvds examples .` put openbox.npz; the model
    it saves records its sampling box (the learner does), and check samples there."""
    (code,) = [b for b in blocks("python") if "from lpvds import LPVDS" in b]   # the estimator's block
    r = sh(EXAMPLES, tmp_path)
    assert r.returncode == 0 and (tmp_path / "openbox.npz").is_file(), r.stderr
    run = subprocess.run([sys.executable, "-c", code + "\nassert est.certificate_.certified\n"
                          "assert est.predict(q).shape == (10, 7)\n"],
                         cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    (gate,) = [b for b in blocks("python") if "require_certified" in b]   # docs/python.md: the gate, as written
    run = subprocess.run([sys.executable, "-c", gate + "\nassert cert.certified\n"], cwd=tmp_path, env=ENV,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    c = sh("lpvds check model.npz --json --samples 5000", tmp_path)
    out = json.loads(c.stdout)
    assert c.returncode == 0 and out["certified"] is True and out["n_samples"] == 5000
    assert out["box_source"] == "recorded"


def test_toml_layout_block_parses_and_learns(tmp_path):
    from lpvds.data import load_demos
    from lpvds.layout import parse_layout
    from lpvds.learner import LPVDS
    (toml,) = blocks("toml")
    path = tmp_path / "layout.toml"
    path.write_text(toml)
    lay = parse_layout(str(path), 7)
    assert [s.owns for s in lay.subsystems] == [(0, 1, 2), (3, 4), (5, 6)]
    assert [s.reads for s in lay.subsystems] == [(3, 4), (0, 5), (4,)]
    est = LPVDS(str(path), n_components=2, check_samples=2000, max_points=1500).fit_demos(load_demos(OPENBOX))
    assert est.certificate_.certified, est.certificate_.failures
    assert est.layout_.name == lay.name


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


def test_worker_then_learn_block_runs_as_typed(tmp_path):
    """The "Distributed solve" block (a worker in the background, a job that uses it), as typed,
    from a folder where lpvds/examples/openbox.npz resolves as in a clone."""
    block = next(b for b in blocks("bash") if "lpvds worker --listen tcp/127.0.0.1:7448 &" in b)
    if not _port_free(7448):
        pytest.skip("port 7448 (the README's) is in use on this machine")
    (tmp_path / "lpvds").symlink_to(ROOT / "lpvds")
    # the block as typed, then the background worker stopped (by its job id, $!)
    r = sh(block.strip() + "\nrc=$?\nkill $! 2>/dev/null; wait $! 2>/dev/null\nexit $rc", tmp_path, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert (tmp_path / "m.npz").is_file() and "\ncertified: margin" in r.stdout
    assert _port_free(7448)


@pytest.mark.slow
def test_setup_block_demo_runs(tmp_path):
    """The first block's `.venv/bin/lpvds demo` (the install before it is test_packaging's), from a
    folder with the checkout's .venv."""
    (first,) = blocks("bash")[:1]
    demo = first.strip().splitlines()[0].rpartition("&& ")[2]
    assert demo == ".venv/bin/lpvds demo"
    (tmp_path / ".venv").symlink_to(sys.prefix)
    r = sh(demo, tmp_path, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    for name in ("openbox-model.npz", "openbox-rollouts.png", "openbox-sim.rrd"):
        assert (tmp_path / "lpvds-demo" / name).stat().st_size > 0
    assert np.load(tmp_path / "lpvds-demo" / "openbox-model.npz", allow_pickle=False) is not None
