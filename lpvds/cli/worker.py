"""``lpvds worker``: a subsystem worker process serving coordinators over Zenoh."""

from __future__ import annotations

from pathlib import Path


from lpvds.errors import LPVDSError
from lpvds.cli.common import (EXIT_OK, add_tls_flags, zenoh_conf, zenoh_errors)


@zenoh_errors
def cmd_worker(args) -> int:
    """``lpvds worker``: serve subsystem solves to coordinators over Zenoh until stopped."""
    from lpvds.subsystem_worker.worker import serve
    conf = zenoh_conf(args.mode, args.listen or [], args.connect or [], args.config, role="worker", args=args)
    worker_id = args.id or (args.tls_name if args.tls else None)   # with TLS: the identity the ACL knows
    if args.tls and args.tls_name and args.id and args.id != args.tls_name and not args.id.startswith(args.tls_name + "."):
        raise LPVDSError(f"--id {args.id}: with --tls a worker's id is its certificate name, {args.tls_name}, or "
                         f"{args.tls_name}.SUFFIX for several on one machine (the router lets it answer only there)")
    serve(conf, worker_id=worker_id, log=(lambda *a, **k: None) if args.quiet else print, threads=args.threads)
    return EXIT_OK


def register(sub) -> None:
    """Add ``worker`` and its flags to the subparsers ``sub``."""
    wp = sub.add_parser("worker", help="a subsystem worker: solves subsystems for coordinators over Zenoh")
    wp.add_argument("--connect", action="append", help="Zenoh endpoint to connect to (repeatable)")
    wp.add_argument("--listen", action="append", help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7448")
    wp.add_argument("--mode", default="peer", choices=["peer", "client"])
    wp.add_argument("--config", type=Path, help="a Zenoh JSON5 configuration (see deploy/); overrides the flags above")
    add_tls_flags(wp)
    wp.add_argument("--id", help="worker id (default: the --tls-name, else host-pid; with --tls: NAME or NAME.SUFFIX)")
    wp.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1: run one worker per core)")
    wp.add_argument("--quiet", action="store_true")
    wp.set_defaults(run=cmd_worker, json=False)
