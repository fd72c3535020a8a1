"""The Franka Panda from example-robot-data's URDF (found through the installed package)."""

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


def panda_urdf() -> Path:
    """Path of panda.urdf inside the installed example-robot-data (a cmeel package)."""
    import pinocchio as pin
    prefix = Path(pin.__file__).resolve()
    while prefix.name != "cmeel.prefix" and prefix != prefix.parent:
        prefix = prefix.parent
    path = prefix / "share" / "example-robot-data" / "robots" / "panda_description" / "urdf" / "panda.urdf"
    if not path.is_file():
        raise LPVDSError(f"panda.urdf not found at {path}: install example-robot-data (pip install example-robot-data)")
    return path


@dataclass
class Panda:
    """Pinocchio model of the 7 arm joints (fingers locked), with its limits.

    q_min, q_max [rad], v_max [rad/s], tau_max [N·m]: shape (7,); ee: frame id of panda_hand_tcp."""

    model: object
    data: object
    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    tau_max: np.ndarray
    ee: int
    urdf: Path

    def ee_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (T, 3) [m] and rotation matrices (T, 3, 3) of the TCP for joint states (T, 7)."""
        import pinocchio as pin
        q = np.atleast_2d(q)
        pos, rot = np.empty((len(q), 3)), np.empty((len(q), 3, 3))
        for k, qk in enumerate(q):
            pin.framesForwardKinematics(self.model, self.data, qk)
            M = self.data.oMf[self.ee]
            pos[k], rot[k] = M.translation, M.rotation
        return pos, rot


def load_panda(armature: float = ARMATURE) -> Panda:
    import pinocchio as pin
    urdf = panda_urdf()
    full = pin.buildModelFromUrdf(str(urdf))
    fingers = [full.getJointId(n) for n in ("panda_finger_joint1", "panda_finger_joint2")]
    model = pin.buildReducedModel(full, fingers, pin.neutral(full))
    model.armature[:] = armature
    return Panda(model, model.createData(), model.lowerPositionLimit.copy(), model.upperPositionLimit.copy(),
                 model.velocityLimit.copy(), model.effortLimit.copy(), model.getFrameId("panda_hand_tcp"), urdf)
