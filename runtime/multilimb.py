"""Coupled demonstrations on multi-limb robots of example-robot-data, by whole-body inverse kinematics.

Tasks (``lpvds demos TASK --robot NAME``):

- ``carry`` on Baxter (14 arm joints): both grippers hold one box. Each demo moves the box along its
  own path (a minimum-jerk timing of a quadratic curve through a random via point, random start
  pose and duration) to one final box pose; each hand's target is the box pose times a fixed grasp
  offset, so the hands' relative pose is the same in every sample.
- ``reach`` on Unitree G1 (29 joints, feet fixed on the ground): from a standing posture the robot
  squats and reaches with both hands for an object low in front of it; the pelvis floats in the IK
  (a free-flyer joint), both feet keep their poses and the centre of mass stays over the middle of
  the support polygon (a CoM task), so legs, waist and arms move together.

The IK is the damped-least-squares scheme of ``runtime.ik`` generalised to a stack of tasks (6-D frame
poses, 3-D frame positions, the CoM's x-y): the task errors and Jacobians are stacked, the step is
Δq = v₀ + Jᵀ (J Jᵀ + λ I)⁻¹ (e − J v₀) with v₀ the posture pull and the push out of the limit margins,
every joint is clipped to its limits, the common final configuration is solved first and every demo
is tracked backwards from it, warm-started sample by sample (one IK branch, all demos end exactly at
``q_target``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lpvds.atomic import atomic_file
from lpvds.errors import LPVDSError
from lpvds.runtime.ik import quat_to_rot, rot_to_quat

TASKS = {"carry": "baxter", "reach": "g1"}
#: task error accepted after the iterations [m], [rad]; the iterations stop at TOL_POS / TOL_ROT
ACCEPT_POS, ACCEPT_ROT = 1e-4, 1e-3
TOL_POS, TOL_ROT = 1e-6, 1e-5
DAMPING = 1e-4
POSTURE_RATE = 0.2    # [1/s] null-space pull toward the posture
LIMIT_SPEED = 1.0     # [rad/s] null-space push away from a limit, at the limit
MAX_STEP = 0.2        # [rad] largest change of a joint in one iteration
#: the G1's foot contact points in its ankle_roll_link frame [m] (the URDF's collision spheres' centres,
#: lowered by their 5 mm radius): their convex hull over both feet is the support polygon
G1_FOOT_POINTS = np.array([[-0.05, 0.025, -0.035], [-0.05, -0.025, -0.035], [0.12, 0.03, -0.035],
                           [0.12, -0.03, -0.035]])


#: draws of a demo's random path before giving up (a path that leaves the robot's reach is redrawn)
MAX_DRAWS = 20


class Unreachable(LPVDSError):
    """A sample's IK error stayed above ACCEPT_POS / ACCEPT_ROT."""


def _each_demo(n: int, task: str, draw):
    """draw(d) for d = 0..n-1, each drawn again (a new random path from the same generator) while it
    raises Unreachable, at most MAX_DRAWS times (then LPVDSError). Returns the list of results."""
    out = []
    for d in range(n):
        for _ in range(MAX_DRAWS):
            try:
                out.append(draw(d))
                break
            except Unreachable:
                continue
        else:
            raise LPVDSError(f"demos {task}: demo {d}: {MAX_DRAWS} random paths in a row left the robot's reach")
    return out


@dataclass
class Task:
    """One IK task: kind "pose" (6-D: position [m] and rotation [rad] of a frame, base axes),
    "position" (3-D of a frame), or "com" (x-y of the centre of mass [m])."""

    kind: str
    frame: int = -1


class WholeBodyIK:
    """The stacked-task DLS IK on a Pinocchio model (fixed base, or a free-flyer base: then the
    base's 7 configuration values come first and it is not pulled toward a posture nor clipped)."""

    def __init__(self, model, tasks: list[Task], posture: np.ndarray, *, floating: bool = False,
                 limit_margin: float = 0.1):
        import pinocchio as pin
        self.pin, self.model, self.data, self.tasks = pin, model, model.createData(), tasks
        self.posture, self.floating = np.asarray(posture, float), floating
        self.j0 = 7 if floating else 0   # first joint configuration index
        self.v0 = 6 if floating else 0
        self.q_min = model.lowerPositionLimit[self.j0:].copy()
        self.q_max = model.upperPositionLimit[self.j0:].copy()
        self.margin = np.minimum(limit_margin, 0.2 * (self.q_max - self.q_min))
        self.rows = sum({"pose": 6, "position": 3, "com": 2}[t.kind] for t in tasks)

    def error_jacobian(self, q, targets):
        """Stacked errors e (m,), Jacobian J (m, nv), and the worst position / rotation error."""
        pin, model, data = self.pin, self.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        E, J, r = np.empty(self.rows), np.empty((self.rows, model.nv)), 0
        ep = er = 0.0
        for task, target in zip(self.tasks, targets):
            if task.kind == "com":
                c = pin.centerOfMass(model, data, q, False)
                Jc = pin.jacobianCenterOfMass(model, data, q, False)
                E[r:r + 2], J[r:r + 2] = target[:2] - c[:2], Jc[:2]
                ep, r = max(ep, float(np.linalg.norm(E[r:r + 2]))), r + 2
                continue
            M = data.oMf[task.frame]
            Jf = pin.getFrameJacobian(model, data, task.frame, pin.LOCAL_WORLD_ALIGNED)
            p_des, R_des = target
            E[r:r + 3], J[r:r + 3] = p_des - M.translation, Jf[:3]
            ep = max(ep, float(np.linalg.norm(E[r:r + 3])))
            if task.kind == "pose":
                E[r + 3:r + 6], J[r + 3:r + 6] = pin.log3(R_des @ M.rotation.T), Jf[3:]
                er = max(er, float(np.linalg.norm(E[r + 3:r + 6])))
                r += 6
            else:
                r += 3
        return E, J, ep, er

    def secondary(self, q):
        """Posture pull plus the push out of the limit margins, (nv,) [rad/s] (zero on the base)."""
        qj = q[self.j0:]
        v = np.zeros(self.model.nv)
        lo = np.clip((self.margin - (qj - self.q_min)) / self.margin, 0.0, 1.0)
        hi = np.clip((self.margin - (self.q_max - qj)) / self.margin, 0.0, 1.0)
        v[self.v0:] = POSTURE_RATE * (self.posture[self.j0:] - qj) + LIMIT_SPEED * (lo - hi)
        return v

    def step(self, q, E, J, v0=None):
        """One damped least-squares step from q (nq,) for errors E (m,) [m, rad] and Jacobian J (m, nv):
        dq = Jᵀ(J Jᵀ + λI)⁻¹(E − J v0) + v0 (v0 (nv,) or None), at most MAX_STEP [rad] a joint; clipped to the limits."""
        A = J @ J.T + DAMPING * np.eye(len(E))
        rhs = E if v0 is None else E - J @ v0
        dq = J.T @ np.linalg.solve(A, rhs)
        if v0 is not None:
            dq += v0
        big = np.abs(dq).max()
        dq *= min(1.0, MAX_STEP / max(big, 1e-300))
        q = self.pin.integrate(self.model, q, dq)
        q[self.j0:] = np.clip(q[self.j0:], self.q_min, self.q_max)
        return q

    def solve(self, q, targets, *, iters=50, v0=None):
        """From q: one step with v0 (if given), then task steps to TOL_POS / TOL_ROT. Returns q, ep, er, k."""
        if v0 is not None:
            E, J, _, _ = self.error_jacobian(q, targets)
            q = self.step(q, E, J, v0)
        for k in range(iters + 1):
            E, J, ep, er = self.error_jacobian(q, targets)
            if (ep <= TOL_POS and er <= TOL_ROT) or k == iters:
                return q, ep, er, k
            q = self.step(q, E, J)

    def solve_final(self, q, targets, *, h=0.5, iters_null=1500, iters_task=300):
        """The common final configuration: the task with the null-space terms until it settles, then alone."""
        for _ in range(iters_null):
            E, J, _, _ = self.error_jacobian(q, targets)
            q_new = self.step(q, E, J, h * self.secondary(q))
            moved = np.abs(self.pin.difference(self.model, q, q_new)).max()
            q = q_new
            if moved < 1e-10:
                break
        return self.solve(q, targets, iters=iters_task)

    def track(self, q_final, targets_of, T, dt, what):
        """Backwards from q_final at sample T-1 to sample 0: q (T, nq); targets_of(t) gives sample t's."""
        q = np.empty((T, self.model.nq))
        q[-1] = q_final
        worst = (0.0, 0.0)
        for t in range(T - 2, -1, -1):
            qt, ep, er, k = self.solve(q[t + 1].copy(), targets_of(t), v0=dt * self.secondary(q[t + 1]))
            if ep > ACCEPT_POS or er > ACCEPT_ROT:
                raise Unreachable(f"demos: {what}, sample {t}: unreachable (position error {ep:.3g} m, rotation "
                                  f"error {er:.3g} rad after {k} iterations)")
            q[t], worst = qt, (max(worst[0], ep), max(worst[1], er))
        return q, worst


# -- paths ----------------------------------------------------------------------------------------

def min_jerk(T: int) -> np.ndarray:
    """Minimum-jerk phase s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on T samples: 0 → 1, zero velocity and acceleration at both ends."""
    tau = np.linspace(0.0, 1.0, T)
    return 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5


def via_path(p0: np.ndarray, p_via: np.ndarray, p1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The quadratic curve from p0 to p1 through p_via at s = ½, sampled at the phases s (T,): (T, k)."""
    c = 2.0 * p_via - 0.5 * (p0 + p1)   # Bézier control point: B(½) = p_via
    s = s[:, None]
    return (1 - s) ** 2 * p0 + 2 * s * (1 - s) * c + s ** 2 * p1


def _rotvec_to_rot(w: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec(w).as_matrix()


def _rot_angle(Ra, Rb):
    from lpvds.runtime.ik import _rot_angle as angle
    return angle(Ra, Rb)


# -- carry (Baxter) -------------------------------------------------------------------------------

#: the Baxter's final posture guess (its "untucked" arms), box size between the grippers [m]
BAXTER_UNTUCK = np.array([-0.08, -1.0, -1.19, 1.94, 0.67, 1.03, -0.50, 0.08, -1.0, 1.19, 1.94, -0.67, 1.03, 0.50])
BOX_FINAL = np.array([0.65, 0.0, 0.10])   # [m] the box centre's final position in Baxter's base frame
BOX_WIDTH = 0.40                          # [m] distance between the gripper frames across the box
#: a carry demo's variation: the box's start offset from BOX_FINAL [m] (lower, upper corner), its start
#: rotation (roll, pitch, yaw) [°] at most, the via point's offset from the path's middle [m] and the
#: rotation bump at the middle [°] at most (per axis, uniform), and the durations [s]
CARRY_START = (np.array([-0.15, -0.20, -0.05]), np.array([0.10, 0.20, 0.25]))
CARRY_START_ROT = np.array([15.0, 15.0, 30.0])
CARRY_VIA = 0.08
CARRY_VIA_ROT = 10.0
CARRY_DURATION = (3.0, 5.0)


def _carry_grasps():
    """Box → gripper offsets (position [m] in the box frame, rotation): both grippers hold the box's
    handles from above (z axes down, x axes backward), the left one at +y, the right one at −y."""
    R_down = np.array([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]])   # columns: the gripper's x, y, z in the box frame
    return ((np.array([0.0, BOX_WIDTH / 2, 0.0]), R_down), (np.array([0.0, -BOX_WIDTH / 2, 0.0]), R_down))


def carry_demos(n_demos: int = 6, seed: int = 0, samples: int = 300) -> dict:
    """Baxter's two arms carrying one box: the npz fields (see ``write_demos``)."""
    from lpvds.runtime.robot import load_robot
    robot = load_robot("baxter")
    model = robot.model
    frames = [robot.ees["left arm"], robot.ees["right arm"]]
    grasps = _carry_grasps()
    ik = WholeBodyIK(model, [Task("pose", f) for f in frames], BAXTER_UNTUCK)
    rng = np.random.default_rng(seed)
    R1 = np.eye(3)

    def hands(p_box, R_box):
        return [(p_box + R_box @ g_p, R_box @ g_R) for g_p, g_R in grasps]

    qf, ep, er, _ = ik.solve_final(BAXTER_UNTUCK.copy(), hands(BOX_FINAL, R1))
    if ep > ACCEPT_POS or er > ACCEPT_ROT:
        raise LPVDSError(f"demos carry: the final box pose is unreachable ({ep:.3g} m, {er:.3g} rad)")
    ik.posture = qf.copy()

    def draw(d):
        p0 = BOX_FINAL + rng.uniform(*CARRY_START)
        w0 = rng.uniform(-1, 1, 3) * np.radians(CARRY_START_ROT)   # start rotation (roll, pitch, yaw) [rad]
        via = 0.5 * (p0 + BOX_FINAL) + rng.uniform(-CARRY_VIA, CARRY_VIA, 3)
        w_via = rng.uniform(-1, 1, 3) * np.radians(CARRY_VIA_ROT)
        duration = rng.uniform(*CARRY_DURATION)
        s = min_jerk(samples)
        pos = via_path(p0, via, BOX_FINAL, s)
        rotvec = (1 - s)[:, None] * w0 + 4 * (s * (1 - s))[:, None] * w_via
        rot = _rotvec_to_rot(rotvec) @ R1
        t = np.linspace(0.0, duration, samples)
        q, w = ik.track(qf, lambda k: hands(pos[k], rot[k]), samples, t[1] - t[0], f"carry demo {d}")
        return q, t, pos, rot, w

    drawn = _each_demo(n_demos, "carry", draw)
    Q, T_all, BP, BR = ([r[i] for r in drawn] for i in range(4))
    worst = tuple(max(r[4][i] for r in drawn) for i in range(2))
    Q, T_all, BP, BR = np.array(Q), np.array(T_all), np.array(BP), np.array(BR)
    ee_pos, ee_rot = _frames_fk(model, Q, frames)
    return {"q": Q, "t": T_all, "q_target": qf, "names": np.array(robot.joint_names), "robot": np.array("baxter"),
            "task": np.array("carry"), "frame": np.array("base"), "box_pos": BP, "box_quat": rot_to_quat(BR),
            "grasp_pos": np.array([g[0] for g in grasps]), "grasp_quat": rot_to_quat(np.array([g[1] for g in grasps])),
            "ee_names": np.array(["left_gripper", "right_gripper"]), "ee_pos": ee_pos, "ee_quat": rot_to_quat(ee_rot),
            "ik_error": np.array(worst), "seed": np.array(seed)}


def _frames_fk(model, Q, frames, base=None):
    """Positions (D, T, F, 3) and rotations (D, T, F, 3, 3) of frames for joint demos Q (D, T, n)."""
    import pinocchio as pin
    data = model.createData()
    D, T = Q.shape[:2]
    P, R = np.empty((D, T, len(frames), 3)), np.empty((D, T, len(frames), 3, 3))
    for d in range(D):
        for t in range(T):
            pin.framesForwardKinematics(model, data, Q[d, t])
            for i, f in enumerate(frames):
                M = data.oMf[f]
                P[d, t, i], R[d, t, i] = M.translation, M.rotation
    return P, R


# -- reach (G1) -----------------------------------------------------------------------------------

#: the G1's standing posture [rad] (slightly bent knees, arms down at the sides), by joint
G1_STAND = {"left_hip_pitch_joint": -0.2, "left_knee_joint": 0.42, "left_ankle_pitch_joint": -0.22,
            "right_hip_pitch_joint": -0.2, "right_knee_joint": 0.42, "right_ankle_pitch_joint": -0.22,
            "left_shoulder_roll_joint": 0.25, "right_shoulder_roll_joint": -0.25,
            "left_elbow_joint": 0.6, "right_elbow_joint": 0.6}
G1_REACH = np.array([[0.36, 0.13, 0.30], [0.36, -0.13, 0.30]])   # [m] the hands' final positions (world)


def g1_floating():
    """The G1 with a free-flyer pelvis, its stand posture (7 + 29 values) with the soles' contact points on
    z = 0 and the feet's middle at x = y = 0, and the frame ids of the feet and hands."""
    import pinocchio as pin
    from lpvds.runtime.robot import robot_urdf
    model = pin.buildModelFromUrdf(str(robot_urdf("g1")), pin.JointModelFreeFlyer())
    q = pin.neutral(model)
    for joint, value in G1_STAND.items():
        q[model.joints[model.getJointId(joint)].idx_q] = value
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    feet = [model.getFrameId("left_ankle_roll_link"), model.getFrameId("right_ankle_roll_link")]
    points = np.concatenate([_points(data.oMf[f], G1_FOOT_POINTS) for f in feet])
    q[:2] -= 0.5 * (data.oMf[feet[0]].translation[:2] + data.oMf[feet[1]].translation[:2])
    q[2] -= points[:, 2].min()
    hands = [model.getFrameId("left_rubber_hand"), model.getFrameId("right_rubber_hand")]
    return model, q, feet, hands


def _points(M, points: np.ndarray) -> np.ndarray:
    """Points (k, 3) of a frame, in the world: M.rotation · p + M.translation."""
    return points @ M.rotation.T + M.translation


def support_polygon(model, q, feet) -> np.ndarray:
    """The support polygon's vertices (K, 2) [m], counter-clockwise: convex hull of the feet's contact points."""
    import pinocchio as pin
    from scipy.spatial import ConvexHull
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    pts = np.concatenate([_points(data.oMf[f], G1_FOOT_POINTS)[:, :2] for f in feet])
    return pts[ConvexHull(pts).vertices]


def inside_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Signed distance [m] of points (N, 2) inside a convex counter-clockwise polygon (K, 2): > 0 inside."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    edge = b - a
    normal = np.stack([-edge[:, 1], edge[:, 0]], 1) / np.linalg.norm(edge, axis=1, keepdims=True)   # inward
    return ((points[:, None, :] - a[None]) * normal[None]).sum(-1).min(axis=1)


def g1_com_margin(q: np.ndarray) -> np.ndarray:
    """For G1 joint states q (T, 29): the CoM's signed distance [m] inside the stand's support polygon,
    with the pelvis placed so that the left foot keeps its stand pose (feet fixed on the ground)."""
    import pinocchio as pin
    model, q_stand, feet, _ = g1_floating()
    data = model.createData()
    pin.framesForwardKinematics(model, data, q_stand)
    foot_world = data.oMf[feet[0]].copy()
    polygon = support_polygon(model, q_stand, feet)
    qf = q_stand.copy()
    out = np.empty(len(q))
    for k, qk in enumerate(np.atleast_2d(q)):
        qf[:7], qf[7:] = [0, 0, 0, 0, 0, 0, 1], qk
        pin.framesForwardKinematics(model, data, qf)
        base = foot_world * data.oMf[feet[0]].inverse()       # pelvis pose that puts the left foot back
        com = base.act(pin.centerOfMass(model, data, qf, False))
        out[k] = inside_polygon(com[None, :2], polygon)[0]
    return out


def reach_demos(n_demos: int = 6, seed: int = 0, samples: int = 250) -> dict:
    """The G1's whole-body squat-and-reach with its feet fixed and the CoM over the support polygon."""
    import pinocchio as pin
    model, q_stand, feet, hands = g1_floating()
    data = model.createData()
    pin.framesForwardKinematics(model, data, q_stand)
    feet_targets = [(data.oMf[f].translation.copy(), data.oMf[f].rotation.copy()) for f in feet]
    hands_stand = np.array([data.oMf[h].translation.copy() for h in hands])
    polygon = support_polygon(model, q_stand, feet)
    com_target = np.r_[polygon.mean(axis=0), 0.0]
    tasks = [Task("pose", feet[0]), Task("pose", feet[1]), Task("com"), Task("position", hands[0]),
             Task("position", hands[1])]
    ik = WholeBodyIK(model, tasks, q_stand, floating=True)
    qf, ep, er, _ = ik.solve_final(q_stand.copy(), feet_targets + [com_target, (G1_REACH[0], None),
                                                                    (G1_REACH[1], None)])
    if ep > ACCEPT_POS or er > ACCEPT_ROT:
        raise LPVDSError(f"demos reach: the final reach is unreachable ({ep:.3g} m, {er:.3g} rad)")
    ik.posture = 0.5 * (qf + q_stand)
    ik.posture[:7] = qf[:7]
    rng = np.random.default_rng(seed)

    def draw(d):
        starts = hands_stand + rng.uniform([-0.04, -0.04, -0.06], [0.10, 0.04, 0.10], (2, 3))
        vias = 0.5 * (starts + G1_REACH) + rng.uniform([0.0, -0.05, -0.05], [0.12, 0.05, 0.10], (2, 3))
        duration = rng.uniform(3.0, 5.0)
        s = min_jerk(samples)
        paths = [via_path(starts[i], vias[i], G1_REACH[i], s) for i in range(2)]
        t = np.linspace(0.0, duration, samples)
        q, w = ik.track(qf, lambda k: feet_targets + [com_target, (paths[0][k], None), (paths[1][k], None)],
                        samples, t[1] - t[0], f"reach demo {d}")
        return q, t, np.stack(paths, 1), w

    drawn = _each_demo(n_demos, "reach", draw)
    Q, T_all, HT = ([r[i] for r in drawn] for i in range(3))
    worst = tuple(max(r[3][i] for r in drawn) for i in range(2))
    Qf, T_all = np.array(Q), np.array(T_all)
    com = np.array([[pin.centerOfMass(model, data, qt, False).copy() for qt in qd] for qd in Qf])
    frames = hands + feet
    ee_pos, ee_rot = _frames_fk(model, Qf, frames)
    names = tuple(model.names[i] for i in range(2, model.njoints))
    return {"q": Qf[..., 7:], "t": T_all, "q_target": qf[7:], "names": np.array(names), "robot": np.array("g1"),
            "task": np.array("reach"), "frame": np.array("world"),
            "base_pos": Qf[..., :3], "base_quat": Qf[..., [6, 3, 4, 5]],   # Pinocchio stores x, y, z, w
            "com": com, "support_polygon": polygon, "com_target": com_target, "hand_targets": np.array(HT),
            "ee_names": np.array(["left_rubber_hand", "right_rubber_hand", "left_ankle_roll_link",
                                  "right_ankle_roll_link"]), "ee_pos": ee_pos, "ee_quat": rot_to_quat(ee_rot),
            "ik_error": np.array(worst), "seed": np.array(seed)}


def make_demos(task: str, robot: str, n_demos: int = 6, seed: int = 0, coordinates: str = "joints") -> dict:
    """The npz fields of ``lpvds demos TASK --robot ROBOT`` (adds dq by differentiation of q on t);
    coordinates "grasp" (carry only): in the grasp's coordinates (``grasp_coordinates``)."""
    if coordinates not in COORDINATES:
        raise LPVDSError(f"demos: --coordinates {coordinates!r}: one of {', '.join(COORDINATES)}")
    if coordinates == "grasp" and task != "carry":
        raise LPVDSError(f"demos: --coordinates grasp is for a task where two hands hold one object (carry), not {task}")
    if task not in TASKS:
        raise LPVDSError(f"demos: unknown task {task!r} (tasks: {', '.join(f'{k} (--robot {v})' for k, v in TASKS.items())})")
    if robot != TASKS[task]:
        raise LPVDSError(f"demos: task {task} is made for --robot {TASKS[task]}, not {robot!r}")
    if n_demos < 1:
        raise LPVDSError(f"demos: --demos must be ≥ 1, got {n_demos}")
    out = carry_demos(n_demos, seed) if task == "carry" else reach_demos(n_demos, seed)
    from lpvds.runtime.robot import load_robot
    limbs = load_robot(robot).limbs   # which joint belongs to which limb (the robot's registry)
    out["limb_names"] = np.array(list(limbs))
    limb_of = np.full(out["q"].shape[-1], -1)
    for i, idx in enumerate(limbs.values()):
        limb_of[idx] = i
    out["limb_of_joint"] = limb_of
    q, t = out["q"], out["t"]
    dq = np.stack([np.gradient(q[d], t[d], axis=0, edge_order=2) for d in range(len(q))])
    dq[:, [0, -1]] = 0.0     # the minimum-jerk paths start and end at rest
    out["dq"] = dq
    return grasp_coordinates(out) if coordinates == "grasp" else out


#: the coordinates ``lpvds demos`` writes: every joint, or the grasp's (carry: two hands hold one box)
COORDINATES = ("joints", "grasp")
#: carry's chain: the leader hand, then the follower's (the follower's joints the grasp determines)
CARRY_CHAIN = ("right arm", "left arm")


def grasp_coordinates(fields: dict) -> dict:
    """Carry's fields in the grasp's coordinates (``runtime.chain.grasp_fields``, the right hand leading):
    q, dq, q_target, names and limb_of_joint of the chain's free joints, the chain's fields and every
    joint's demos as q_joints (D, T, 14) [rad]."""
    from lpvds.runtime.chain import grasp_fields
    from lpvds.runtime.robot import load_robot
    robot = load_robot(str(fields["robot"]))
    grasp = grasp_fields(robot, fields["q"], fields["dq"], fields["q_target"], CARRY_CHAIN, "demos carry")
    keep = [robot.joint_names.index(str(j)) for j in grasp["names"]]
    out = {k: v for k, v in fields.items() if k not in ("q", "dq", "q_target", "names", "limb_of_joint")}
    return {**out, **grasp, "limb_of_joint": fields["limb_of_joint"][keep]}


def relative_pose(pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The right hand's pose in the left hand's frame, from ee_pos (..., 2, 3), ee_quat (..., 2, 4):
    positions (..., 3) [m] and rotations (..., 3, 3)."""
    R = quat_to_rot(quat)
    RL, RR = R[..., 0, :, :], R[..., 1, :, :]
    dp = np.einsum("...ji,...j->...i", RL, pos[..., 1, :] - pos[..., 0, :])
    return dp, np.swapaxes(RL, -1, -2) @ RR


def relative_drift(pos: np.ndarray, quat: np.ndarray, ref: tuple | None = None) -> tuple[float, float]:
    """Largest change [m], [rad] of the hands' relative pose along samples (..., 2, 3/4) from ``ref``
    (a (dp, R) pair; default the first sample's)."""
    dp, R = relative_pose(pos, quat)
    dp, R = dp.reshape(-1, 3), R.reshape(-1, 3, 3)
    p0, R0 = ref if ref is not None else (dp[0], R[0])
    return float(np.linalg.norm(dp - p0, axis=1).max()), float(_rot_angle(R0[None], R).max())


def write_demos(task: str, robot: str, out, n_demos: int = 6, seed: int = 0, coordinates: str = "joints") -> dict:
    """Make the demos and write them atomically to ``out`` (.npz, loadable by ``lpvds learn``).
    Returns a summary: n, demos, samples, durations [s], IK error [m, rad], and the task's checks
    (carry: the hands' relative pose drift [m, rad]; reach: the CoM's smallest margin inside the
    support polygon [m])."""
    from pathlib import Path
    out = Path(out)
    if out.suffix.lower() != ".npz":
        raise LPVDSError(f"--out {out}: the demos are written as .npz")
    if not out.parent.is_dir():
        raise LPVDSError(f"--out {out}: folder {out.parent} does not exist")
    fields = make_demos(task, robot, n_demos, seed, coordinates)
    with atomic_file(out) as fh:
        np.savez_compressed(fh, **fields)
    summary = {"task": task, "robot": robot, "coordinates": coordinates, "names": [str(j) for j in fields["names"]],
               "n": int(fields["q"].shape[-1]), "demos": int(len(fields["q"])),
               "samples": int(fields["q"].shape[1]), "durations_s": [float(t[-1]) for t in fields["t"]],
               "ik_error": [float(v) for v in fields["ik_error"]], "out": str(out)}
    if task == "carry":
        ref = relative_pose(fields["ee_pos"][0, -1], fields["ee_quat"][0, -1])
        summary["relative_drift"] = list(relative_drift(fields["ee_pos"], fields["ee_quat"], ref))
    else:
        summary["com_margin_m"] = float(inside_polygon(fields["com"].reshape(-1, 3)[:, :2],
                                                       fields["support_polygon"]).min())
    return summary
