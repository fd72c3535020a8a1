"""``lpvds learn``: demonstrations in, a certified model file out (in process or over Zenoh)."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path


from lpvds import extras
from lpvds.atomic import write_atomic
from lpvds.errors import DataError, LPVDSError, SettingsError
from lpvds import defaults
from lpvds.defaults import PEAK_RELAXED, S_MAX, S_MAX_RAISED
from lpvds.cli.common import numpy as np
from lpvds.cli.common import (EXIT_NOT_CERTIFIED, EXIT_OK, add_tls_flags, exact_line, say, stoppable, ticking, to_json,
                              zenoh_conf)
from lpvds.cli.viewer import finish_rerun, rerun_target


def robot_limits(robot: str | None) -> dict:
    """load_demos keywords for --robot: absent: the robot the recordings declare, else no limits; none: no
    joint limits; panda: the Panda's (no
    Pinocchio needed); a name of runtime.robot.ROBOTS or a URDF file: its limits, read by Pinocchio."""
    if robot is None:
        return {}  # the robot the recordings declare, if any (lpvds.data.DECLARATION), else no limits
    if robot.lower() == "none":
        return {"robot": "none"}
    if robot.lower() == "panda":
        return {"robot": "panda"}
    extras.require(f"learn --robot {robot}", "runtime", ("pinocchio",))
    from lpvds.runtime.robot import load_robot
    r = load_robot(robot)
    return {"q_min": r.q_min, "q_max": r.q_max, "robot": r.name}


def speed_line(sp: dict, fitted: bool) -> str:
    """One line on the speed factor from its summary ``sp`` (s_min, s_max dimensionless; ratios rollout / demo time)."""
    if sp.get("limited_by_fit"):
        return (f"speed factor {'pulled toward' if fitted else 'left at'} σ ≡ 1: the one fitted to the demos' "
                f"timing ({sp['ratio_before']:.2f} × → {sp['ratio_after']:.2f} ×) made the velocity error "
                f"more than 3 × that of f (or + 0.2)")
    worst = f"rollouts from the demo starts take at most {sp['ratio_after']:.2f} × their demo's time to converge"
    if not fitted:
        return f"speed factor: none needed (σ ≡ 1): {worst}"
    gate = {"rate": f", gated on f's decay rate ({sp.get('gate_components')} splines)",
            "state": f", gated on the state ({sp.get('gate_components')} components)"}.get(sp.get("gate"), "")
    relaxed = ""
    if sp.get("bound", S_MAX) > S_MAX or sp.get("peak_ratio", 1.0) > 1.0:
        peak = f", rollouts up to {sp['peak_ratio']:g} × the demonstrated peak speed" if sp.get("peak_ratio", 1.0) > 1.0 else ""
        relaxed = (f"; under relaxed bounds, σ ≤ {sp['bound']:g}{peak} (σ ≤ {S_MAX:g} missed the timing, or "
                   f"changed f far more than f's own error)")
    return (f"speed factor σ in [{sp['s_min']:.2f}, {sp['s_max']:.2f}]{gate}: {worst} "
            f"(without σ: {sp['ratio_before']:.2f} ×){relaxed}")


def rollout_limits(demos, kw: dict):
    """(q_min, q_max, whose) the demo-start rollouts are checked against, each limit (n,) [rad]: the limits
    loading used (--robot, a recording's declaration), the Panda's for data that are a Panda's, else those of
    the robot the data declare (its URDF, when Pinocchio is installed: the joints the data name); None when
    no limits are known or --robot none."""
    if kw.get("robot") == "none":
        return None
    if kw.get("q_min") is None and kw.get("robot") is None:   # CSV recordings: the limits they declare
        from lpvds.data import declared_robot
        source = Path(demos.source)
        declared = declared_robot(source) if source.is_dir() or source.suffix.lower() == ".csv" else None
        if declared is not None and declared["q_min"].shape == (demos.n,):
            kw = declared
    if kw.get("q_min") is not None:
        return np.asarray(kw["q_min"], float), np.asarray(kw["q_max"], float), f"the {kw.get('robot') or 'given'}'s"
    robot = kw.get("robot") or (demos.chain.robot if demos.chain is not None else demos.robot)
    if not robot:
        return None
    if robot == "panda":
        from lpvds.limits import PANDA_Q_MAX, PANDA_Q_MIN
        return (PANDA_Q_MIN, PANDA_Q_MAX, "the Panda's") if demos.n == 7 else None
    if not extras.installed("pinocchio"):
        return None
    from lpvds.runtime.robot import robot_for
    try:
        r = robot_for(robot, demos.n, tuple(demos.names), what=str(demos.source))
    except (LPVDSError, ValueError, OSError):
        return None
    return r.q_min, r.q_max, f"the {r.name}'s"


def on_every_joint(runs, demos):
    """A closed chain's rollouts (in the grasp's coordinates) on every joint of the chain, as simulate drives
    them: (runs on all N joints, or None where the grasp's inverse kinematics fails along one, with why;
    (q_min, q_max, whose) of the N joints; their names). None for other data or without Pinocchio."""
    if demos.chain is None or not extras.installed("pinocchio"):
        return None
    from lpvds.rollout import Rollout
    from lpvds.runtime.chain import ClosedChain
    try:
        chain = ClosedChain(demos.chain)
    except (LPVDSError, ValueError, OSError):
        return None
    out = []
    for run in runs:
        try:
            out.append((Rollout(run.t, chain.joints_along(run.q)), None))
        except LPVDSError as e:
            out.append((None, str(e)))
    r = chain.robot
    return out, (r.q_min, r.q_max, f"the {r.name}'s"), tuple(demos.chain.joints)


def rollout_check(model, demos, kw: dict) -> tuple[dict, list[str], list[str]]:
    """The model's rollouts from the demo starts against the demos' own range and the joint limits
    (``rollout_limits``; a closed chain's on every joint, the follower's from the grasp's inverse kinematics):
    (JSON figures, summary lines, warnings). A start whose rollout leaves the limits, or passes where the
    grasp's inverse kinematics fails, is one ``lpvds simulate`` and the runtime refuse."""
    from lpvds.evaluation import Excursion, demo_range, demo_rollouts, excursions, time_and_speed
    runs = demo_rollouts(model, demos)
    to_target, peaks = time_and_speed(runs, demos, model.target)
    past_demos = excursions(runs, *demo_range(demos))
    limits = rollout_limits(demos, kw)
    names = demos.names
    chained = on_every_joint(runs, demos) if limits is not None else None
    failed = {}
    if chained is not None:   # every joint of the chain: the follower's too
        joint_runs, limits, names_all = chained
        failed = {d: why for d, (_, why) in enumerate(joint_runs) if why is not None}
        past_limits = [Excursion(float("inf"), 0, float("nan")) if why is not None else
                       excursions([run], limits[0], limits[1])[0] for run, why in joint_runs]
    else:
        past_limits = excursions(runs, limits[0], limits[1]) if limits is not None else None
    worst = int(np.argmax([e.by for e in past_demos]))
    e = past_demos[worst]
    lines = [f"rollouts from the {len(runs)} demo starts: "
             + ("within the demonstrated range of every coordinate" if e.by <= 0 else
                f"at most {e.by:.3g} past the demonstrated range ({names[e.coordinate]}, demo {worst}'s start, "
                f"t = {e.t:.2f} s)"),
             f"  within 1e-3 of the attractor after at most {max(to_target):.2f} × their demo's duration; peak speed "
             f"at most {max(peaks):.2f} × the demonstrated peak"]
    warnings = []
    if past_limits is not None:
        out = [d for d, x in enumerate(past_limits) if x.by > 0]
        joint_names = names_all if chained is not None else names
        for d in out:
            x = past_limits[d]
            warnings.append(f"WARNING: the rollout from demo {d}'s start fails the grasp: {failed[d]} (lpvds simulate "
                            f"and the runtime refuse that start)" if d in failed else
                            f"WARNING: the rollout from demo {d}'s start leaves {limits[2]} joint limits: "
                            f"{joint_names[x.coordinate]} by {x.by:.3g} rad at t = {x.t:.2f} s (lpvds simulate and "
                            f"the runtime refuse that start)")
        if not out:
            closest = min(x.by for x in past_limits)
            lines.append(f"  every one stays within {limits[2]} joint limits (by {-closest:.3g} rad at the closest)")
    figures = {"starts": len(runs), "beyond_demos": [x.by for x in past_demos],
               "time_to_target_ratio": [float(r) if np.isfinite(r) else None for r in to_target],
               "peak_speed_ratio": list(map(float, peaks)),
               "beyond_limits": None if past_limits is None else [x.by if np.isfinite(x.by) else None
                                                                  for x in past_limits],
               "grasp_fails": sorted(failed),
               "limits": None if limits is None else limits[2],
               "leave_limits": [] if past_limits is None else [d for d, x in enumerate(past_limits)
                                                               if x.by > 0 and d not in failed]}
    return figures, lines, warnings


def replication(learner) -> tuple[int, list]:
    """(R, the disagreements) of the job's backend (1, [] when it was not replicated)."""
    backend = getattr(learner, "backend", None)
    return getattr(backend, "replicas", 1), list(getattr(backend, "disagreements", []))


def audit_record(learner) -> dict | None:
    """{"subsystems": audited, "compared": n, "failed": [...]} of an audited job, else None."""
    backend = getattr(learner, "backend", None)
    if type(backend).__name__ != "AuditedSubsystems":
        return None
    return {"subsystems": list(backend.audited), "compared": backend.audits, "failed": list(backend.failed)}


def replication_line(learner) -> list[str]:
    """'replicated: ...' for a replicated job (nothing otherwise)."""
    backend = getattr(learner, "backend", None)
    R, dis = replication(learner)
    audit = audit_record(learner)
    lines = [] if audit is None else [
        f"audited: subsystem{'s' if len(audit['subsystems']) > 1 else ''} {', '.join(map(str, audit['subsystems']))} "
        f"re-solved here, {audit['compared']} answers compared, {len(audit['failed'])} not reproduced"
        + "".join(f"; worker {f['worker']} on subsystem {f['subsystem']} ({f['why']}): excluded" for f in audit["failed"][:5])]
    if R < 2:
        return lines
    return lines + [f"replicated: every subsystem solved by {R} workers of distinct identities; {backend.compared} answers "
            f"compared, {len(dis)} disagreement{'' if len(dis) == 1 else 's'}"
            + "".join(f"; subsystem {d['subsystem']} round {d['round']}: {' vs '.join(d['workers'])} ({d['why']}), "
                      f"kept {d['kept']}'s" for d in dis[:5])]


def demos_line(demos) -> str:
    """'demos: kept 9 of 11 (3 joined to the attractor by a tail); dropped demo 4: why; ...' (the JSON's
    demos_kept: the labels of the demos learned from; demos_dropped: each recording left out, with why)."""
    kept = len(demos.kept) or demos.n_demos
    tails = f" ({len(demos.tails)} joined to the attractor by a tail)" if demos.tails else ""
    dropped = "".join(f"; dropped demo {k}: {why}" for k, why in demos.dropped.items())
    return f"demos: kept {kept} of {kept + len(demos.dropped)}{tails}{dropped}"


def uncertified_line(args) -> str:
    """The warning printed when an uncertified model is written (--allow-uncertified)."""
    lstsq = " (--method lstsq has no stability constraint)" if args.method == "lstsq" else ""
    return (f"{args.out} is NOT CERTIFIED{lstsq}: written because you asked for it, but nothing proves that "
            f"its motions converge; `lpvds simulate` refuses it (exit 3) unless given --allow-uncertified")


def check_replicas(args) -> None:
    """--replicas R: an integer ≥ 1, and R ≥ 2 only where workers solve (LPVDSError, exit 2, before any work)."""
    remote = args.connect or args.zenoh_config or getattr(args, "listen", None)
    if args.audit != 0 and not (0 < args.audit <= 1):
        raise LPVDSError(f"--audit {args.audit}: a fraction in (0, 1] of the subsystems (0: none)")
    if args.audit and (args.method != "compositional" or not (remote or args.workers > 0)):
        raise LPVDSError(f"--audit {args.audit}: audits are of subsystem workers (--method compositional with "
                         f"--workers N or --connect ENDPOINT)")
    if args.replicas is None:
        return
    if args.replicas < 1:
        raise LPVDSError(f"--replicas {args.replicas}: at least 1 (1: every subsystem on one worker)")
    remote = args.connect or args.zenoh_config or getattr(args, "listen", None)
    if args.replicas > 1 and (args.method != "compositional" or not (remote or args.workers > 0)):
        raise LPVDSError(f"--replicas {args.replicas}: replication is of subsystem workers (--method compositional "
                         f"with --workers N or --connect ENDPOINT)")
    if args.replicas > 1 and not remote and args.workers < args.replicas:
        raise LPVDSError(f"--replicas {args.replicas} with --workers {args.workers}: at least {args.replicas} "
                         f"workers are needed")


def make_signer(args):
    """The coordinator's Signer of ``--tls DIR --tls-name NAME`` (None without them); LPVDSError (exit 2,
    before any work) when the files are missing or are not a coordinator's. Local workers talk over
    loopback without TLS: there the flags only sign the model."""
    if not getattr(args, "tls", None):
        return None
    from lpvds.transport.tls import TlsFiles
    from lpvds.signing import Signer
    extras.require("learn --tls", "certs", ("cryptography",))
    if not args.tls_name:
        if args.connect or args.zenoh_config or getattr(args, "listen", None):
            return None   # a connection without an own certificate (the router decides); nothing signed
        raise LPVDSError("--tls DIR without --tls-name NAME: name the coordinator's certificate, which signs the model")
    files = TlsFiles(Path(args.tls), args.tls_name).check()
    return Signer(files.cert, files.key)


def load_parent(args, learner):
    """The model ``--update MODEL`` names (None without it), the learner set to learn as it was learned;
    LPVDSError (exit 2, before any work) for a flag an update cannot honour or a file that is no model."""
    if getattr(args, "update", None) is None:
        if args.drop:
            raise LPVDSError("--drop K,... leaves out demos of the model --update MODEL names: give --update")
        return None
    from lpvds.learner import LPVDS
    from lpvds.model import Model
    if args.layout is not None:
        raise LPVDSError(f"--layout {args.layout} with --update: an update keeps the model's layout "
                         f"(learn again without --update for another)")
    if args.save_layout is not None:
        raise LPVDSError("--save-layout with --update: the update keeps the model's layout")
    if args.method != "compositional":
        raise LPVDSError(f"--method {args.method} with --update: an update keeps the model's method")
    parent = Model.load(args.update)
    if Path(args.update).resolve() == Path(args.out).resolve():
        raise LPVDSError(f"--out {args.out} is the model --update reads: write the update to another file "
                         f"(the parent stays as it was)")
    learner.set_params(**LPVDS.settings_of(parent))
    return parent


def update_line(learner, parent_path) -> str:
    """What the update did, in one line."""
    lin = learner.model_.provenance["lineage"]
    re = lin["resolved_subsystems"]
    head = f"update of {parent_path} (sha256 {lin['parent_sha256'][:12]}…, generation {lin['generation']}): "
    if lin.get("learned_in_full"):
        return head + f"learned in full ({lin['learned_in_full']}; {len(learner.layout_.subsystems)} subsystems)"
    return (head + f"{len(re)} of {len(learner.layout_.subsystems)} subsystems solved again"
            + (f" ({', '.join(map(str, re))})" if re else "") + "; the μ-LMI, speed factor and proof redone")


#: the learner's parameters whose flag is not the parameter's name
FLAGS = {"max_rounds": "--rounds", "n_components": "--components"}


def make_learner(args):
    """The LPVDS that ``learn``'s flags describe (its layout may still be None: the default, chosen from the demos)."""
    from lpvds.learner import LPVDS
    try:
        n_comp = args.components if args.components == "auto" else int(args.components)
    except ValueError:
        raise SettingsError(f"--components {args.components!r}: an integer ≥ 1, or auto", "components",
                            args.components) from None
    return LPVDS(args.layout, args.method, n_components=n_comp, xi=args.xi, max_points=args.max_points,
                 max_rounds=args.rounds, seed=args.seed, refine_p=args.refine_p,
                 xi_terminal=args.xi_terminal, terminal_radius=args.terminal_radius,
                 speed=args.speed == "on", speed_max=args.speed_max, gating=args.gating, mixture=args.mixture,
                 k_max=args.k_max, p_init=args.p_init)


def learned_coordinates(args, demos):
    """The demos in the coordinates ``--coordinates`` chooses (:mod:`runtime.chain`: the grasp's, where two
    hands hold one object), the choice said in one line with why and how to override it; args.coordinates
    becomes "grasp" or "joints"."""
    if demos.chain is not None:
        args.coordinates = "grasp"
        return demos
    forced = args.coordinates == "grasp"
    name = args.robot if args.robot and args.robot.lower() != "none" else demos.robot
    # auto looks for a grasp only where the layout is the default: a --layout given is one of the joints
    why_not = None if forced or (name and demos.n >= 14 and args.layout is None) else ""
    if why_not is None and not forced and not extras.installed("pinocchio"):
        why_not = "whether two hands hold one object is checked with Pinocchio: pip install 'lpvds-compose[runtime]'"
    chain = None
    if why_not is None:
        if forced:
            extras.require("learn --coordinates grasp", "runtime", ("pinocchio",))
            if not name:
                raise DataError(f"{args.data}: field 'robot': --coordinates grasp needs the robot; the data name none "
                                f"(give --robot baxter|URDF)")
        from lpvds.runtime.chain import grasp_of
        from lpvds.runtime.robot import load_robot
        try:
            robot = load_robot(name)
        except LPVDSError as e:
            if forced:
                raise
            robot, why_not = None, f"{e}"
        if robot is not None and tuple(demos.names) != tuple(robot.joint_names):
            why_not = f"the coordinates are not the {robot.name}'s joints in its order"
        elif robot is not None:
            chain, why = grasp_of(robot, demos)
            why_not = None if chain is not None else why
        if forced and chain is None:
            raise DataError(f"{args.data}: --coordinates grasp: {why_not}")
    if chain is None:
        args.coordinates = "joints"
        if why_not:   # a robot that could have held one object: say why it is learned on its joints
            say(args, f"coordinates: the joints ({why_not})")
        return demos
    from lpvds.data import on_chain
    args.coordinates = "grasp"
    grasped = on_chain(demos, chain)
    say(args, f"coordinates: the grasp's ({why}): the DS moves the {grasped.n} joints the grasp leaves free, "
              f"{', '.join(chain.follower)} follow them; --coordinates joints learns all {demos.n}")
    return grasped


@stoppable
@ticking
def cmd_learn(args) -> int:
    """``lpvds learn DATA --out MODEL``: learn, check (and prove exactly), write the model; exit 0
    certified, 3 not certified, 2 bad input, 4 worker time-out."""
    from lpvds.data import load_demos

    if args.rerun:
        extras.require("learn --rerun", "runtime", ("rerun",))
    if getattr(args, "publish", None) is not None:   # checked before any work: nothing written on bad flags
        check_publish(args)
    signer = make_signer(args)
    check_replicas(args)
    learner = make_learner(args)
    parent = load_parent(args, learner)
    if args.data is None and parent is None:
        raise LPVDSError("learn needs DATA, the demonstrations (or --update MODEL to teach a model again)")
    try:
        learner.solver_settings()   # every setting in its range (ξ > 0, ...) before any work
    except SettingsError as e:
        flag = FLAGS.get(e.parameter, "--" + e.parameter.replace("_", "-"))
        raise SettingsError(f"{flag} {e.value}: {e.requirement}", e.parameter, e.value, e.requirement) from None
    t0 = time.perf_counter()
    kw = {}
    if args.target:
        if args.data is None or not (Path(args.data).is_dir() or Path(args.data).suffix.lower() == ".csv"):
            raise LPVDSError("--target chooses the attractor of raw recordings (.csv); other formats carry theirs")
        try:
            kw["target"] = [float(v) for v in args.target.split(",")]
        except ValueError:
            raise LPVDSError(f"--target takes comma-separated joint values [rad], not {args.target!r}") from None
    from lpvds.layout import coordinate_runs, default_layout
    from lpvds.principal import is_principal
    if args.save_layout is not None and args.layout is not None and is_principal(args.layout):
        raise LPVDSError("--save-layout: the principal layout's subsystems own modes (principal directions), "
                         "not coordinates, and a layout file cannot hold their directions; "
                         "--layout principal chooses them again from the same demos")
    if args.save_layout is not None and not Path(args.save_layout).parent.is_dir():
        raise LPVDSError(f"--save-layout {args.save_layout}: folder {Path(args.save_layout).parent} does not exist")
    kw.update(robot_limits(getattr(args, "robot", None)))
    if (parent is not None and "target" not in kw and args.data is not None
            and (Path(args.data).is_dir() or Path(args.data).suffix.lower() == ".csv")):
        kw["target"] = parent.target.tolist()   # recordings (corrections) go to the model's attractor
    try:
        demos = (load_demos(args.data, **kw) if args.data is not None else    # --update MODEL --drop K alone
                 parent.demos.to_demos(parent.target, parent.names, robot=(parent.provenance or {}).get("robot", "")))
    except LPVDSError as e:  # the repairs made before the failure are printed first, then the error
        for note in getattr(e, "notes", ()):
            say(args, f"data: {note}")
        raise
    for note in demos.notes:
        say(args, f"data: {note}")
    if parent is None:
        demos = learned_coordinates(args, demos)
    added = demos if args.data is not None else None
    if added is not None or parent is None:
        say(args, demos_line(demos))
    plan = None
    if parent is not None:   # what the update solves again (a mismatch is an error before any work)
        from lpvds.update import plan_update
        plan = plan_update(parent, added, [k for k in args.drop.split(",") if k.strip()])
        say(args, *plan.describe())
        args.layout = parent.layout.name
    elif args.layout is None:   # the default (lpvds.layout.default_layout): proposed from the demos
        from lpvds.principal import synergy_modes
        modes = synergy_modes(demos)
        args.layout = default_layout(demos.n, demos.n_demos, demos.chain is not None, modes)
        if args.method == "compositional":
            why = ("proposed from how the demos differ" if args.layout == "auto" else
                   f"the demos move in {modes} of their {demos.n} principal directions, a few synergies; "
                   f"--layout auto splits the joints instead" if args.layout == "principal" else
                   "the grasp makes the joints it leaves free one mechanism" if demos.chain is not None else
                   f"auto needs at least 4 demos, {demos.n_demos} given")
            say(args, f"layout: {args.layout}, the default ({why}; --layout per-joint is the paper's "
                      f"one subsystem per joint)")

    def on_progress(p):   # inside a long setup or round: subsystems done so far
        say(args, f"  {p.describe()}")
        (sys.stderr if args.json else sys.stdout).flush()
        args.ticker.at(f"round {p.round}" if p.phase == "round" else "the subsystems' mixtures and Gram factors")

    def on_round(r):
        args.ticker.at(f"after round {r.round}: the next round, or the composition (μ-LMI), the speed factor "
                         f"and the certificate check")
        cert = f"  certified {r.certified_fit:.4f}" if r.certified_fit is not None else ""
        say(args, f"round {r.round:2d}  rel. error {r.fit:.4f}{cert}  primal {r.primal:.2g}  dual {r.dual:.2g}  "
             f"margin {r.margin:.2g}  {r.wall_s * 1e3:.0f} ms")

    rec = viewer = round_logger = None
    zenoh_connect = args.connect
    if args.rerun:
        from lpvds.runtime.viz import RoundLogger
        if args.connect and args.connect.startswith("rerun+"):  # --connect URL is the viewer's, with --rerun
            args.rerun_url, zenoh_connect = args.connect, None
        else:
            args.rerun_url = None
        rec, viewer = rerun_target(args, Path(args.out).with_suffix(".solve.rrd"), kind="solve")
        backend = lambda: getattr(learner, "backend", None)   # noqa: E731 (the Zenoh backend, once there)
        round_logger = RoundLogger(rec, workers=lambda: getattr(backend(), "assignment", None),
                                   resends=lambda: getattr(backend(), "losses", 0))
        args.on_coordinator_event = round_logger.event
        if viewer is not None:  # open it now: every round appears as it ends
            print(f"rerun web viewer: {viewer.web_url}   (the solve, live; Ctrl-C stops it)",
                  file=sys.stderr if args.json else sys.stdout, flush=True)

    def on_round_all(r):
        if round_logger:  # in the viewer first, then on the terminal (who reads a line finds the round there)
            round_logger(r)
        on_round(r)
        (sys.stderr if args.json else sys.stdout).flush()

    learner.set_params(layout=args.layout if parent is None else parent.layout, on_round=on_round_all)
    args.connect = zenoh_connect
    distributed = learner.method == "compositional" and (args.connect or args.zenoh_config or getattr(args, "listen", None)
                                                         or args.workers > 0) and (plan is None or plan.resolved)
    fit = (lambda: learner.fit_demos(demos)) if parent is None else (
        lambda: learner.update(parent, added, drop=[k for k in args.drop.split(",") if k.strip()]))
    args.ticker.at(("proposing the layout from the demos, then " if args.layout == "auto" else "")
                     + "the subsystems' mixtures and Gram factors")
    if distributed:
        args.on_progress = on_progress
        fit_distributed(args, learner, demos, fit)
    else:
        from lpvds.learner import LocalSubsystems
        learner.backend = LocalSubsystems(on_progress=on_progress)
        try:
            fit()
        finally:
            learner.backend.close()
    model, cert, tm = learner.model_, learner.certificate_, learner.timings_
    if learner.fallback_:
        say(args, f"layout fallback: {learner.fallback_}")
    if learner.selection_ is not None:
        say(args, f"mixture: {learner.selection_.describe()}")
    if learner.auto_layout_ is not None:
        say(args, learner.auto_layout_.describe(tuple(demos.names)))
    if learner.principal_ is not None:
        say(args, learner.principal_.describe())
    if args.save_layout is not None:
        write_atomic(args.save_layout, json.dumps(learner.layout_.to_dict(), indent=1) + "\n")
        say(args, f"layout written to {args.save_layout} (use it with --layout {args.save_layout})")
    # how the data were loaded (attractor, joint limits): `lpvds check MODEL DATA` loads them the same way
    model.provenance["load"] = {k: (np.asarray(v, float).tolist() if k != "robot" else v) for k, v in kw.items()}
    args.ticker.at("writing the model")
    exact = learner.exact_      # the learner's proof in rational arithmetic (its own time, exact_s)
    model.save(args.out, signer=signer)
    wall = time.perf_counter() - t0
    if round_logger:
        round_logger.final(cert)

    if cert.certified:
        args.ticker.at("the rollouts from the demo starts, against the demos' range and the joint limits")
    learned_from = demos if parent is None else plan.record.to_demos(model.target, model.names, robot=demos.robot)
    checked, checked_lines, warnings = rollout_check(model, learned_from, kw) if cert.certified else (None, [], [])
    rows = []
    for i, (sub, sol) in enumerate(zip(learner.layout_.subsystems, learner.solutions_)):
        rows.append({"subsystem": i, "owns": list(sub.owns), "reads": list(sub.reads), "K": sol.mixture.n_components,
                     "fit": learner.subsystem_fit_[i], "lmi_max": cert.lmi_max[i], "mu": float(model.mu[i]),
                     "solve_s": sol.solve_s})
    owned = "owns modes" if learner.principal_ is not None else "owns joints"
    say(args, "", f"{'sub':>3} {owned:<12} {'reads':>5} {'K':>2} {'rel. err':>9} {'λmax LMI':>10} {'μ':>7}",
         *[f"{r['subsystem']:>3} {coordinate_runs(r['owns']):<12} {len(r['reads']):>5} {r['K']:>2} {r['fit']:>9.4g} "
           f"{r['lmi_max']:>10.3g} {r['mu']:>7.3g}" for r in rows],
         "", f"{'certified' if cert.certified else 'NOT CERTIFIED'}: margin {cert.margin:.3g}, "
             f"μ-LMI λmax {cert.composition_max:.3g}, worst (V̇+ξV)/V {max(cert.vdot_data_max, cert.vdot_sample_max):.3g} "
             f"on data + {cert.n_samples} samples",
         *[f"  - {f}" for f in cert.failures],
         exact_line(exact, model.speed is not None),
         f"fit relative error {learner.fit_rel_error_:.4f}"
         + ("" if model.speed is None else f" (of σf; f alone {learner.fit_rel_error_lpv_:.4f})")
         + f"  MSE {learner.mse_:.4g}  ({learner.method}, {learner.layout_.name}, {len(learner.rounds_)} round{'' if len(learner.rounds_) == 1 else 's'})",
         *([] if learner.speed_fit_ is None else [speed_line(model.provenance["speed"], model.speed is not None)]),
         *checked_lines,
         *replication_line(learner),
         f"time: data {tm.data_s:.3f} s, mixtures {tm.mixtures_s:.3f} s, subsystem solves {tm.solves_s:.3f} s, "
         f"composition {tm.composition_s:.3f} s (speed factor {tm.speed_s:.3f} s), check {tm.check_s:.3f} s  (learn {tm.total_s:.3f} s; "
         f"+ {tm.imports_s + getattr(args, 'startup_s', 0.0):.2f} s start-up: importing and warming cvxpy, scikit-learn)",
         *([] if parent is None else [update_line(learner, args.update)]),
         f"model written to {args.out}" + (f", signed by {signer.identity.name}" if signer else ""),
         *([] if cert.certified else [uncertified_line(args)]))
    if not cert.certified and getattr(args, "quiet", False):   # said even with --quiet
        print(uncertified_line(args), file=sys.stderr)
    for w in warnings:   # said even with --quiet, and on stderr
        print(w, file=sys.stderr)
    published = publish(args, model, cert, signer) if getattr(args, "publish", None) is not None else None
    if args.json:
        print(to_json({"certified": cert.certified, "fit_rel_error": learner.fit_rel_error_, "mse": learner.mse_,
                     **({} if published is None else {"published": published}),
                     "fit_rel_error_lpv": learner.fit_rel_error_lpv_, "speed": model.provenance.get("speed"),
                     "margin": cert.margin, "wall_s": wall, "learn_s": tm.total_s, "rounds": len(learner.rounds_),
                     "exact": exact.proved, "exact_s": exact.seconds, "exact_failures": list(exact.failures),
                     "n": model.n, "method": learner.method, "layout": learner.layout_.name, "subsystems": rows,
                     "coordinates": "grasp" if model.provenance.get("chain") else "joints",
                     "timings": {"imports_s": tm.imports_s, "data_s": tm.data_s, "mixtures_s": tm.mixtures_s, "solves_s": tm.solves_s,
                                 "composition_s": tm.composition_s, "speed_s": tm.speed_s, "check_s": tm.check_s},
                     "round_history": [{"round": r.round, "fit": r.fit, "certified_fit": r.certified_fit,
                                        "primal": r.primal, "dual": r.dual, "margin": r.margin, "wall_s": r.wall_s} for r in learner.rounds_],
                     "certificate": {k: v for k, v in cert.to_dict().items() if k != "failures"},
                     "failures": list(cert.failures), "rollouts": checked, "out": str(args.out),
                     "replicas": replication(learner)[0], "disagreements": replication(learner)[1],
                     "audit": audit_record(learner), "fallback": learner.fallback_,
                     "selection": None if learner.selection_ is None else {
                         "chosen": learner.selection_.label, "held_out": list(learner.selection_.held_out),
                         "held_out_dtw": {k: (v if np.isfinite(v) else None) for k, v in learner.selection_.scores},
                         "seconds": learner.selection_.seconds, "seed": learner.selection_.chosen.get("seed"),
                         "restarts_dtw": {str(k): (v if np.isfinite(v) else None) for k, v in learner.selection_.restarts}},
                     "resolved_subsystems": list(learner.resolved_subsystems_),
                     "update": None if parent is None else model.provenance["lineage"],
                     "demos_kept": list(demos.kept), "demos_tails": dict(demos.tails),
                     "demos_dropped": [{"demo": k, "reason": why} for k, why in demos.dropped.items()]}))
    if rec is not None:
        finish_rerun(args, rec, viewer)
    return EXIT_OK if cert.certified and exact.proved else EXIT_NOT_CERTIFIED


def fit_distributed(args, learner, demos, fit=None) -> None:
    """The job over Zenoh (coordinator.job): workers already running (--connect / --listen /
    --zenoh-config, with --mode and --tls) or N local ones (--workers)."""
    from lpvds.coordinator.job import fit_over_zenoh

    def events(msg):
        say(args, f"coordinator: {msg}")
        if getattr(args, "on_coordinator_event", None):  # learn --rerun: in the solve's log too
            args.on_coordinator_event(msg)
    conf = None
    listen = getattr(args, "listen", None) or []
    if args.connect or args.zenoh_config or listen:
        conf = zenoh_conf(getattr(args, "zenoh_mode", "peer"), listen, [args.connect] if args.connect else [],
                          args.zenoh_config, role="coordinator", args=args)
    replicas = args.replicas if args.replicas is not None else (None if conf is not None and args.tls else 1)
    args.startup_s = fit_over_zenoh(learner, demos, conf, local_workers=args.workers,
                                    worker_timeout=args.worker_timeout, say=events,
                                    on_progress=getattr(args, "on_progress", None), replicas=replicas,
                                    audit=args.audit, owner=(args.tls_name if args.tls and args.tls_name else "local"),
                                    fit=fit)


def check_publish(args) -> None:
    """Check --publish NAME and its endpoint flags before any work (LPVDSError, exit 2)."""
    if not args.publish or len(args.publish) > 200 or any(c in args.publish for c in "/*$?#"):
        raise LPVDSError(f"--publish {args.publish!r}: a name of 1-200 characters without / * $ ? #")
    if not (args.connect or args.zenoh_config or getattr(args, "listen", None)):
        raise LPVDSError("--publish NAME needs a Zenoh endpoint: --connect EP (a router, with workers there), "
                         "--listen EP or --zenoh-config FILE")


def publish(args, model, cert, signer=None) -> dict:
    """Publish a certified model on lpvds/model/NAME (runtime.live.publish_model); an uncertified one
    is not published. Returns what happened, for --json."""
    if not cert.certified:
        say(args, f"not published on lpvds/model/{args.publish}: the model is NOT CERTIFIED")
        return {"name": args.publish, "sent": False, "reason": "not certified"}
    from lpvds.transport.zenoh_config import open_session
    from lpvds.runtime.live import publish_model
    from lpvds.transport import keys
    listen = getattr(args, "listen", None) or []
    conf = zenoh_conf(getattr(args, "zenoh_mode", "peer"), listen, [args.connect] if args.connect else [],
                       args.zenoh_config, role="coordinator", args=args)
    seq = int(time.time() * 1000)
    with open_session(conf, timeout=args.worker_timeout) as session:
        matched = publish_model(session, args.publish, model, seq=seq, source=str(args.out), signer=signer)
    key = keys.model(args.publish)
    say(args, f"model #{seq} published on {key}" + (f", signed by {signer.identity.name}" if signer else "")
        + ("" if matched else " (no runtime subscribed within 5 s)"))
    return {"name": args.publish, "key": key, "seq": seq, "sent": True, "subscriber": matched,
            "signed_by": signer.identity.name if signer else None}


def register(sub) -> None:
    """Add ``learn`` and its flags to the subparsers ``sub``."""
    lp = sub.add_parser("learn", help="learn a certified DS from demonstrations",
                        epilog="exit status: 0 certified; 3 not certified; 2 bad input (data, flags, files; "
                               "also no worker at all within --worker-timeout); 4 worker time-out: a worker "
                               "holding a subsystem sent no heartbeat or answer for --worker-timeout seconds "
                               "(or stayed busy 30 × that without delivering) and no other worker was left "
                               "(the message names the worker, the subsystem and how long it was silent); "
                               "no model is written unless the exit status is 0 or 3")
    lp.add_argument("data", type=Path, nargs="?",
                    help="demonstrations: .npz, LASA .mat, libfranka .csv or a folder of .csv (with --update: the "
                         "demos to add; none, to only --drop some)")
    lp.add_argument("--layout", default=None,
                    help='per-joint | per-arm | monolithic | auto (proposed from the demos) | '
                         'principal or principal=M (subsystems of the demos\' principal directions, M of them '
                         'in the first; for whole-body motions) | '
                         '"groups=[[0,1,2],[3,4],[5,6]]" (0-based indices) | "joints=[[1,2,3],[4,5],[6,7]]" '
                         '(the same, joints numbered from 1) | a .json/.toml layout file '
                         '(default: auto; with fewer than 4 demos one subsystem, or one per arm above 7 joints)')
    lp.add_argument("--coordinates", default="auto", choices=["auto", "grasp", "joints"],
                    help="what the DS is learned on: grasp, the joints a closed chain leaves free (two hands holding "
                         "one object; the model keeps the grip exactly, as lpvds grasp writes them), or joints, all "
                         "of them; default auto: without --layout, the grasp's where the data (or --robot) name a "
                         "robot with two arms whose hands keep one relative pose along every demo, else the joints")
    lp.add_argument("--save-layout", type=Path, metavar="FILE",
                    help="write the layout used (e.g. the one --layout auto chose) as a JSON layout file")
    lp.add_argument("--method", default="compositional", choices=["compositional", "monolithic", "coupled", "lstsq"])
    lp.add_argument("--out", type=Path, required=True, help="model file to write (.npz)")
    lp.add_argument("--json", action="store_true", help="print one JSON object on stdout (tables go to stderr)")
    lp.add_argument("--components", default=defaults.N_COMPONENTS,
                    help="mixture components K per subsystem, or auto (BIC over 2..--k-max)")
    lp.add_argument("--k-max", type=int, default=None, metavar="K",
                    help=f"the largest K that --components auto tries (default: {defaults.K_MAX}; "
                         f"{defaults.K_MAX_CHAIN} in a grasp's coordinates)")
    lp.add_argument("--mixture", default="auto", choices=["auto", "position", "direction"],
                    help="what the mixtures are fitted on: the positions, or also the direction of motion "
                         "(components follow the path's direction, K up to 15, P the better of Lyapunov and "
                         "data-fitted); default auto: on planar data (2 coordinates) the one (and the layout) "
                         "whose rollouts follow held-out demos best, else position")
    lp.add_argument("--p-init", default=defaults.P_INIT, choices=["lyapunov", "data", "best"],
                    help="each subsystem's fixed P (n_i > 1): the Lyapunov solution of the least-squares fit, the "
                         "P along which the demos climb V least, or the better of the two; the certificate holds "
                         "whichever")
    lp.add_argument("--xi", type=float, default=defaults.XI, help="decay rate ξ in V̇ ≤ −ξV [1/s]")
    lp.add_argument("--xi-terminal", type=float, metavar="RATE",
                    help="a faster decay rate [1/s] near the target (mixture components centred within "
                         "--terminal-radius), so that motions end as briskly as demonstrated; e.g. 2")
    lp.add_argument("--terminal-radius", type=float, default=defaults.TERMINAL_RADIUS, metavar="R",
                    help="radius of the terminal region in scaled units (each coordinate over its RMS distance from the target)")
    lp.add_argument("--speed", default="on", choices=["on", "off"],
                    help="speed factor σ(V) ≥ 1 of q̇ = σ f, fitted so that rollouts take as long as the demos "
                         "(keeps the certificate; default on)")
    lp.add_argument("--speed-max", type=float, metavar="S",
                    help=f"bound on the speed factor σ (default: {S_MAX:g}, raised to {S_MAX_RAISED:g} where "
                         f"{S_MAX:g} cannot bring the rollouts within 1.1× the demos' time; where the bound cannot "
                         f"either, the rollouts may run {PEAK_RELAXED:g}× the demonstrated peak speed)")
    lp.add_argument("--gating", default=defaults.GATING, choices=["inputs", "own"],
                    help="what each subsystem's mixture activations read: inputs (its own joints and those it "
                         "reads) or own (its own joints alone); the certificate holds either way")
    lp.add_argument("--rounds", type=int, default=defaults.MAX_ROUNDS, help="most negotiation rounds")
    lp.add_argument("--max-points", type=int, default=defaults.MAX_POINTS, help="most training samples (evenly thinned)")
    lp.add_argument("--seed", type=int, default=0)
    lp.add_argument("--target", help="attractor of raw .csv recordings, comma-separated [rad] "
                                     "(default: the mean final configuration of the demos that come to rest)")
    lp.add_argument("--robot", metavar="panda|NAME|URDF|none",
                    help="whose joint limits the repair of raw .csv recordings uses to find joints resting on a "
                         "limit: panda, an arm of example-robot-data (ur5, xarm7), a URDF file, or none (no limits). "
                         "Default: the robot the recordings declare in recording.json beside them (lpvds "
                         "record-demos writes one), else none; the notes say which")
    lp.add_argument("--refine-p", action="store_true",
                    help="alternate P-steps and re-fits after the solve (P otherwise stays at its Lyapunov start)")
    lp.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help="solve subsystems in N local worker processes over Zenoh on loopback "
                         "(default: the number of cores; 0: in this process)")
    lp.add_argument("--connect", help="use workers already running, reached through this Zenoh endpoint "
                                      "(e.g. tcp/127.0.0.1:7447, a router or a worker listening)")
    lp.add_argument("--zenoh-config", type=Path, help="a Zenoh JSON5 configuration (see deploy/) instead of --connect")
    lp.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help="let workers connect to this process (peer to peer), e.g. tcp/10.0.0.2:7447 (repeatable)")
    lp.add_argument("--mode", dest="zenoh_mode", default="peer", choices=["peer", "client"],
                    help="Zenoh mode with --connect (default peer; both work through an lpvds router)")
    add_tls_flags(lp)
    lp.add_argument("--replicas", type=int, metavar="R",
                    help="solve every subsystem on R workers of distinct identities and take an answer only when "
                         "they agree (else the majority's, or the one this process's own solve reproduces; each disagreement named). "
                         "Default: 2 for workers on other machines with --tls when two identities come, else 1")
    lp.add_argument("--audit", type=float, default=0.0, metavar="F",
                    help="re-solve a random fraction F of the subsystems in this process and exclude a worker whose "
                         "answer cannot be reproduced (default 0: none; 1: every subsystem)")
    lp.add_argument("--worker-timeout", type=float, default=defaults.WORKER_TIMEOUT_S, metavar="SECONDS",
                    help="how long a worker holding a subsystem may stay silent (no heartbeat, no answer; "
                         "busy workers send one every second) before its work goes to another worker, and "
                         "with none left the learn fails with exit 4; also how long to wait for a first "
                         "worker (local workers: at least 60 s)")
    lp.add_argument("--rerun", action="store_true",
                    help="watch the solve live in Rerun: rounds, fits, supply-rate negotiation, μ and margins "
                         "(with --rrd FILE, --serve, or --connect rerun+http://...)")
    lp.add_argument("--rrd", type=Path, help="with --rerun: write the solve recording here (default: OUT.solve.rrd)")
    lp.add_argument("--serve", action="store_true", help="with --rerun: serve the web viewer on 127.0.0.1")
    lp.add_argument("--publish", metavar="NAME",
                    help="after writing a certified model, publish it over Zenoh on lpvds/model/NAME for "
                         "`lpvds runtime --model NAME` (through --connect EP, --listen EP or --zenoh-config FILE; "
                         "an uncertified model is never published)")
    lp.add_argument("--update", type=Path, metavar="MODEL",
                    help="teach MODEL again: learn from its own demos plus DATA's (those it has are not added "
                         "twice), in its layout and settings, solving again only the subsystems the change touches "
                         "(the others keep their solution); the μ-LMI, speed factor and proof are redone")
    lp.add_argument("--drop", metavar="K,...", default="",
                    help="with --update: leave out MODEL's demos K,... (their labels, as the update prints them)")
    lp.add_argument("--quiet", action="store_true")
    lp.set_defaults(run=cmd_learn)
