"""``lpvds demos``: coupled demonstrations on a multi-limb robot by whole-body IK."""

from __future__ import annotations

from pathlib import Path


from lpvds import extras
from lpvds.cli.common import numpy as np
from lpvds.cli.common import (EXIT_OK, say, stoppable, to_json)


@stoppable
def cmd_demos(args) -> int:
    """Coupled demonstrations on a multi-limb robot by whole-body IK (runtime.multilimb), written atomically."""
    extras.require("demos", "runtime", ("pinocchio",))
    from lpvds.runtime.multilimb import write_demos
    s = write_demos(args.task, args.robot, args.out, n_demos=args.demos, seed=args.seed, coordinates=args.coordinates)
    check = (f"hands' relative pose constant to {s['relative_drift'][0] * 1e3:.2g} mm, "
             f"{np.degrees(s['relative_drift'][1]):.2g}°" if "relative_drift" in s else
             f"CoM inside the support polygon by ≥ {s['com_margin_m'] * 1e3:.0f} mm")
    grasp = s["coordinates"] == "grasp"
    what = (f"{s['n']} coordinates: the joints the grasp leaves free, {', '.join(s['names'])}; the other left joints "
            f"follow from the grasp" if grasp else f"{s['n']} joints")
    say(args, f"{s['demos']} {s['task']} demos on {s['robot']} ({what}, {s['samples']} samples, "
               f"{min(s['durations_s']):.1f}-{max(s['durations_s']):.1f} s; IK error ≤ {s['ik_error'][0]:.1g} m, "
               f"{s['ik_error'][1]:.1g} rad; {check}) written to {s['out']}",
         f"learn them with: lpvds learn {s['out']} --out MODEL.npz")
    if args.json:
        print(to_json(s))
    return EXIT_OK


def register(sub) -> None:
    """Add ``demos`` and its flags to the subparsers ``sub``."""
    mp = sub.add_parser("demos", help="coupled demonstrations on a multi-limb robot by whole-body IK "
                                      "(carry: Baxter's two arms hold one box; reach: G1 whole-body, feet fixed)")
    mp.add_argument("task", help="carry (--robot baxter) or reach (--robot g1)")
    mp.add_argument("--robot", required=True, help="baxter (carry) or g1 (reach)")
    mp.add_argument("--out", type=Path, required=True, help="joint demonstrations (.npz: q, dq, t, q_target, names, robot, ...)")
    mp.add_argument("--coordinates", choices=("joints", "grasp"), default="joints",
                    help="joints: every joint (default); grasp (carry): the joints the grasp leaves free (the right "
                         "arm's and one left joint), the other left joints following from the grasp, so that a DS "
                         "learned on them keeps the hands' relative pose exactly (simulate and runtime map them back)")
    mp.add_argument("--demos", type=int, default=6)
    mp.add_argument("--seed", type=int, default=0)
    mp.add_argument("--json", action="store_true")
    mp.add_argument("--quiet", action="store_true")
    mp.set_defaults(run=cmd_demos)
