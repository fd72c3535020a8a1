"""``lpvds grasp``: joint demos of two hands holding one object, in the grasp's coordinates (lpvds.chain)."""

from __future__ import annotations

from pathlib import Path


from lpvds import extras
from lpvds.cli.common import numpy as np
from lpvds.cli.common import EXIT_OK, say, stoppable, to_json
from lpvds.errors import DataError, LPVDSError


@stoppable
def cmd_grasp(args) -> int:
    """Read joint demos (.npz), check that the hands hold one object along them, write them in the grasp's
    coordinates (atomically) and say which joints stayed free."""
    extras.require("grasp", "runtime", ("pinocchio",))
    from lpvds.atomic import atomic_file
    from lpvds.data import load_demos
    from lpvds.runtime.chain import grasp_fields, grasp_limbs
    from lpvds.runtime.robot import load_robot
    if Path(args.data).suffix.lower() != ".npz":
        raise LPVDSError(f"{args.data}: lpvds grasp reads joint demos in an .npz (q, t, q_target, names, robot)")
    if args.out.suffix.lower() != ".npz" or not args.out.parent.is_dir():
        raise LPVDSError(f"--out {args.out}: an .npz in a folder that exists")
    demos = load_demos(args.data)
    if demos.chain is not None:
        raise DataError(f"{args.data}: already in the grasp's coordinates (its chain_* fields)")
    name = args.robot or demos.robot
    if not name:
        raise DataError(f"{args.data}: field 'robot': the data name no robot; give --robot baxter|URDF")
    robot = load_robot(name)
    if tuple(demos.names) != tuple(robot.joint_names):
        raise DataError(f"{args.data}: field 'names': the {robot.name}'s joints {', '.join(robot.joint_names)} in its "
                        f"order, got {', '.join(demos.names)}")
    if len({len(x) for x in demos.x}) != 1:
        raise DataError(f"{args.data}: field 'q': demos of one length (D, T, n)")
    limbs = grasp_limbs(robot, args.leader)
    if limbs is None:
        raise LPVDSError(f"{robot.name} has no two arms (limbs: {', '.join(robot.limbs)})")
    leader, follower = limbs
    Q, dQ = np.array(demos.x), np.array(demos.x_dot)
    fields = grasp_fields(robot, Q, dQ, np.asarray(demos.target, float), (leader, follower), str(args.data))
    fields["t"], fields["robot"] = np.array(demos.t), np.array(robot.name)
    with atomic_file(args.out) as fh:
        np.savez_compressed(fh, **fields)
    state = [str(j) for j in fields["names"]]
    say(args, f"{len(Q)} demos of {robot.name}'s {leader} and {follower} holding one object: {len(state)} coordinates, "
               f"the joints the grasp leaves free ({', '.join(state)}); the {follower}'s "
               f"{', '.join(map(str, fields['chain_follower']))} follow the grasp. Written to {args.out}",
         f"learn them with: lpvds learn {args.out} --out MODEL.npz")
    if args.json:
        print(to_json({"robot": robot.name, "leader": leader, "follower": follower, "names": state,
                       "follows": [str(j) for j in fields["chain_follower"]], "n": len(state), "demos": len(Q),
                       "out": str(args.out)}))
    return EXIT_OK


def register(sub) -> None:
    """Add ``grasp`` and its flags to the subparsers ``sub``."""
    gp = sub.add_parser("grasp", help="joint demos of two hands holding one object, written in the grasp's "
                                      "coordinates (the joints it leaves free), so that the learned DS keeps the grip")
    gp.add_argument("data", help="joint demos (.npz: q (D, T, n), t, q_target, names, robot)")
    gp.add_argument("--out", type=Path, required=True, help="the demos in the grasp's coordinates (.npz)")
    gp.add_argument("--robot", default=None, help="the robot (default: the data's robot field): baxter or a URDF")
    gp.add_argument("--leader", default=None, help="the hand the other follows (a limb: 'right arm' by default)")
    gp.add_argument("--json", action="store_true")
    gp.add_argument("--quiet", action="store_true")
    gp.set_defaults(run=cmd_grasp)
