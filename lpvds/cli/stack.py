"""``lpvds stack``: several arms' demonstrations side by side as one data set."""

from __future__ import annotations

from pathlib import Path


from lpvds.atomic import atomic_file
from lpvds.errors import LPVDSError
from lpvds.cli.common import numpy as np
from lpvds.cli.common import (EXIT_OK, say)


def cmd_stack(args) -> int:
    """Several arms' demonstrations side by side as one (7·arms)-D data set (``lpvds.stacking``)."""
    from lpvds.data import load_demos
    from lpvds.stacking import stack_arms
    if args.arms < 1 or (args.sessions is not None and args.sessions < 1) or args.offset < 0:
        raise LPVDSError("--arms and --sessions must be ≥ 1 and --offset ≥ 0")
    if not Path(args.out).parent.is_dir():
        raise LPVDSError(f"--out {args.out}: folder {Path(args.out).parent} does not exist")
    tasks = [load_demos(p) for p in args.tasks]
    try:
        d = stack_arms(tasks, args.arms, offset_s=args.offset, n_demos=args.sessions, coupling=args.coupling,
                       seed=args.seed)
    except ValueError as e:
        raise LPVDSError(str(e)) from None
    out = Path(args.out)
    with atomic_file(out) as fh:
        np.savez(fh, q=np.stack(d.x), dq=np.stack(d.x_dot), t=np.stack(d.t), q_target=d.target,
                 names=np.array(d.names))
    say(args, f"{d.n_demos} sessions of {args.arms} arms (n = {len(d.target)}), delays up to {args.offset} s, "
               f"written to {out}")
    return EXIT_OK


def register(sub) -> None:
    """Add ``stack`` and its flags to the subparsers ``sub``."""
    kp = sub.add_parser("stack", help="several arms side by side: one (7·arms)-D data set from task demos")
    kp.add_argument("tasks", type=Path, nargs="+", help="demonstrations of each task (arm a does task a mod T)")
    kp.add_argument("--arms", type=int, required=True)
    kp.add_argument("--offset", type=float, default=2.0, metavar="S", help="each arm starts up to S s late")
    kp.add_argument("--sessions", type=int, help="number of demos of the stacked set (default: as many as a task has)")
    kp.add_argument("--coupling", type=float, default=0.0, metavar="C",
                    help="weak chain coupling: arm a follows C × arm a−1's distance to its target")
    kp.add_argument("--seed", type=int, default=0)
    kp.add_argument("--out", type=Path, required=True, help="stacked demonstrations (.npz)")
    kp.add_argument("--quiet", action="store_true")
    kp.set_defaults(run=cmd_stack, json=False)
