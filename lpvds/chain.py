"""A closed kinematic chain: two hands holding one object, learned in the grasp's own coordinates.

When both hands of a robot hold one rigid object, the joints are not free: the follower hand's pose
is the leader hand's pose times the grasp (the follower's pose in the leader's frame, constant). A DS
learned on all the joints does not know that, and its rollouts drift off the grasp (on Baxter's
carry 5-100 mm, with any layout). In the grasp's coordinates the constraint is exact by
construction: the state is the leader arm's joints and the follower joints the grasp leaves free
(a 7-joint arm holding a 6-D pose has one); the follower's other joints follow from the grasp by
inverse kinematics (``runtime.chain.ClosedChain``, Pinocchio). The DS, its certificate and every
tool that reads data or models work on the state unchanged; only the robot's side (simulate, the
runtime) maps it to all the joints.

This module is the chain's description (``ChainSpec``): plain data, no kinematics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lpvds.errors import DataError

#: the npz fields of a chain (``lpvds demos carry --coordinates grasp`` writes them)
FIELDS = ("chain_joints", "chain_q_target", "chain_frames", "chain_follower", "chain_grasp_pos", "chain_grasp_quat")


@dataclass(frozen=True)
class ChainSpec:
    """joints: the robot's joints the chain moves, in its order (names, length N); q_target (N,) [rad]: the
    attractor over all of them; frames: (leader, follower) hand frames; follower: the follower joints the
    grasp determines (names, 6); grasp_pos (3,) [m], grasp_quat (4,) (w, x, y, z): the follower hand's pose
    in the leader hand's frame. The state's coordinates are ``joints`` less ``follower``, in order."""

    robot: str
    joints: tuple[str, ...]
    q_target: np.ndarray
    frames: tuple[str, str]
    follower: tuple[str, ...]
    grasp_pos: np.ndarray
    grasp_quat: np.ndarray

    @property
    def state(self) -> tuple[str, ...]:
        """The learned coordinates' names: the joints the grasp leaves free."""
        return tuple(j for j in self.joints if j not in self.follower)

    def to_dict(self) -> dict:
        """JSON-ready (a model's provenance keeps it)."""
        return {"robot": self.robot, "joints": list(self.joints), "q_target": np.asarray(self.q_target, float).tolist(),
                "frames": list(self.frames), "follower": list(self.follower),
                "grasp_pos": np.asarray(self.grasp_pos, float).tolist(),
                "grasp_quat": np.asarray(self.grasp_quat, float).tolist()}

    @classmethod
    def from_dict(cls, d: dict, source: str = "<chain>") -> "ChainSpec":
        """The inverse of ``to_dict``; DataError naming ``source`` and the field when it is not a chain."""
        try:
            spec = cls(str(d["robot"]), tuple(str(j) for j in d["joints"]), np.asarray(d["q_target"], float),
                       (str(d["frames"][0]), str(d["frames"][1])), tuple(str(j) for j in d["follower"]),
                       np.asarray(d["grasp_pos"], float), np.asarray(d["grasp_quat"], float))
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise DataError(f"{source}: not a closed chain ({type(e).__name__}: {e})") from None
        spec.validate(source)
        return spec

    def validate(self, source: str, names: tuple[str, ...] | None = None, target: np.ndarray | None = None) -> None:
        """DataError naming ``source`` and the field unless the chain is consistent (and its free joints
        are ``names``, its attractor's free joints ``target`` (n,), when given)."""
        def bad(field, why):
            raise DataError(f"{source}: field '{field}': {why}")
        if len(set(self.joints)) != len(self.joints) or not self.joints:
            bad("chain_joints", "joint names, each once")
        if self.q_target.shape != (len(self.joints),) or not np.all(np.isfinite(self.q_target)):
            bad("chain_q_target", f"{len(self.joints)} finite angles [rad], one per chain joint")
        if len(self.frames) != 2 or self.frames[0] == self.frames[1]:
            bad("chain_frames", "two different hand frames (leader, follower)")
        if len(self.follower) != 6 or not set(self.follower) <= set(self.joints):
            bad("chain_follower", "the 6 chain joints the grasp determines")
        if self.grasp_pos.shape != (3,) or not np.all(np.isfinite(self.grasp_pos)):
            bad("chain_grasp_pos", "a finite position (3,) [m]")
        if self.grasp_quat.shape != (4,) or not abs(float(np.linalg.norm(self.grasp_quat)) - 1.0) < 1e-6:
            bad("chain_grasp_quat", "a unit quaternion (w, x, y, z)")
        if names is not None and tuple(names) != self.state:
            bad("names", f"the chain's free joints {list(self.state)}, got {list(names)}")
        if target is not None:
            free = [self.joints.index(j) for j in self.state]
            if not np.allclose(self.q_target[free], target, atol=1e-9):
                bad("q_target", "the chain's attractor on its free joints (chain_q_target)")

    @classmethod
    def from_npz(cls, arrays: dict, source: str) -> "ChainSpec | None":
        """The chain an npz's fields (``FIELDS``) describe; None when it has none; DataError when some
        are missing or wrong."""
        present = [k for k in FIELDS if k in arrays]
        if not present:
            return None
        if len(present) < len(FIELDS):
            raise DataError(f"{source}: field '{next(k for k in FIELDS if k not in arrays)}': a closed chain needs "
                            f"all of {', '.join(FIELDS)}")
        robot = arrays.get("robot")
        if robot is None or robot.dtype.kind != "U" or robot.size != 1:
            raise DataError(f"{source}: field 'robot': a closed chain names its robot")
        a = {k: arrays[k] for k in FIELDS}
        for k in ("chain_joints", "chain_frames", "chain_follower"):
            if a[k].dtype.kind != "U" or a[k].ndim != 1:
                raise DataError(f"{source}: field '{k}': names (strings), got {a[k].dtype} {a[k].shape}")
        return cls.from_dict({"robot": str(robot), "joints": a["chain_joints"], "q_target": a["chain_q_target"],
                              "frames": a["chain_frames"], "follower": a["chain_follower"],
                              "grasp_pos": a["chain_grasp_pos"], "grasp_quat": a["chain_grasp_quat"]}, source)

    def npz_fields(self) -> dict:
        """The npz fields of ``FIELDS``."""
        return {"chain_joints": np.array(self.joints), "chain_q_target": np.asarray(self.q_target, float),
                "chain_frames": np.array(self.frames), "chain_follower": np.array(self.follower),
                "chain_grasp_pos": np.asarray(self.grasp_pos, float), "chain_grasp_quat": np.asarray(self.grasp_quat, float)}
