"""``lpvds simulate``: the batch run of a simulated robot following a model (Rerun output)."""

from __future__ import annotations

import sys
from pathlib import Path


from lpvds import extras
from lpvds.errors import LPVDSError
from lpvds.cli.common import numpy as np
from lpvds.cli.common import (EXIT_NOT_CERTIFIED, EXIT_OK, model_demos, say, stoppable, to_json)
from lpvds.cli.viewer import abandon_rerun, finish_rerun, rerun_target
from lpvds.cli.check import add_trust_flag, certified_or_refuse, signed_or_refuse


def check_limits(robot, q: np.ndarray, what: str, dt: float | None = None) -> None:
    """Refuse (LPVDSError, exit 2) when a state of q (T, n) leaves the robot's joint limits,
    naming the first one: the joint, its value, the limits and (with dt [s]) when."""
    bad = (q < robot.q_min - 1e-9) | (q > robot.q_max + 1e-9)
    if not bad.any():
        return
    k, j = (int(v) for v in np.argwhere(bad)[0])
    when = f" at t = {k * dt:.2f} s" if dt is not None else ""
    whose = "the Panda's" if robot.name in ("", "panda") else f"the {robot.name}'s"
    raise LPVDSError(f"{what} leaves {whose} joint limits{when}: {robot.joint_names[j]} = {q[k, j]:.4g} rad, "
                     f"limits [{robot.q_min[j]:.4g}, {robot.q_max[j]:.4g}] rad ({int(bad.any(axis=1).sum())} of "
                     f"{len(q)} states outside); not simulated")


def drift_figures(robot, result, limb_figures: dict) -> dict:
    """The relative-pose drifts in the units they are judged in, for robots with two arms (the hands)
    and with two legs (the feet): the largest change from the start along the executed run
    (``limb_figures``' relative_drift_m / _rad, every 10 ms: relative_drift_mm, relative_drift_deg) and
    along the DS rollout the run tracks, before any controller (every 10 ms sample of the plan:
    plan_relative_drift_mm, plan_relative_drift_deg); feet_drift_* and plan_feet_drift_* likewise.
    Also tracking_max_rad: the largest ‖q − q_plan‖ over the run."""
    from lpvds.runtime.limbs import _two_arms, _two_legs, relative_drift
    out = {}
    if len(result.plan):
        ref = np.array([np.interp(result.t, result.plan_t, result.plan[:, k]) for k in range(result.q.shape[1])]).T
        out["tracking_max_rad"] = float(np.linalg.norm(ref - result.q, axis=1).max())
    for key, pair, wanted in (("relative", None, _two_arms(robot)), ("feet", ("left leg", "right leg"), _two_legs(robot))):
        executed = "relative_drift" if key == "relative" else "feet_drift"
        if not wanted or f"{executed}_m" not in limb_figures:
            continue
        out[f"{executed}_mm"] = limb_figures[f"{executed}_m"] * 1e3
        out[f"{executed}_deg"] = float(np.degrees(limb_figures[f"{executed}_rad"]))
        if len(result.plan):
            dp, ang = relative_drift(robot, result.plan, pair=pair)
            out[f"plan_{executed}_mm"], out[f"plan_{executed}_deg"] = float(dp.max() * 1e3), float(np.degrees(ang.max()))
    return out


def simulated_robot(args, model):
    """simulate's robot: --robot, else the one the model's data declared, else the Panda for a 7-D model."""
    from lpvds.runtime.robot import robot_for
    name = getattr(args, "robot", None) or model.provenance.get("robot") or ("panda" if model.n == 7 else None)
    if name is None:
        raise LPVDSError(f"{args.model} is a {model.n}-D model; the simulated Panda has 7 joints (the model's data "
                         f"name no robot: give --robot baxter|g1|talos|URDF for another robot)")
    return robot_for(name, model.n, tuple(model.names), what=str(args.model))


#: [mm] a two-arm model's DS rollout that drifts the hands' relative pose more than this gets a hint
GRIP_HINT_MM = 10.0


def closed_chain(args, model):
    """The ``runtime.chain.ClosedChain`` of a model learned in a grasp's coordinates (its provenance's
    chain), else None; LPVDSError when --robot names another robot."""
    spec = (model.provenance or {}).get("chain")
    if spec is None:
        return None
    from lpvds.chain import ChainSpec
    from lpvds.runtime.chain import ClosedChain
    spec = ChainSpec.from_dict(spec, str(args.model))
    spec.validate(str(args.model), tuple(model.names), np.asarray(model.target))
    if getattr(args, "robot", None) not in (None, spec.robot):
        raise LPVDSError(f"{args.model} is learned in the grasp's coordinates of {spec.robot}'s hands, not of "
                         f"--robot {args.robot}")
    return ClosedChain(spec)


def chain_demos(chain, demos):
    """The demos (in the chain's state) on all the chain's joints (for the views): the data's own q_joints,
    else by the grasp's inverse kinematics."""
    from dataclasses import replace
    xs = list(demos.joints) if demos.joints else [chain.joints_along(x) for x in demos.x]
    return replace(demos, x=tuple(xs), x_dot=tuple(np.gradient(x, t, axis=0) for x, t in zip(xs, demos.t)),
                   target=chain.q_target, names=chain.spec.joints, chain=None)


@stoppable
def cmd_simulate(args) -> int:
    """``lpvds simulate MODEL``: drive the simulated robot with a certified model (1 kHz), write the
    Rerun recording; the exit code (3: an uncertified model refused)."""
    extras.require("simulate", "runtime", ("pinocchio", "rerun"))
    from lpvds.model import Model
    from lpvds.runtime import viz
    from lpvds.runtime.simulation import Push, simulate, speed_cap

    _, refusal = signed_or_refuse(args, "simulate")
    if refusal:
        print(refusal, file=sys.stderr)
        return EXIT_NOT_CERTIFIED
    model = Model.load(args.model)
    chain = closed_chain(args, model)
    robot = chain.robot if chain is not None else simulated_robot(args, model)
    certified, refusal = certified_or_refuse(args, model, "simulate")
    if refusal:   # never an uncertified model by accident
        print(refusal, file=sys.stderr)
        return EXIT_NOT_CERTIFIED
    demos = None
    if args.data:
        try:
            demos = model_demos(model, args.data)
        except LPVDSError as e:
            raise LPVDSError(f"--data {e}") from None
        if not 0 <= args.start < demos.n_demos:
            raise LPVDSError(f"--start {args.start}: {args.data} has demos 0..{demos.n_demos - 1}")
        q0 = demos.x[args.start][0]
    elif model.provenance.get("starts"):
        q0 = np.array(model.provenance["starts"][min(args.start, len(model.provenance["starts"]) - 1)])
    else:
        raise LPVDSError("give --data DEMOS: the model file does not record where its demonstrations start")
    f, target = model.f, np.asarray(model.target)
    if chain is not None:   # the grasp's coordinates: every joint, the follower's from the grasp
        q0, target, f = chain.start_joints(q0), chain.q_target, chain.field(model.f, robot.v_max)
        if demos is not None:
            demos = chain_demos(chain, demos)
    check_limits(robot, q0[None], "the start configuration")
    check_limits(robot, target[None], "the model's target (its attractor)")
    from lpvds.runtime.simulation import robot_plan   # the plan simulate() tracks, checked before the run
    plan = robot_plan(f, q0, target, args.seconds, robot.v_max, 0.01)
    check_limits(robot, plan, "the planned path (the DS integrated from the start)", dt=0.01)
    push = None
    if args.push is not None:
        tau = np.zeros(robot.nq)
        tau[[k for k in (1, 3) if k < robot.nq]] = args.push_torque   # joints 2 and 4 (those there are)
        push = Push(args.push, tau, args.push_duration)
    rec, viewer = rerun_target(args, Path(args.model).with_suffix(".sim.rrd"), kind=viz.recording_blueprint(robot))
    if viewer is not None:   # the URL first: the viewer serves before the run is simulated
        print(f"rerun web viewer: {viewer.web_url}   (the run appears as soon as it is simulated)",
              file=sys.stderr if args.json else sys.stdout, flush=True)
        args.viewer_announced = True
    limb_figures = {}
    try:
        result = simulate(robot, f, q0, target, mode=args.mode, seconds=args.seconds, push=push,
                          feedforward=args.feedforward, grad=None if chain is not None else model.dV,
                          peak=None if chain is not None else speed_cap(model))
        if robot.name == "panda":
            viz.log_joint_series(rec, demos, result)
            viz.log_task_space(rec, robot, demos, result, meshes=args.meshes)
        else:   # a multi-limb robot or a URDF: its meshes, one view per limb, every end effector's path
            from lpvds.runtime.limbs import log_simulation
            limb_figures = log_simulation(rec, robot, demos, result)
    except BaseException:
        abandon_rerun(rec, viewer)
        raise
    summary = {**result.summary(), "robot": robot.name, **limb_figures, **drift_figures(robot, result, limb_figures)}
    say(args, f"{args.mode}: {'converged' if result.converged else 'NOT converged'} after {summary['sim_seconds']:.2f} s "
               f"simulated; final error {result.final_error_rad:.2e} rad, tracking RMS {result.tracking_rms_rad:.2e} rad, "
               f"max |τ|/τ_max {result.max_torque_ratio:.2f}, realtime factor {result.realtime_factor:.0f}")
    if "relative_drift_mm" in summary:
        say(args, f"hands' relative pose drift along the run: {summary['relative_drift_mm']:.1f} mm, "
                   f"{summary['relative_drift_deg']:.2f}° (the DS rollout alone, no controller: "
                   f"{summary['plan_relative_drift_mm']:.1f} mm, {summary['plan_relative_drift_deg']:.2f}°)")
        if chain is None and summary["plan_relative_drift_mm"] > GRIP_HINT_MM:   # a joint-space DS off the grasp
            say(args, "if the hands hold one object, learn in the grasp's coordinates, where the DS keeps the grip: "
                      "lpvds grasp DEMOS.npz --out GRASP.npz, then lpvds learn GRASP.npz")
    if args.json:
        print(to_json({**summary, "certified": certified, "mode": args.mode, "rrd": str(args.rrd or Path(args.model).with_suffix(".sim.rrd"))
                     if not (args.serve or args.rerun_url) else None}))
    finish_rerun(args, rec, viewer)
    return EXIT_OK  # a run that did not converge within --seconds is reported ("converged": false), not an error


def register(sub) -> None:
    """Add ``simulate`` and its flags to the subparsers ``sub``."""
    sp = sub.add_parser("simulate", help="drive a simulated Franka Panda with the learned DS (Rerun output)")
    sp.add_argument("model", type=Path)
    sp.add_argument("--data", type=Path, help="demonstrations: start state and the demos shown")
    sp.add_argument("--start", type=int, default=0, help="which demo's first sample to start from")
    sp.add_argument("--mode", default="plan", choices=["plan", "reactive"])
    sp.add_argument("--seconds", type=float, default=20.0, help="time limit [s] of simulated time")
    sp.add_argument("--push", type=float, metavar="T", help="apply a torque impulse at T [s] (joints 2 and 4)")
    sp.add_argument("--push-torque", type=float, default=20.0, help="[N·m]")
    sp.add_argument("--push-duration", type=float, default=0.1, help="[s]")
    out = sp.add_mutually_exclusive_group()
    out.add_argument("--rrd", type=Path, help="write the recording here (default: MODEL.sim.rrd)")
    out.add_argument("--serve", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL")
    out.add_argument("--connect", dest="rerun_url", help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    sp.add_argument("--robot", metavar="panda|baxter|g1|talos|URDF",
                    help="the simulated robot (default: the one the model's data name, else the Panda for 7 joints); "
                         "the model's joints move, the robot's other joints are locked")
    sp.add_argument("--meshes", default="light", choices=["light", "visual"],
                    help="the Panda's meshes in the recording: light (136 KB) or the full visual ones (11 MB); "
                         "any other robot: its visual meshes (Pinocchio's visual model of its URDF)")
    add_trust_flag(sp)
    sp.add_argument("--allow-uncertified", action="store_true",
                    help="run a model whose certificate does not hold (learned with --method lstsq, or failing "
                         "`lpvds check`), with a warning; without it such a model is refused (exit 3)")
    sp.add_argument("--feedforward", default="dynamics", choices=["dynamics", "gravity"],
                    help="plan mode's torque feed-forward beside the joint impedance: the model's inverse dynamics "
                         "of the plan (M q̈_d + C q̇ + g) or gravity and Coriolis alone (C q̇ + g) (default: dynamics)")
    sp.add_argument("--json", action="store_true")
    sp.add_argument("--quiet", action="store_true")
    sp.set_defaults(run=cmd_simulate)
