"""Robot models through Pinocchio: the Franka Panda from example-robot-data's URDF (found through the
installed package), and any fixed-base robot from a URDF (``load_robot``: a path, or the name of a
robot that example-robot-data ships: the arms panda, ur5, xarm7; the multi-limb baxter (two arms),
g1 and talos (humanoids, pelvis fixed)), with the joint limits the URDF declares, its limbs and their
end effectors, and joint impedance gains."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lpvds.errors import LPVDSError

#: libfranka's joint impedance gains [N·m/rad], [N·m·s/rad]
STIFFNESS = np.array([600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0])
DAMPING = np.array([50.0, 50.0, 50.0, 50.0, 30.0, 25.0, 15.0])
#: rotor inertia added to every joint [kg·m²]: the URDF has none, and without it joint 7 (link
#: inertia ≈ 0.005) is unstable in a 1 kHz zero-order-hold loop with D = 15 (dt·D/M > 2)
ARMATURE = 0.1


#: arms of example-robot-data 6.0.0 by name: (URDF below its robots/ folder, end-effector frame, joints locked)
ROBOTS = {
    "panda": ("panda_description/urdf/panda.urdf", "panda_hand_tcp", ("panda_finger_joint1", "panda_finger_joint2")),
    "ur5": ("ur_description/urdf/ur5_joint_limited_robot.urdf", "tool0", ()),   # every joint ±π
    "xarm7": ("xarm_description/urdf/xarm7.urdf", "link_eef", ()),
    # multi-limb robots (fixed base: Baxter's pedestal, the humanoids' pelvis / base_link)
    "baxter": ("baxter_description/urdf/baxter.urdf", "left_gripper",
               ("head_pan", "l_gripper_l_finger_joint", "l_gripper_r_finger_joint", "r_gripper_l_finger_joint",
                "r_gripper_r_finger_joint")),
    "g1": ("g1_description/urdf/g1_29dof_rev_1_0.urdf", "right_rubber_hand", ()),
    "talos": ("talos_data/robots/talos_reduced.urdf", "gripper_left_base_link",
              ("gripper_left_joint", "gripper_right_joint", "head_1_joint", "head_2_joint")),
}

#: the limbs of the multi-limb robots: (limb, joint-name prefixes, end-effector frame) in display order;
#: a joint belongs to the first limb one of whose prefixes starts its name
LIMBS = {
    "baxter": (("left arm", ("left_",), "left_gripper"), ("right arm", ("right_",), "right_gripper")),
    "g1": (("left leg", ("left_hip", "left_knee", "left_ankle"), "left_ankle_roll_link"),
           ("right leg", ("right_hip", "right_knee", "right_ankle"), "right_ankle_roll_link"),
           ("waist", ("waist_",), "torso_link"),
           ("left arm", ("left_shoulder", "left_elbow", "left_wrist"), "left_rubber_hand"),
           ("right arm", ("right_shoulder", "right_elbow", "right_wrist"), "right_rubber_hand")),
    "talos": (("left leg", ("leg_left_",), "left_sole_link"), ("right leg", ("leg_right_",), "right_sole_link"),
              ("torso", ("torso_",), "torso_2_link"), ("left arm", ("arm_left_",), "gripper_left_base_link"),
              ("right arm", ("arm_right_",), "gripper_right_base_link")),
}
#: natural frequency [rad/s] of the joint impedance of robots without libfranka's gains: K_i = M̄_ii ω²,
#: D_i = 2 M̄_ii ω (critically damped on each joint's lightest effective inertia M̄_ii, armature included;
#: see ``impedance_gains``)
IMPEDANCE_OMEGA = 30.0
#: [1/s] the reactive mode's velocity-error decay rate λ: computed torque, q̈ = λ (q̇_d − q̇), on every
#: robot (4ω: the bandwidth 2D/M̄ of the diagonal velocity gain it replaced)
REACTIVE_RATE = 4.0 * IMPEDANCE_OMEGA
#: postures (the middle of the limits and this many more, uniform in the limits, seed 0) over which the
#: gains are chosen and their 1 kHz loops checked
GAIN_POSTURES = 64


def _closed_loop_radii(M: np.ndarray, K: np.ndarray, D: np.ndarray, dt: float) -> tuple[float, float]:
    """Spectral radii of the two 1 kHz loops of ``runtime.simulation`` linearised at joint-space inertia M
    (semi-implicit Euler over dt, zero-order hold): plan mode (q̈ = M⁻¹(−K q − D q̇)) and reactive mode
    (computed-torque velocity tracking, q̈ = λ (q̇_d − q̇): |1 − λ dt| at every posture). Below 1: the
    discrete loop is stable there."""
    n = len(K)
    Minv = np.linalg.inv(M)
    Av = np.hstack([-dt * Minv * K, np.eye(n) - dt * Minv * D])          # v+ = v + dt q̈(q, v)
    Aq = np.hstack([np.eye(n), np.zeros((n, n))]) + dt * Av              # q+ = q + dt v+
    plan = float(np.abs(np.linalg.eigvals(np.vstack([Aq, Av]))).max())
    reactive = abs(1.0 - dt * REACTIVE_RATE)
    return plan, reactive


def impedance_gains(model, data, q_min: np.ndarray, q_max: np.ndarray, *, omega: float = IMPEDANCE_OMEGA,
                    dt: float = 1e-3, postures: int = GAIN_POSTURES, seed: int = 0) -> dict:
    """Joint impedance gains of a robot without libfranka's, and the check that its 1 kHz loops are stable.

    M̄_ii: the smallest diagonal entry of the joint-space inertia M(q) (CRBA, armature included) over
    the middle of the limits and ``postures`` configurations drawn uniformly inside them; then
    K_i = M̄_ii ω² [N·m/rad], D_i = 2 M̄_ii ω [N·m·s/rad]: each joint critically damped at ω where it is
    lightest, so that no posture makes it stiffer than ω. The two loops of ``runtime.simulation``
    (plan: K, D; reactive: computed torque on the velocity error), linearised at every one of those postures, must
    have spectral radius < 1 at dt; if one does not, ω is lowered by 20 % until they do.
    q_min, q_max (nq,) [rad]; omega [rad/s]; dt [s].
    Returns {stiffness, damping, omega, postures, rho_plan, rho_reactive} (the largest radii)."""
    import pinocchio as pin
    lo, hi = np.asarray(q_min, float), np.asarray(q_max, float)
    rng = np.random.default_rng(seed)
    Q = [np.clip(np.zeros(len(lo)), lo, hi)] + [rng.uniform(lo, hi) for _ in range(postures)]
    Ms = [pin.crba(model, data, q).copy() for q in Q]
    for M in Ms:
        M[np.tril_indices(len(M), -1)] = M.T[np.tril_indices(len(M), -1)]   # CRBA fills the upper triangle
    m_bar = np.min([np.diag(M) for M in Ms], axis=0)
    while True:
        K, D = m_bar * omega ** 2, 2.0 * m_bar * omega
        radii = np.array([_closed_loop_radii(M, K, D, dt) for M in Ms])
        if radii.max() < 1.0 or omega < 1.0:
            break
        omega *= 0.8
    return {"stiffness": K, "damping": D, "omega": float(omega), "postures": len(Q),
            "rho_plan": float(radii[:, 0].max()), "rho_reactive": float(radii[:, 1].max())}


def robots_dir() -> Path:
    """The robots/ folder of the installed example-robot-data (a cmeel package)."""
    import pinocchio as pin
    prefix = Path(pin.__file__).resolve()
    while prefix.name != "cmeel.prefix" and prefix != prefix.parent:
        prefix = prefix.parent
    return prefix / "share" / "example-robot-data" / "robots"


def robot_urdf(name: str) -> Path:
    """Path of a named arm's URDF (see ``ROBOTS``) inside the installed example-robot-data."""
    if name not in ROBOTS:
        raise LPVDSError(f"unknown robot {name!r}: give a URDF file or one of {', '.join(ROBOTS)}")
    path = robots_dir() / ROBOTS[name][0]
    if not path.is_file():
        raise LPVDSError(f"{Path(ROBOTS[name][0]).name} not found at {path}: install example-robot-data "
                         f"(pip install example-robot-data)")
    return path


def panda_urdf() -> Path:
    """Path of panda.urdf inside the installed example-robot-data (a cmeel package)."""
    return robot_urdf("panda")


@dataclass
class Robot:
    """Pinocchio model of a fixed-base arm's joints, with the limits its URDF declares.

    q_min, q_max [rad], v_max [rad/s], tau_max [N·m]: shape (nq,); ee: frame id of the end effector;
    name: the robot's name (or the URDF's stem); joint_names: the model's joints in q order."""

    model: object
    data: object
    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    tau_max: np.ndarray
    ee: int
    urdf: Path
    name: str = ""
    joint_names: tuple[str, ...] = ()
    #: joint impedance gains [N·m/rad], [N·m·s/rad] (nq,); None: libfranka's (STIFFNESS, DAMPING)
    stiffness: np.ndarray | None = None
    damping: np.ndarray | None = None
    #: end-effector frame ids by limb name (multi-limb robots; else empty) and each limb's joints (q indices)
    ees: dict = field(default_factory=dict)
    limbs: dict = field(default_factory=dict)
    #: the full model's configuration the locked joints are held at
    q_reference: np.ndarray | None = None
    #: how the gains were chosen (``impedance_gains``: omega, postures, rho_plan, rho_reactive); {}: libfranka's
    gains: dict = field(default_factory=dict)

    @property
    def nq(self) -> int:
        """The number of joints driven (the configuration's dimension)."""
        return int(self.model.nq)

    def ee_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (T, 3) [m] and rotation matrices (T, 3, 3) of the TCP for joint states (T, nq)."""
        import pinocchio as pin
        q = np.atleast_2d(q)
        pos, rot = np.empty((len(q), 3)), np.empty((len(q), 3, 3))
        for k, qk in enumerate(q):
            pin.framesForwardKinematics(self.model, self.data, qk)
            M = self.data.oMf[self.ee]
            pos[k], rot[k] = M.translation, M.rotation
        return pos, rot


@dataclass
class Panda(Robot):
    """Pinocchio model of the Panda's 7 arm joints (fingers locked), with its limits.

    q_min, q_max [rad], v_max [rad/s], tau_max [N·m]: shape (7,); ee: frame id of panda_hand_tcp."""


def load_robot(robot: str | Path, *, ee: str | None = None, lock: tuple[str, ...] | None = None,
               armature: float = ARMATURE, joints: tuple[str, ...] | None = None,
               reference: np.ndarray | dict | None = None) -> Robot:
    """A fixed-base robot from a URDF file, or by name (``ROBOTS``: panda, ur5, xarm7, and the
    multi-limb baxter, g1, talos; humanoids with their pelvis / base link fixed in the world).

    ee: end-effector frame (default: the named robot's, or the URDF's last frame); lock: joints
    fixed at their reference value (default: the named robot's grippers and heads, none for a URDF
    file); joints: the joints to keep, in the model's order (every other joint is locked; overrides
    ``lock``); reference: the full model's configuration the locked joints are held at (nq of the
    URDF, or a dict joint name -> value [rad]; default: the neutral one, clipped into the limits).
    Gains: the Panda keeps libfranka's (``STIFFNESS``, ``DAMPING``); any other robot gets
    K_i = M̄_ii ω², D_i = 2 M̄_ii ω with ω = ``IMPEDANCE_OMEGA`` and M̄_ii the smallest diagonal entry of
    the joint-space inertia (armature included) over postures in the limits, checked stable at 1 kHz
    (``impedance_gains``; ``Robot.gains`` says what was found). Armature: ``armature`` [kg·m²] on every
    joint, or the URDF's own where larger.
    Raises LPVDSError for an unknown name, a missing or unreadable file, or a model whose
    configuration is not one angle per joint (continuous or floating joints)."""
    import pinocchio as pin
    name = str(robot)
    if name in ROBOTS:
        urdf, ee_default, lock_default = robot_urdf(name), ROBOTS[name][1], ROBOTS[name][2]
    else:
        urdf, ee_default, lock_default = Path(robot), None, ()
        if not urdf.is_file():
            raise LPVDSError(f"robot {name!r}: no such URDF file (or give one of {', '.join(ROBOTS)})")
        name = urdf.stem
    try:
        full = pin.buildModelFromUrdf(str(urdf))
    except (RuntimeError, ValueError) as e:
        raise LPVDSError(f"{urdf}: not a URDF Pinocchio can read ({e})") from None
    q_ref = np.clip(pin.neutral(full), full.lowerPositionLimit, full.upperPositionLimit)
    if isinstance(reference, dict):
        for joint, value in reference.items():
            if not full.existJointName(joint):
                raise LPVDSError(f"{urdf}: no joint {joint!r} in the reference posture")
            q_ref[full.joints[full.getJointId(joint)].idx_q] = float(value)
    elif reference is not None:
        q_ref = np.asarray(reference, dtype=float).reshape(full.nq)
    lock = lock_default if lock is None else lock
    if joints is not None:
        unknown = [j for j in joints if not full.existJointName(j)]
        if unknown:
            raise LPVDSError(f"{urdf}: no joint {unknown[0]!r} (joints: {', '.join(full.names[1:])})")
        lock = tuple(full.names[i] for i in range(1, full.njoints) if full.names[i] not in joints)
    ids = []
    for joint in lock:
        if not full.existJointName(joint):
            raise LPVDSError(f"{urdf}: no joint {joint!r} to lock")
        ids.append(full.getJointId(joint))
    model = pin.buildReducedModel(full, ids, q_ref) if ids else full
    if model.nq != model.nv or model.nq == 0:
        raise LPVDSError(f"{urdf}: {model.nq} configuration values for {model.nv} joint velocities: only arms "
                         f"with one angle per joint (revolute or prismatic, no continuous joints) are supported")
    names = tuple(model.names[i] for i in range(1, model.njoints))
    for what, lim in (("effort", model.effortLimit), ("velocity", model.velocityLimit)):
        bad = [names[k] for k in range(model.nv) if not (np.isfinite(lim[k]) and lim[k] > 0)]
        if bad:   # the loop clips torques and velocities to them: 0 would hold the joint still
            raise LPVDSError(f"{urdf}: joint {bad[0]!r} declares no {what} limit (<limit {what}=\"...\"> must be > 0)")
    bad = [names[k] for k in range(model.nq)
           if not (np.isfinite(model.lowerPositionLimit[k]) and model.lowerPositionLimit[k] < model.upperPositionLimit[k])]
    if bad:
        raise LPVDSError(f"{urdf}: joint {bad[0]!r} declares no position limits (<limit lower=... upper=...>)")
    if joints is not None and tuple(joints) != names:
        raise LPVDSError(f"{urdf}: give the joints in the model's order ({', '.join(names)})")
    ee = ee or ee_default or model.frames[len(model.frames) - 1].name
    if not model.existFrame(ee):
        raise LPVDSError(f"{urdf}: no frame {ee!r} for the end effector")
    model.armature[:] = np.maximum(model.armature, armature)   # the URDF's own rotor inertia, if it has one
    data = model.createData()
    limbs, ees = {}, {}
    for limb, prefixes, frame in LIMBS.get(name, ()):
        idx = [k for k, j in enumerate(names) if j.startswith(prefixes)]
        if idx and model.existFrame(frame):
            limbs[limb], ees[limb] = idx, model.getFrameId(frame)
    if not limbs:
        limbs, ees = {"arm": list(range(len(names)))}, {"arm": model.getFrameId(ee)}
    stiffness = damping = None
    gains = {}
    if name != "panda":
        gains = impedance_gains(model, data, model.lowerPositionLimit, model.upperPositionLimit)
        stiffness, damping = gains["stiffness"], gains["damping"]
    cls = Panda if name == "panda" else Robot
    return cls(model, data, model.lowerPositionLimit.copy(), model.upperPositionLimit.copy(),
               model.velocityLimit.copy(), model.effortLimit.copy(), model.getFrameId(ee), urdf, name, names,
               stiffness, damping, ees, limbs, q_ref, gains)


def load_panda(armature: float = ARMATURE) -> Panda:
    """The Franka Panda's 7 arm joints (fingers locked), TCP panda_hand_tcp; armature [kg·m²] per joint."""
    import pinocchio as pin
    urdf = panda_urdf()
    full = pin.buildModelFromUrdf(str(urdf))
    fingers = [full.getJointId(n) for n in ("panda_finger_joint1", "panda_finger_joint2")]
    model = pin.buildReducedModel(full, fingers, pin.neutral(full))
    model.armature[:] = armature
    return Panda(model, model.createData(), model.lowerPositionLimit.copy(), model.upperPositionLimit.copy(),
                 model.velocityLimit.copy(), model.effortLimit.copy(), model.getFrameId("panda_hand_tcp"), urdf,
                 "panda", tuple(model.names[i] for i in range(1, model.njoints)))


def robot_for(name: str | Path, n: int, names: tuple[str, ...] = (), what: str = "the model") -> Robot:
    """The robot that drives an n-D model whose coordinates are ``names``: ``panda`` (7 joints), a
    name of ``ROBOTS`` or a URDF file. When the names are joints of the robot other than its default
    set, those joints are kept in the model's order and every other one is locked at the reference
    posture (``load_robot(joints=...)``). Raises LPVDSError when the dimensions do not match."""
    if str(name) == "panda":
        if n != 7:
            raise LPVDSError(f"{what} is a {n}-D model; the simulated Panda has 7 joints")
        return load_panda()
    robot = load_robot(name)
    names = tuple(names)
    if len(names) == n and names != robot.joint_names:
        import pinocchio as pin
        full = pin.buildModelFromUrdf(str(robot.urdf))
        if all(full.existJointName(j) for j in names):
            robot = load_robot(name, joints=names)
    if robot.nq != n:
        raise LPVDSError(f"{what} is a {n}-D model; the simulated {robot.name} has {robot.nq} joints "
                         f"({', '.join(robot.joint_names)})")
    return robot
