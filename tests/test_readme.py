"""The README's Python example runs as written (on the built-in example)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from lpvds.examples import OPENBOX

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example(tmp_path, monkeypatch):
    code = re.search(r"```python\n(.*?)```", README.read_text(), re.S).group(1)
    monkeypatch.chdir(tmp_path)
    namespace = {"q": np.load(OPENBOX)["q"][0, ::100]}
    exec(compile(code.replace('"openbox.npz"', repr(str(OPENBOX))), "README.md", "exec"), namespace)
    assert namespace["est"].certificate_.certified
    assert (tmp_path / "model.npz").exists()


def test_readme_first_lines_are_the_two_setup_commands():
    block = re.search(r"```bash\n(.*?)```", README.read_text(), re.S).group(1).strip().splitlines()
    assert block[0].startswith("python3 -m venv .venv") and "lpvds demo" in block[0]
    test_cmd = block[1]
    # the README's test command is the line .ci/run runs, slow tests included
    ci = [line for line in (README.parent / ".ci" / "run").read_text().splitlines() if "pytest" in line
          and not line.startswith("#")]
    assert ci == [test_cmd], (ci, test_cmd)
    assert test_cmd == ".venv/bin/python -m pytest -q && .venv/bin/python -m pytest -q -m slow"


def _commands_tests_run() -> list[str]:
    """The README commands that other tests run as typed (each test keeps them in a constant)."""
    import importlib
    netns, packaging, speed, anyarm, lasa, hygiene, live, pictures, grasp, multilimb, every, update, corrections = (
        importlib.import_module(m) for m in (
            "test_netns", "test_packaging", "test_speed", "test_anyarm", "test_lasa", "test_cli_hygiene",
            "test_live_solve", "test_pictures", "test_grasp", "test_multilimb", "test_every_demo", "test_update",
            "test_corrections"))
    return [*netns.README.values(), packaging.README_BUILD, packaging.README_BASE, packaging.README_ALL,
            packaging.README_DEPLOY, *speed.README_COMMANDS, *anyarm.README, *every.README, *update.README, *corrections.DOCS,
            lasa.MAKE_SYNTHETIC, lasa.BENCH, lasa.LEARN, lasa.PLOT, lasa.INSTALL_REAL, lasa.BENCH_REAL, lasa.BENCH_ALL,
            *WHAT_YOU_GET, *hygiene.README_COMMANDS,
            *live.README_LIVE.values(), *pictures.README_SAVED,
            *grasp.NOTE, *grasp.live_commands("tcp/127.0.0.1:7447"), *grasp.CONVERT, *multilimb.SEED1, multilimb.BENCH_SEEDS, *multilimb.PRINCIPAL]


def guide_text() -> str:
    """The README and every page of docs/, one text."""
    return "\n".join(p.read_text() for p in [README, *sorted((README.parent / "docs").glob("*.md"))])


def test_readme_shows_the_commands_the_tests_run_verbatim():
    text = guide_text()
    missing = [c for c in _commands_tests_run() if c not in text]
    assert not missing, f"README and docs/ lack (or reworded) these tested commands: {missing}"


def test_the_readme_is_a_guide_of_at_most_300_lines_whose_links_resolve():
    import re as _re
    text = README.read_text()
    assert len(text.splitlines()) <= 300
    for page in [README, *sorted((README.parent / "docs").glob("*.md"))]:
        for target in _re.findall(r"\]\(([^)#]+?)(?:#[^)]*)?\)", page.read_text()):
            if "://" not in target:
                assert (page.parent / target).exists(), f"{page.name} links to {target}, which does not exist"


def test_no_dates_loads_or_issue_numbers_in_the_guides():
    """Measured tables with their dates and machines belong in bench/RESULTS.md (the benches write it)."""
    import re as _re
    bad = _re.compile(r"\b20\d\d-\d\d-\d\d\b|\b\d\d:\d\d UTC\b|\bload (average )?\d|\bissue #?\d+")
    for page in [README, *sorted((README.parent / "docs").glob("*.md"))]:
        hits = [ln for ln in page.read_text().splitlines() if bad.search(ln)]
        assert not hits, f"{page.name}: {hits[:3]}"


# "What you get": run as typed from a folder where lpvds/examples/openbox.npz resolves as in a clone
WHAT_YOU_GET = ["lpvds learn lpvds/examples/openbox.npz --out model.npz",
                "lpvds check model.npz lpvds/examples/openbox.npz",
                "lpvds plot model.npz lpvds/examples/openbox.npz --png rollouts.png"]


def test_what_you_get_runs_as_typed(tmp_path):
    import os
    import subprocess
    import sys
    (tmp_path / "lpvds").symlink_to(README.parent / "lpvds")
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    text = README.read_text()
    out = {}
    for cmd in WHAT_YOU_GET:
        assert f"$ {cmd}" in text
        r = subprocess.run(["bash", "-c", cmd], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, (cmd, r.stdout[-2000:], r.stderr[-2000:])
        out[cmd] = r.stdout
    assert "\ncertified: margin" in out[WHAT_YOU_GET[0]]
    assert "learned from this data" in out[WHAT_YOU_GET[1]] and "converged 100%" in out[WHAT_YOU_GET[1]]
    assert (tmp_path / "rollouts.png").stat().st_size > 10_000
