"""``lpvds router``: a Zenoh router (a Python session in router mode)."""

from __future__ import annotations

from pathlib import Path


from lpvds.cli.common import (EXIT_OK, add_tls_flags, zenoh_conf, zenoh_errors)


@zenoh_errors
def cmd_router(args) -> int:
    """``lpvds router``: a Zenoh router in this process until SIGTERM or SIGINT; the exit code."""
    import signal
    import threading
    from lpvds.coordinator.router import run_router
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    if not args.listen:
        args.listen = ["tcp/127.0.0.1:7447"]
    conf = zenoh_conf("router", args.listen, args.connect or [], args.config, role="router", args=args)

    def ready(listening):
        print(f"lpvds router: listening on {', '.join(listening) or 'no endpoint'}"
              + (f" (TLS: {args.tls}/{args.tls_name}.pem, mutual authentication)" if args.tls else "")
              + (f" (access control: {args.acl})" if args.acl else ""), flush=True)
    run_router(conf, stop, ready=ready)
    return EXIT_OK


def register(sub) -> None:
    """Add ``router`` and its flags to the subparsers ``sub``."""
    rp = sub.add_parser("router", help="a Zenoh router (a Python session in router mode)")
    rp.add_argument("--listen", action="append", default=None, help="endpoint (default tcp/127.0.0.1:7447)")
    rp.add_argument("--connect", action="append", help="other routers to connect to")
    rp.add_argument("--config", type=Path, help="a Zenoh JSON5 configuration (see deploy/)")
    add_tls_flags(rp)
    rp.add_argument("--acl", type=Path, metavar="FILE",
                    help="access control by certificate name: DIR/acl.json5 written by `lpvds certs`, "
                         "or deploy/router-acl.json5 (its access_control section)")
    rp.set_defaults(run=cmd_router, json=False)
