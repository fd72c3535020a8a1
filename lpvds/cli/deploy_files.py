"""``lpvds deploy-files``: the shipped deployment files (Zenoh configurations, ACL, systemd units)."""

from __future__ import annotations

import sys
from pathlib import Path


from lpvds.atomic import write_atomic
from lpvds.errors import LPVDSError
from lpvds.cli.common import (EXIT_OK)


def deploy_files() -> dict[str, object]:
    """{relative name: readable file} of the deployment files: the package data of lpvds.deploy in
    an installed wheel, the checkout's deploy/ folder in a source tree (or an older editable install)."""
    from importlib import resources
    try:
        root = resources.files("lpvds.deploy")
    except ModuleNotFoundError:
        root = Path(__file__).resolve().parents[2] / "deploy"
    files = {}

    def walk(node, prefix=""):
        for entry in sorted(node.iterdir(), key=lambda e: e.name):
            if entry.name.startswith((".", "__")):
                continue
            if entry.is_dir():
                walk(entry, f"{prefix}{entry.name}/")
            elif entry.is_file():
                files[prefix + entry.name] = entry
    if root.is_dir():
        walk(root)
    return files


def cmd_deploy_files(args) -> int:
    """``lpvds deploy-files [DIR]``: list the shipped deployment files, print one, or copy them to DIR."""
    files = deploy_files()
    if not files:
        raise LPVDSError("no deployment files found in this install (lpvds.deploy)")
    if args.print_name is not None:
        name = args.print_name if args.print_name in files else next(
            (n for n in files if n.rsplit("/", 1)[-1] == args.print_name), None)
        if name is None:
            raise LPVDSError(f"no deployment file {args.print_name!r}; there are: {', '.join(files)}")
        sys.stdout.write(files[name].read_text())
        return EXIT_OK
    if args.dir is None:
        print("\n".join(files))
        return EXIT_OK
    out = Path(args.dir)
    clash = [n for n in files if (out / n).exists()]
    if clash and not args.force:
        raise LPVDSError(f"{out} already has {', '.join(clash)} (--force overwrites)")
    for name, src in files.items():
        dest = out / name
        dest.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(dest, src.read_bytes())
    print(f"{len(files)} deployment files written to {out}: {', '.join(files)}")
    return EXIT_OK


def register(sub) -> None:
    """Add ``deploy-files`` and its flags to the subparsers ``sub``."""
    fp = sub.add_parser("deploy-files", help="the shipped deployment files (Zenoh configurations, ACL, systemd "
                                             "units): list them, print one, or copy them all to DIR")
    fp.add_argument("dir", type=Path, nargs="?", help="copy every file here (folders as shipped, e.g. systemd/)")
    fp.add_argument("--print", dest="print_name", metavar="NAME", help="print one file, e.g. router-acl.json5")
    fp.add_argument("--force", action="store_true", help="with DIR: overwrite files already there")
    fp.set_defaults(run=cmd_deploy_files, json=False)
