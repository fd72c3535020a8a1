"""The source tree's door to lpvds.transport, whose modules are in the top-level folder transport/ (a wheel
installs that folder as lpvds/transport itself: pyproject.toml's package-dir)."""

from pathlib import Path

__path__ = [str(Path(__file__).resolve().parents[2] / "transport")]
