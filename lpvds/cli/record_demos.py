"""``lpvds record-demos``: realistic raw kinesthetic recordings (CSV) of a task."""

from __future__ import annotations

from pathlib import Path


from lpvds import extras
from lpvds.cli.common import (EXIT_OK, say, stoppable, to_json)


@stoppable
def cmd_record_demos(args) -> int:
    """Raw kinesthetic recordings of a task (runtime.recordings), one CSV per demo, into --out."""
    extras.require("record-demos", "runtime", ("pinocchio",))
    from lpvds.runtime.recordings import write_recording
    meta = write_recording(args.robot, args.task, args.out, n_demos=args.demos, seed=args.seed)
    roles = {}
    for d in meta["demos"]:
        roles.setdefault(d["role"].rstrip("0123456789"), []).append(d["file"])
    say(args, f"{len(meta['demos'])} recordings of {meta['robot']} {meta['task']} (seed {args.seed}, "
               f"{meta['rate_hz']:.0f} Hz ±{meta['jitter']:.0%} clock, noise {meta['noise_rad']:g} rad) written to "
               f"{args.out}/ with recording.json",
         *[f"  {role}: {', '.join(files)}" for role, files in roles.items()],
         f"learn them with: lpvds learn {args.out} --robot {meta['robot']} --out MODEL.npz")
    if args.json:
        print(to_json(meta))
    return EXIT_OK


def register(sub) -> None:
    """Add ``record-demos`` and its flags to the subparsers ``sub``."""
    gp = sub.add_parser("record-demos", help="realistic raw kinesthetic recordings of a task (libfranka-style CSVs "
                                             "with rests, jitter, noise, limit stretches) for lpvds learn FOLDER")
    gp.add_argument("robot", help="ur5, panda or xarm7 (arms of example-robot-data)")
    gp.add_argument("task", help="the robot's task: ur5 wipe, panda stack, xarm7 pour; panda elbow (the redundant elbow ends elsewhere, "
                         "some demos stop short), panda planar (two joints move)")
    gp.add_argument("--out", type=Path, required=True, help="folder to create (must not exist or be empty)")
    gp.add_argument("--demos", type=int, default=9, help="demonstrations (plus two aborted recordings)")
    gp.add_argument("--seed", type=int, default=0)
    gp.add_argument("--json", action="store_true", help="print recording.json's content on stdout")
    gp.add_argument("--quiet", action="store_true")
    gp.set_defaults(run=cmd_record_demos)
