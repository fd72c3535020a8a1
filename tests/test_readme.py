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
    ci = (README.parent / ".ci" / "run").read_text()
    assert test_cmd.replace(".venv/bin/python -m pytest -q", "") == "" and ".venv/bin/python -m pytest -q" in ci
