"""Built-in example data (see NOTICE.md for its source and licence)."""

from pathlib import Path

OPENBOX = Path(__file__).with_name("openbox.npz")
