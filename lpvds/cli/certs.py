"""``lpvds certs``: a private CA, one TLS certificate per machine, and the router's access control."""

from __future__ import annotations

from pathlib import Path


from lpvds import extras
from lpvds.atomic import write_atomic
from lpvds.errors import LPVDSError
from lpvds.cli.common import (EXIT_OK)


def pairs(flag: str, values: list[str]) -> dict[str, str]:
    """``NAME=VALUE`` flag values as {NAME: VALUE}; a value without "=" is an error naming ``flag``."""
    out = {}
    for v in values:
        name, sep, value = v.partition("=")
        if not sep or not name or not value:
            raise LPVDSError(f"{flag} {v!r}: give NAME=VALUE")
        out[name] = value
    return out


def cmd_certs(args) -> int:
    """``lpvds certs DIR``: a private CA, one certificate per host and the ACL, written to DIR; the exit code."""
    from lpvds.transport.tls import ROLES, acl_json5, acl_roles, make_certs, role_of
    extras.require("certs", "certs", ("cryptography",))
    hosts = {n: [a for a in v.split(",") if a] for n, v in pairs("--host", args.host).items()}
    roles = {n: role_of(n) for n in args.name}
    for n, r in pairs("--role", args.role).items():
        if n not in roles:
            raise LPVDSError(f"--role {n}={r}: {n} is not one of the --name values")
        if r not in ROLES:
            raise LPVDSError(f"--role {n}={r}: a role is one of {', '.join(ROLES)}")
        roles[n] = r
    if args.days < 1:
        raise LPVDSError("--days must be at least 1")
    acl_path = args.dir / "acl.json5"
    known = {**acl_roles(acl_path), **{n: r for n, r in roles.items() if r is not None}}  # names made before stay
    written = make_certs(args.dir, args.name, hosts=hosts, roles=roles, days=args.days, force=args.force)
    write_atomic(acl_path, acl_json5(known))
    print(f"lpvds certs: CA {'made' if written['ca'] else 'reused'}: {args.dir / 'ca.pem'}"
          + (f" (its key {args.dir / 'ca-key.pem'} stays on this machine)" if written["ca"] else ""))
    for n in args.name:
        print(f"  {n}: {written[n][0]}, {written[n][1]}  ({roles[n] or 'no role: not in acl.json5'})")
    print(f"  access control for the router: {acl_path}  (lpvds router ... --acl {acl_path})")
    return EXIT_OK


def register(sub) -> None:
    """Add ``certs`` and its flags to the subparsers ``sub``."""
    tp = sub.add_parser("certs", help="a private CA and one TLS certificate per machine (for --tls DIR --tls-name NAME)")
    tp.add_argument("dir", type=Path, help="folder to write ca.pem, ca-key.pem, NAME.pem, NAME-key.pem and acl.json5 "
                                           "(an existing ca.pem and ca-key.pem there are reused)")
    tp.add_argument("--name", action="append", required=True,
                    help="certificate common name = identity (repeatable), e.g. router, coordinator, worker-1")
    tp.add_argument("--host", action="append", default=[], metavar="NAME=ADDR[,ADDR]",
                    help="addresses or DNS names the machine NAME is reached at (in its subjectAltName), "
                         "e.g. router=10.0.0.5; needed for the router: workers check that its certificate "
                         "names the address they connect to")
    tp.add_argument("--role", action="append", default=[], metavar="NAME=ROLE",
                    help="router, worker or coordinator, for acl.json5 (default: from the name's prefix: "
                         "worker*, coordinator*/coord*, router*)")
    tp.add_argument("--days", type=int, default=825, help="validity of the machine certificates [days]")
    tp.add_argument("--force", action="store_true", help="replace certificates of these names that exist")
    tp.set_defaults(run=cmd_certs, json=False)
