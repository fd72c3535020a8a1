"""Realistic raw kinesthetic recordings of a task, for arms of example-robot-data (stress data).

A demonstrator moves the arm by hand from a varied start through the task's via points to its
goal; the arm records its joint angles at 500 Hz on a jittered clock. What makes the recordings
hard, each on purpose and listed per demo in ``recording.json`` (the ground truth):

  * **clock**: sample instants 2 ms apart ±10 % (uniform), the time column gives them exactly;
  * **sensor noise**: Gaussian, σ = ``NOISE_RAD`` on every joint and sample;
  * **rest** before (0.3-1.2 s) and after (0.5-2.0 s) the motion;
  * **not at rest**: about a third of the demos sweep through the goal and are pulled away; the
    recording stops while the arm still moves, 0.6-1.5 rad from the goal;
  * **far end**: one demo comes to rest at another configuration, 1.0-1.5 rad from the goal;
  * **limit**: in one or two demos, one joint (the task's ``limit_joint``) is pushed onto its limit
    and rests there for a stretch while the other joints move on;
  * **aborted**: two recordings with 1 and 12 samples (the demonstrator pressed record twice).

Tasks with ``end_spread`` (``panda elbow``) have other stress features instead of the rest-free, far and
limit ones: every demo brings the hand to one position, but the redundant arm's elbow ends elsewhere
(each goal moved along the null space of the hand position's Jacobian, so that the final configurations
lie ``end_spread`` apart); and about a third of the demos (**short**) come to rest ``short_rad`` before
their goal. Tasks with ``moving_joints`` (``panda planar``) move those joints alone: every other joint
stays at exactly one value in every sample of every demo (no noise on it: the joint is not moved).

The motion: a clamped cubic spline in joint space through the start, the task's via points and
the goal (each varied per demo), traversed with a minimum-jerk time law (zero velocity and
acceleration at both ends). Every sample is deterministic given the seed.

Files (libfranka style, one per demonstration): ``demo_00.csv`` … with columns ``time`` [s],
``q_0_`` … ``q_{n-1}_`` [rad] and ``O_T_EE_12``, ``O_T_EE_13``, ``O_T_EE_14`` (the end effector's
position in the base frame [m], from Pinocchio's forward kinematics of the noise-free angles),
and ``recording.json`` (robot, task, seed, limits, and each demo's stress features).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lpvds.errors import LPVDSError

RATE_HZ = 500.0
JITTER = 0.10            # ± fraction of the sample period
NOISE_RAD = 3e-5         # σ of the encoder noise [rad]
ABORTED_SAMPLES = (1, 12)


@dataclass(frozen=True)
class Task:
    """A point-to-point task in joint space [rad]: start, via points, goal (nominal values).

    start_spread: ± uniform per-joint variation of the start; via_spread: of the via points;
    goal_spread: σ of the per-demo variation of the goal; move_s: (min, max) motion duration [s];
    limit_joint: the joint (0-based) pushed onto its limit, toward ``limit_side``.
    end_spread: (min, max) distance [rad] between the demos' final configurations, which reach one hand
    position along the arm's null space (empty: the classic stress features, see the module docstring);
    short_rad: (min, max) how far before its goal [rad] a "short" demo comes to rest (empty: none does);
    moving_joints: the joints (0-based) that move; every other one stays at its nominal start value
    (empty: all move)."""

    robot: str
    name: str
    description: str
    start: tuple
    via: tuple
    goal: tuple
    start_spread: float
    via_spread: float
    goal_spread: float
    move_s: tuple
    limit_joint: int
    limit_side: str
    end_spread: tuple = ()
    short_rad: tuple = ()
    moving_joints: tuple = ()


TASKS = {
    ("ur5", "wipe"): Task(
        "ur5", "wipe", "from above the table down onto it at the left, then a wiping sweep to the right; "
        "the wrist (wrist_1_joint) bends onto its lower limit (-π) when pressing mid-sweep",
        start=(0.0, -1.57, 1.57, -1.57, -1.57, 0.0),
        via=((0.9, -1.1, 1.9, -2.4, -1.57, 0.9), (0.15, -0.85, 1.75, -2.85, -1.57, 0.15)),
        goal=(-0.6, -1.2, 2.0, -2.4, -1.57, -0.6),
        start_spread=0.35, via_spread=0.05, goal_spread=0.01, move_s=(3.0, 4.5), limit_joint=3, limit_side="lower"),
    ("panda", "stack"): Task(
        "panda", "stack", "a block picked on the table at the right, lifted high (the elbow, panda_joint4, "
        "straightens onto its upper limit) and placed on a stack at the left",
        start=(0.4, 0.5, 0.1, -2.0, -0.05, 2.5, 1.2),
        via=((0.0, -0.1, 0.0, -0.45, 0.0, 0.5, 0.8),),
        goal=(-0.6, 0.1, -0.2, -1.9, 0.05, 2.0, 0.3),
        start_spread=0.3, via_spread=0.05, goal_spread=0.01, move_s=(3.0, 4.5), limit_joint=3, limit_side="upper"),
    ("xarm7", "pour"): Task(
        "xarm7", "pour", "a cup grasped on the table at the right, lifted with the elbow (joint4) "
        "straightened onto its lower limit, and tilted over a glass at the left (joint7 turned)",
        start=(0.7, 0.4, 0.0, 1.0, 0.0, 0.6, 0.0),
        via=((0.2, -0.2, 0.0, 0.05, 0.0, 0.5, 0.3),),
        goal=(-0.4, 0.1, 0.0, 0.9, 0.0, 0.8, 1.8),
        start_spread=0.3, via_spread=0.05, goal_spread=0.01, move_s=(3.0, 4.5), limit_joint=3, limit_side="lower"),
    ("panda", "elbow"): Task(
        "panda", "elbow", "a block put down at one place on the table, reached from the right each time with "
        "the redundant arm's elbow held elsewhere (the final configurations differ along the null space of "
        "the hand position); some demos come to rest short of the goal",
        start=(0.4, 0.5, 0.1, -2.0, -0.05, 2.5, 1.2),
        via=((0.0, 0.0, 0.0, -1.2, 0.0, 1.5, 0.8),),
        goal=(-0.4, 0.3, -0.2, -1.9, 0.05, 2.2, 0.6),
        start_spread=0.3, via_spread=0.05, goal_spread=0.0, move_s=(3.0, 4.5), limit_joint=3, limit_side="upper",
        end_spread=(0.4, 1.7), short_rad=(0.1, 0.2)),
    ("panda", "planar"): Task(
        "panda", "planar", "a reach forward and down in the arm's vertical plane: the shoulder (panda_joint2) "
        "and the elbow (panda_joint4) move, every other joint stays where it is",
        start=(0.0, -0.6, 0.0, -2.6, 0.0, 1.9, 0.8),
        via=((0.0, -0.1, 0.0, -2.1, 0.0, 1.9, 0.8),),
        goal=(0.0, 0.5, 0.0, -1.6, 0.0, 1.9, 0.8),
        start_spread=0.25, via_spread=0.05, goal_spread=0.01, move_s=(2.5, 4.0), limit_joint=3, limit_side="upper",
        short_rad=(0.1, 0.2), moving_joints=(1, 3)),
}

#: the tasks with the classic stress features (rest-free, far, limit demos; see the module docstring)
CLASSIC_TASKS = [k for k, task in TASKS.items() if not (task.end_spread or task.short_rad or task.moving_joints)]


def _min_jerk(s):
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10 - 15 * s + 6 * s ** 2)


def _path(points: np.ndarray):
    """q(u), u ∈ [0, 1]: clamped cubic spline through the points at chord-length knots."""
    from scipy.interpolate import CubicSpline
    chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]
    return CubicSpline(chord / chord[-1], points, axis=0, bc_type="clamped")


def _clip_inside(q, q_min, q_max, margin=0.05):
    return np.clip(q, q_min + margin, q_max - margin)


def _roles(n_demos: int, rng) -> list[str]:
    """One role per file: normal, moving (never comes to rest), far (rests far from the goal),
    limit (a joint rests on its limit), aborted (1 or 12 samples)."""
    n_moving = max(1, n_demos // 3)
    n_limit = 2 if n_demos >= 6 else 1
    n_far = 1 if n_demos >= 4 else 0
    roles = (["moving"] * n_moving + ["limit"] * n_limit + ["far"] * n_far
             + ["normal"] * max(0, n_demos - n_moving - n_limit - n_far))[:n_demos]
    roles = list(rng.permutation(roles))
    for k, n in enumerate(ABORTED_SAMPLES):  # the aborted recordings, at seeded places in the file order
        roles.insert(int(rng.integers(0, len(roles) + 1)), f"aborted{k}")
    return roles


def _roles_short(n_demos: int, rng) -> list[str]:
    """The roles of a task with ``short_rad``: about a third "short" (comes to rest before its goal), the
    others "normal", and the two aborted recordings at seeded places."""
    n_short = max(1, n_demos // 3) if n_demos >= 2 else 0
    roles = list(rng.permutation(["short"] * n_short + ["normal"] * (n_demos - n_short)))
    for k, _ in enumerate(ABORTED_SAMPLES):
        roles.insert(int(rng.integers(0, len(roles) + 1)), f"aborted{k}")
    return roles


def _null_walk(robot, q0: np.ndarray, w: np.ndarray, dist: float, q_min, q_max, step: float = 0.02):
    """From q0, ``dist`` [rad] (joint-space path length) along the null space of the hand position's
    Jacobian, starting toward w (7,) and going on as straight as the null space lets; the hand's position
    is held by a Gauss-Newton correction after every step. None when a joint would come within 0.05 rad
    of its limit."""
    import pinocchio as pin
    p_goal = robot.ee_pose(q0)[0][0]
    q, walked = q0.copy(), 0.0
    while walked < dist - 1e-12:
        h = min(step, dist - walked)
        J = pin.computeFrameJacobian(robot.model, robot.data, q, robot.ee, pin.LOCAL_WORLD_ALIGNED)[:3]
        N = np.linalg.svd(J)[2][3:].T                      # (n, n - 3): the null space of the position
        w = N @ (N.T @ w)
        w /= np.linalg.norm(w)
        q = q + h * w
        for _ in range(3):
            J = pin.computeFrameJacobian(robot.model, robot.data, q, robot.ee, pin.LOCAL_WORLD_ALIGNED)[:3]
            q = q + np.linalg.pinv(J) @ (p_goal - robot.ee_pose(q)[0][0])
        if np.any(q < q_min + 0.05) or np.any(q > q_max - 0.05):
            return None
        walked += h
    return q


def _spread_goals(robot, task: Task, roles, goal0: np.ndarray, rng) -> dict:
    """One goal per demo (index -> q) reaching the hand position of goal0, the goals ``task.end_spread``
    apart (drawn until every pair is; the best draw after a few hundred tries)."""
    lo, hi = task.end_spread
    goals: dict = {}
    for d, role in enumerate(roles):
        if role.startswith("aborted"):
            continue
        best, best_bad = None, np.inf
        for _ in range(300):
            w = rng.normal(size=len(goal0))
            q = _null_walk(robot, goal0, w, float(rng.uniform(0.5 * lo, 0.5 * hi)), robot.q_min, robot.q_max)
            if q is None:
                continue
            dists = [float(np.linalg.norm(q - g)) for g in goals.values()]
            bad = sum(max(0.0, lo - x) + max(0.0, x - hi) for x in dists)
            if bad < best_bad:
                best, best_bad = q, bad
            if bad == 0.0:
                break
        goals[d] = best if best is not None else goal0.copy()
    return goals


def _stop_short(path, goal: np.ndarray, r: float) -> float:
    """The path parameter u < 1 of the last point of the path r [rad] from the goal (joint space)."""
    u = 1.0
    while u > 0.0 and np.linalg.norm(path(u) - goal) < r:
        u -= 0.01
    lo, hi = max(u, 0.0), min(u + 0.01, 1.0)
    for _ in range(50):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if np.linalg.norm(path(mid) - goal) > r else (lo, mid)
    return lo


def make_recording(robot_name: str, task_name: str, *, n_demos: int = 9, seed: int = 0):
    """The recording as arrays: (robot, task, demos), demos a list of dicts with t (T,) [s],
    q (T, n) [rad], ee (T, 3) [m] and the stress features of that demo."""
    from lpvds.runtime.robot import load_robot
    if (robot_name, task_name) not in TASKS:
        raise LPVDSError(f"no task {robot_name} {task_name}: the tasks are "
                         + ", ".join(f"{r} {t}" for r, t in TASKS))
    if n_demos < 1:
        raise LPVDSError(f"--demos {n_demos}: need at least 1")
    task = TASKS[(robot_name, task_name)]
    robot = load_robot(robot_name)
    q_min, q_max = robot.q_min, robot.q_max
    n = robot.nq
    rng = np.random.default_rng([seed, zlib.crc32(f"{robot_name}-{task_name}".encode())])
    start0, goal0 = np.array(task.start), np.array(task.goal)
    vias0 = [np.array(v) for v in task.via]
    roles = _roles_short(n_demos, rng) if task.short_rad else _roles(n_demos, rng)
    goals = _spread_goals(robot, task, roles, goal0, rng) if task.end_spread else {}
    still = np.zeros(n, dtype=bool)     # the joints that never move (a task with moving_joints)
    if task.moving_joints:
        still[:] = True
        still[list(task.moving_joints)] = False
    dt = 1.0 / RATE_HZ
    demos = []
    for d, role in enumerate(roles):
        info = {"file": f"demo_{d:02d}.csv", "role": role}
        rest_before = float(rng.uniform(0.3, 1.2))
        rest_after = float(rng.uniform(0.5, 2.0))
        move = float(rng.uniform(*task.move_s))
        start = _clip_inside(start0 + rng.uniform(-task.start_spread, task.start_spread, n), q_min, q_max)
        vias = [_clip_inside(v + rng.uniform(-task.via_spread, task.via_spread, n), q_min, q_max) for v in vias0]
        goal = _clip_inside(goal0 + rng.normal(0.0, task.goal_spread, n), q_min, q_max)
        if role == "far":
            u = rng.normal(size=n)
            goal = _clip_inside(goal + float(rng.uniform(1.0, 1.5)) * u / np.linalg.norm(u), q_min, q_max)
            info["end_from_goal_rad"] = float(np.linalg.norm(goal - goal0))
        if d in goals:   # the hand at one place, the elbow elsewhere: a goal along the null space
            goal = goals[d]
            info["end_offset_rad"] = float(np.linalg.norm(goal - goal0))
            info["hand_offset_m"] = float(np.linalg.norm(robot.ee_pose(goal)[0][0] - robot.ee_pose(goal0)[0][0]))
        if still.any():
            start[still], goal[still] = start0[still], goal0[still]
            for v, v0 in zip(vias, vias0):
                v[still] = v0[still]
        path = _path(np.vstack([start, *vias, goal]))
        stop_at = 1.0
        if role == "short":   # comes to rest before its goal: the path's parameter stops at u < 1
            short = float(rng.uniform(*task.short_rad))
            stop_at = _stop_short(path, goal, short)
            info["short_of_goal_rad"] = float(np.linalg.norm(path(stop_at) - goal))
        depart = None
        if role == "moving":   # swept through the goal and pulled away, recording stopped mid-motion
            overlap, dur, frac = float(rng.uniform(0.1, 0.3)), float(rng.uniform(1.0, 2.0)), float(rng.uniform(0.5, 0.8))
            u = rng.normal(size=n)
            away = _clip_inside(goal + float(rng.uniform(0.6, 1.5)) / _min_jerk(frac) * u / np.linalg.norm(u),
                                q_min, q_max)
            t_dep = rest_before + move - overlap
            depart = (t_dep, dur, away - goal)
            total = t_dep + frac * dur
        else:
            total = rest_before + move + rest_after
        n_samples = int(total / dt)
        if role.startswith("aborted"):
            n_samples = ABORTED_SAMPLES[int(role[-1])]
        t = np.cumsum(np.r_[0.0, dt * (1.0 + rng.uniform(-JITTER, JITTER, n_samples - 1))])
        s = _min_jerk((t - rest_before) / move)
        q = path(s * stop_at)
        if depart is not None:
            t_dep, dur, delta = depart
            q = q + delta * _min_jerk((t - t_dep) / dur)[:, None]
            info["end_from_goal_rad"] = float(np.linalg.norm(q[-1] - goal0))
            info["end_speed_rad_s"] = float(np.linalg.norm(delta) * 30 * (((t[-1] - t_dep) / dur) ** 2)
                                            * (1 - (t[-1] - t_dep) / dur) ** 2 / dur)
        if role == "limit":
            j = task.limit_joint
            upper = task.limit_side == "upper"
            lim = q_max[j] if upper else q_min[j]
            sign = 1.0 if upper else -1.0
            bump = np.sin(np.pi * s) ** 2
            excess = float(rng.uniform(0.08, 0.15))   # how far past the limit the hand pushes [rad]
            lo, hi = 0.0, 3.0                          # bisection: peak of q_j + sign·A·bump = lim + sign·excess
            for _ in range(60):
                a = (lo + hi) / 2
                peak = np.max(sign * (q[:, j] + sign * a * bump))
                lo, hi = (a, hi) if peak < sign * lim + excess else (lo, a)
            q[:, j] = q[:, j] + sign * lo * bump
            q[:, j] = np.minimum(q[:, j], lim) if upper else np.maximum(q[:, j], lim)
            on = np.abs(q[:, j] - lim) < 1e-12
            info.update(limit_joint=j, limit_side=task.limit_side, limit_rad=float(lim), push_rad=lo,
                        on_limit_s=float(on.sum() * dt), on_limit_t=[float(t[on][0]), float(t[on][-1])])
        ee = robot.ee_pose(q)[0]
        q = q + rng.normal(0.0, NOISE_RAD, q.shape)
        q[:, still] = start0[still]    # a joint not moved reads one value throughout
        info.update(samples=int(len(t)), duration_s=float(t[-1]), rest_before_s=rest_before,
                    rest_after_s=rest_after if role not in ("moving",) and not role.startswith("aborted") else 0.0,
                    move_s=move, start=start.tolist(), end=q[-1].tolist())
        demos.append({"t": t, "q": q, "ee": ee, "info": info})
    if task.end_spread or task.short_rad:   # how far each demo ends from the demos' mean end (the attractor)
        ends = [dm["q"][-1] for dm in demos if not dm["info"]["role"].startswith("aborted")]
        mean = np.mean(ends, axis=0)
        for dm in demos:
            if not dm["info"]["role"].startswith("aborted"):
                dm["info"]["end_from_mean_rad"] = float(np.linalg.norm(dm["q"][-1] - mean))
    return robot, task, demos


def stress(task: Task, demos: list) -> dict:
    """The recording-wide stress features of a task with ``end_spread``, ``short_rad`` or ``moving_joints``
    (for ``recording.json``; {} for the classic tasks): the least and largest distance [rad] between two
    demos' final configurations, and the joints that never move with their value [rad]."""
    out: dict = {}
    ends = np.array([dm["q"][-1] for dm in demos if not dm["info"]["role"].startswith("aborted")])
    if task.end_spread and len(ends) > 1:
        pair = [float(np.linalg.norm(a - b)) for i, a in enumerate(ends) for b in ends[i + 1:]]
        out["end_spread_rad"] = [min(pair), max(pair)]
    if task.short_rad:
        out["short_rad"] = list(task.short_rad)
    if task.moving_joints:
        out["moving_joints"] = list(task.moving_joints)
        out["constant_joints"] = {str(j): float(task.start[j]) for j in range(len(task.start))
                                  if j not in task.moving_joints}
    return out


def write_recording(robot_name: str, task_name: str, out, *, n_demos: int = 9, seed: int = 0) -> dict:
    """Write the recording into the folder ``out`` (which must not exist or be empty), atomically:
    into a temporary sibling folder first, renamed when complete. Returns the metadata written
    to ``recording.json``."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise LPVDSError(f"--out {out}: exists and is not an empty folder (nothing written)")
    if not out.parent.is_dir():
        raise LPVDSError(f"--out {out}: folder {out.parent} does not exist")
    robot, task, demos = make_recording(robot_name, task_name, n_demos=n_demos, seed=seed)
    n = robot.nq
    meta = {"robot": robot.name, "urdf": str(robot.urdf), "joint_names": list(robot.joint_names),
            "q_min": robot.q_min.tolist(), "q_max": robot.q_max.tolist(), "task": task.name,
            "description": task.description, "seed": seed, "n_demos": n_demos, "rate_hz": RATE_HZ,
            "jitter": JITTER, "noise_rad": NOISE_RAD, "goal": list(task.goal),
            "ee_frame": robot.model.frames[robot.ee].name,
            "columns": ["time"] + [f"q_{i}_" for i in range(n)] + ["O_T_EE_12", "O_T_EE_13", "O_T_EE_14"],
            **stress(task, demos), "demos": [dm["info"] for dm in demos]}
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        header = ",".join(meta["columns"])
        for dm in demos:
            rows = np.column_stack([dm["t"], dm["q"], dm["ee"]])
            fmt = ["%.6f"] + ["%.7f"] * n + ["%.6f"] * 3
            np.savetxt(tmp / dm["info"]["file"], rows, delimiter=",", header=header, comments="", fmt=fmt)
        (tmp / "recording.json").write_text(json.dumps(meta, indent=1) + "\n")
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return meta
