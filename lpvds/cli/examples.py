"""``lpvds examples``: the built-in example data, listed or copied."""

from __future__ import annotations

from pathlib import Path


from lpvds.atomic import write_atomic
from lpvds.errors import LPVDSError
from lpvds.cli.common import (EXIT_OK)


def example_files() -> dict[str, object]:
    """{name: readable file} of the built-in example data (the package data of lpvds.examples,
    in a wheel as in a checkout): the demonstrations and their NOTICE.md."""
    from importlib import resources
    return {e.name: e for e in sorted(resources.files("lpvds.examples").iterdir(), key=lambda e: e.name)
            if e.is_file() and not e.name.startswith((".", "__")) and not e.name.endswith((".py", ".pyc"))}


def cmd_examples(args) -> int:
    """``lpvds examples [DIR]``: list the built-in example data, or copy it to DIR."""
    files = example_files()
    if not files:
        raise LPVDSError("no example files found in this install (lpvds.examples)")
    if args.dir is None:
        print("\n".join(files))
        return EXIT_OK
    out = Path(args.dir)
    if out.exists() and not out.is_dir():
        raise LPVDSError(f"{out} exists and is not a folder")
    clash = [n for n in files if (out / n).exists()]
    if clash and not args.force:
        raise LPVDSError(f"{out} already has {', '.join(clash)} (--force overwrites)")
    out.mkdir(parents=True, exist_ok=True)
    for name, src in files.items():
        write_atomic(out / name, src.read_bytes())
    demos = [n for n in files if n.endswith(".npz")]
    print(f"{len(files)} example files written to {out}: {', '.join(files)}"
          + (f"\nlearn one with: lpvds learn {out / demos[0]} --out model.npz" if demos else ""))
    return EXIT_OK


def register(sub) -> None:
    """Add ``examples`` and its flags to the subparsers ``sub``."""
    ep = sub.add_parser("examples", help="the built-in example data (the Panda openbox demonstrations): list "
                                         "them, or copy them to DIR (from an installed wheel too)")
    ep.add_argument("dir", type=Path, nargs="?", help="folder to copy them to (made if missing)")
    ep.add_argument("--force", action="store_true", help="with DIR: overwrite files already there")
    ep.set_defaults(run=cmd_examples, json=False)
