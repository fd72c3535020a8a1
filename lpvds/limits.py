"""Joint limits of the data's robot: the ones given, the Franka Panda's (known without Pinocchio),
or none. Other robots' limits are read from their URDF by ``lpvds.runtime.robot.load_robot``."""

from __future__ import annotations

import numpy as np

from lpvds.errors import DataError

#: Franka Panda joint limits [rad] (the URDF of example-robot-data), applied with robot="panda"
PANDA_Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
PANDA_Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])

#: the note when no limits are given
NO_LIMITS = ("joint limits: none applied (give --robot panda|NAME|URDF, or q_min/q_max, to detect joints "
             "resting on a limit)")


def joint_limits(n: int, *, q_min=None, q_max=None, robot: str | None = None, source: str = "<arrays>"):
    """(q_min, q_max, note), each limit (n,) [rad], for n joints: the given arrays, the Panda's for robot="panda", or
    (None, None, NO_LIMITS). Raises DataError when they do not fit the data."""
    if q_min is None and q_max is None:
        if robot is None or str(robot).lower() == "none":
            return None, None, NO_LIMITS
        if str(robot).lower() != "panda":
            raise DataError(f"{source}: robot {robot!r}: give its limits as q_min/q_max (runtime.robot.load_robot "
                            f"reads them from a URDF); only 'panda' is known without Pinocchio")
        q_min, q_max, robot = PANDA_Q_MIN, PANDA_Q_MAX, "panda"
    if q_min is None or q_max is None:
        raise DataError(f"{source}: joint limits: give both q_min and q_max")
    q_min, q_max = np.asarray(q_min, dtype=float).reshape(-1), np.asarray(q_max, dtype=float).reshape(-1)
    who = f"the {robot}'s" if robot else "the given"
    if q_min.shape != (n,) or q_max.shape != (n,):
        raise DataError(f"{source}: field 'x': {n} joints, but {who} joint limits are for {q_min.size}")
    if not (np.all(np.isfinite(q_min)) and np.all(np.isfinite(q_max)) and np.all(q_min < q_max)):
        raise DataError(f"{source}: joint limits: need finite q_min < q_max for every joint")
    rng = ", ".join(f"[{a:.4g}, {b:.4g}]" for a, b in zip(q_min, q_max))
    return q_min, q_max, f"joint limits: {who} ({rng} rad)"
