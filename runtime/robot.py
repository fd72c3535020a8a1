"""Robot models through Pinocchio: the Franka Panda from example-robot-data's URDF (found through the
installed package), and any fixed-base arm from a URDF (``load_robot``: a path, or the name of an
arm that example-robot-data ships: panda, ur5, xarm7), with the joint limits the URDF declares."""

from __future__ import annotations

from dataclasses import dataclass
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
}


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

    @property
    def nq(self) -> int:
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
               armature: float = ARMATURE) -> Robot:
    """A fixed-base arm from a URDF file, or by name (``ROBOTS``: panda, ur5, xarm7).

    ee: end-effector frame (default: the named robot's, or the URDF's last frame); lock: joints
    fixed at their neutral value (default: the named robot's grippers, none for a URDF file).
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
    lock = lock_default if lock is None else lock
    ids = []
    for joint in lock:
        if not full.existJointName(joint):
            raise LPVDSError(f"{urdf}: no joint {joint!r} to lock")
        ids.append(full.getJointId(joint))
    model = pin.buildReducedModel(full, ids, pin.neutral(full)) if ids else full
    if model.nq != model.nv or model.nq == 0:
        raise LPVDSError(f"{urdf}: {model.nq} configuration values for {model.nv} joint velocities: only arms "
                         f"with one angle per joint (revolute or prismatic, no continuous joints) are supported")
    ee = ee or ee_default or model.frames[len(model.frames) - 1].name
    if not model.existFrame(ee):
        raise LPVDSError(f"{urdf}: no frame {ee!r} for the end effector")
    model.armature[:] = armature
    cls = Panda if name == "panda" else Robot
    return cls(model, model.createData(), model.lowerPositionLimit.copy(), model.upperPositionLimit.copy(),
               model.velocityLimit.copy(), model.effortLimit.copy(), model.getFrameId(ee), urdf, name,
               tuple(model.names[i] for i in range(1, model.njoints)))


def load_panda(armature: float = ARMATURE) -> Panda:
    import pinocchio as pin
    urdf = panda_urdf()
    full = pin.buildModelFromUrdf(str(urdf))
    fingers = [full.getJointId(n) for n in ("panda_finger_joint1", "panda_finger_joint2")]
    model = pin.buildReducedModel(full, fingers, pin.neutral(full))
    model.armature[:] = armature
    return Panda(model, model.createData(), model.lowerPositionLimit.copy(), model.upperPositionLimit.copy(),
                 model.velocityLimit.copy(), model.effortLimit.copy(), model.getFrameId("panda_hand_tcp"), urdf,
                 "panda", tuple(model.names[i] for i in range(1, model.njoints)))
