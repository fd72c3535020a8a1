"""``lpvds runtime``: the long-running process that drives the simulated robot with published models."""

from __future__ import annotations

import sys
from pathlib import Path


from lpvds import extras
from lpvds.defaults import CHECK_SAMPLES
from lpvds.errors import LPVDSError
from lpvds.procs import on_stop
from lpvds.cli.common import numpy as np
from lpvds.cli.common import (EXIT_OK, add_tls_flags, to_json,
                              zenoh_conf, zenoh_errors)
from lpvds.cli.viewer import rerun_target


def parse_start(text: str | None):
    """--start: None, a demo index (int), or joint values q (n,) [rad] from "v1,v2,..."."""
    if text is None:
        return None
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise LPVDSError(f"--start takes a demo index K or comma-separated joint values [rad], not {text!r}") from None


@zenoh_errors
def cmd_runtime(args) -> int:
    """The runtime process (runtime.live): waits for certified models, drives the simulated robot
    (--robot: the Panda by default)."""
    import signal
    import threading
    want_rerun = args.rerun or args.rrd is not None or args.serve or args.rerun_url
    extras.require("runtime", "runtime", ("pinocchio",) + (("rerun",) if want_rerun else ()))
    from lpvds.transport.zenoh_config import open_session
    from lpvds.runtime import live
    if args.rerun and not (args.rrd or args.serve or args.rerun_url):
        raise LPVDSError("--rerun needs --rrd FILE, --serve or --connect-viewer URL")
    if args.seconds is not None and not args.seconds > 0:
        raise LPVDSError(f"--seconds {args.seconds}: must be > 0")
    if args.samples < 1:
        raise LPVDSError(f"--samples {args.samples}: at least 1")
    if args.trust is not None:
        extras.require("runtime --trust", "certs", ("cryptography",))
        if not args.trust.is_file():
            raise LPVDSError(f"--trust {args.trust}: no such file (the CA certificate, DIR/ca.pem from lpvds certs)")
    start = parse_start(args.start)
    if args.record_corrections is not None and args.record_corrections.exists() and not args.record_corrections.is_dir():
        raise LPVDSError(f"--record-corrections {args.record_corrections}: exists and is not a folder")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    sys.setswitchinterval(5e-4)   # the loop thread waits at most 0.5 ms for the others (default 5 ms)
    conf = zenoh_conf(args.mode, args.listen or [], args.connect or [], args.config, args=args)
    robot = live.runtime_robot(args.robot, args.joints)   # before any session or file: bad names exit 2
    say = live.printer(sys.stderr if args.json else None)
    if args.quiet:
        say = lambda line: None  # noqa: E731
    rec = viewer = None
    if want_rerun:
        from lpvds.runtime import viz
        rec, viewer = rerun_target(args, Path("runtime.rrd"), kind=viz.recording_blueprint(robot, runtime=True))
        on_stop.remove(rec._lpvds_abandon)   # this command ends on its own stop event and keeps the recording
        if viewer is not None:
            print(f"rerun web viewer: {viewer.web_url}   (live; stops with the runtime)",
                  file=sys.stderr if args.json else sys.stdout, flush=True)
    summary = None
    try:
        session = open_session(conf, say=say, stop=stop)
        if session is not None:
            with session:
                summary = live.run(session, args.name, robot, stop, start=start, seconds=args.seconds,
                                   pace=not args.as_fast_as_possible, rec=rec, meshes=args.meshes, say=say,
                                   n_samples=args.samples, allow_uncertified=args.allow_uncertified,
                                   trust=args.trust, corrections=args.record_corrections)
    finally:
        if rec is not None:
            from lpvds.runtime import viz
            path = viz.close_recording(rec)
            if path is not None:
                say(f"rerun recording written to {path}  (open it with: rerun --bind 127.0.0.1 {path})")
        if viewer is not None:
            viewer.stop()
    if summary is None:
        say("stopped before any model came")
    else:
        say(f"stopped after {summary['sim_seconds']:.2f} s simulated ({summary['steps']} steps): "
            f"{summary['deadline_misses']} deadline misses" + ("" if not args.as_fast_as_possible else " (not paced)")
            + f", step p50 {summary['step_p50_us']:.0f} µs, p99 {summary['step_p99_us']:.0f} µs; "
            f"models accepted {summary['accepted']}, refused {summary['refused']}")
    if args.json:
        print(to_json({"name": args.name, "paced": not args.as_fast_as_possible, **(summary or {"steps": 0})}))
    return EXIT_OK


def register(sub) -> None:
    """Add ``runtime`` and its flags to the subparsers ``sub``."""
    up = sub.add_parser("runtime", help="a long-running process: the simulated robot (the Panda, or --robot) at "
                                        "1 kHz, driven by the certified models `lpvds learn --publish NAME` sends "
                                        "over Zenoh")
    up.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help="Zenoh endpoint to connect to, e.g. a router's tcp/127.0.0.1:7447 (repeatable)")
    up.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on (repeatable)")
    up.add_argument("--mode", default="peer", choices=["peer", "client"])
    up.add_argument("--config", type=Path, help="a Zenoh JSON5 configuration (see deploy/); overrides the flags above")
    add_tls_flags(up)
    up.add_argument("--model", dest="name", default="default", metavar="NAME",
                    help="follow the models published under NAME (lpvds/model/NAME); targets, pushes and status "
                         "on lpvds/runtime/NAME/{target,push,status}")
    up.add_argument("--start", metavar="K|Q",
                    help="the start, at rest: K, the first model's K-th demo start (default 0), or one value per "
                         "joint [rad], comma-separated")
    up.add_argument("--robot", metavar="panda|baxter|g1|talos|URDF",
                    help="the simulated robot (default: the Panda): a robot of example-robot-data or a URDF file, "
                         "fixed base (the humanoids' pelvis), its joint limits, gains K = M̄ ω², D = 2 M̄ ω "
                         "(ω 30 rad/s, M̄ the lightest joint inertia over its postures; the Panda: libfranka's)")
    up.add_argument("--joints", metavar="NAME,NAME,...",
                    help="the joints the models drive, in the URDF's order (default: the robot's own set: Baxter's "
                         "14 arm joints, G1's 29, ...); every other joint is locked")
    up.add_argument("--seconds", type=float, metavar="S", help="stop after S s of simulated time (default: run "
                                                               "until SIGINT or SIGTERM)")
    up.add_argument("--as-fast-as-possible", action="store_true",
                    help="do not pace the 1 kHz loop to wall-clock time (no deadlines)")
    up.add_argument("--samples", type=int, default=CHECK_SAMPLES,
                    help="states sampled by the certificate check of each received model")
    up.add_argument("--trust", type=Path, metavar="CA.pem",
                    help="take only models signed by a coordinator this CA issued (lpvds learn --tls DIR --tls-name "
                         "COORDINATOR --publish NAME signs them); any other is refused and the current one keeps driving")
    up.add_argument("--allow-uncertified", action="store_true",
                    help="accept a received model whose certificate fails the check, with a warning "
                         "(without it such a model is refused and logged)")
    up.add_argument("--rerun", action="store_true", help="stream to Rerun while it runs (--rrd, --serve or "
                                                         "--connect-viewer; --rrd alone implies it)")
    rout = up.add_mutually_exclusive_group()
    rout.add_argument("--rrd", type=Path, metavar="FILE",
                      help="record to FILE (streamed while it runs; complete, under its name, on exit)")
    rout.add_argument("--serve", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL")
    rout.add_argument("--connect-viewer", dest="rerun_url", metavar="URL",
                      help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    up.add_argument("--meshes", default="light", choices=["light", "visual"],
                    help="the Panda's meshes in the recording (any other robot: its visual meshes)")
    up.add_argument("--record-corrections", type=Path, metavar="DIR",
                    help="record every push as a demonstration in DIR (one CSV each: the pushed path, then the "
                         "way home to the target; recording.json gives each one's context); "
                         "lpvds learn DIR --update MODEL --publish NAME teaches them to the model")
    up.add_argument("--json", action="store_true", help="on exit, print a JSON summary on stdout")
    up.add_argument("--quiet", action="store_true")
    up.set_defaults(run=cmd_runtime)
