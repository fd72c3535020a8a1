"""Rerun logging of a simulated multi-limb robot (Baxter, G1, Talos, any URDF of ``load_robot``).

Entities (blueprint ``blueprint(robot)``: the whole robot in task space, then one tab per limb with
its end effector's paths in 3-D and its joints' time series):
  world/robot/...                      the robot's visual meshes (URDF), moving (every joint the model covers)
  world/paths/{limb}/{demos,ds,robot}  the limb's end-effector path: red demos, blue DS plan, black robot
  joints/{limb}/{joint}/{demos,ds,robot}   joint angles [rad]
  control/torque [N·m], control/tracking_error [rad]
  control/relative/{position_mm,angle_deg}   (two-arm robots) the drift of the hands' relative pose
Paths are in the URDF's root-link frame (Pinocchio's fixed-base forward kinematics).
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

import numpy as np

from runtime.viz import BLACK, BLUE, GREY, RED, TIMELINE, _series

os.environ.setdefault("TELEMETRY_ENABLED", "false")


def _slug(limb: str) -> str:
    return re.sub(r"\W+", "_", limb).strip("_")


def blueprint(robot):
    """The whole robot in task space beside one tab per limb (its end-effector paths, its joints)."""
    import rerun.blueprint as rrb
    tabs = []
    for limb, idx in robot.limbs.items():
        s = _slug(limb)
        joints = rrb.Grid(*[rrb.TimeSeriesView(origin=f"joints/{s}/{robot.joint_names[k]}",
                                               name=f"{robot.joint_names[k]} [rad]",
                                               plot_legend=rrb.PlotLegend(visible=False)) for k in idx], grid_columns=2)
        tabs.append(rrb.Vertical(rrb.Spatial3DView(origin="world", name=f"{limb}: end-effector paths",
                                                   contents=["+ world/robot/**", f"+ world/paths/{s}/**"]),
                                 joints, row_shares=[2, 3], name=limb))
    control = [rrb.TimeSeriesView(origin="control/tracking_error", name="tracking error [rad]"),
               rrb.TimeSeriesView(origin="control/torque", name="torque [N·m]")]
    if len(robot.limbs) == 2 and all("arm" in limb for limb in robot.limbs):
        control.append(rrb.TimeSeriesView(origin="control/relative", name="hands' relative pose drift [mm, °]"))
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Vertical(rrb.Spatial3DView(origin="world", name=f"{robot.name}: task space"), rrb.Horizontal(*control),
                     row_shares=[3, 2]),
        rrb.Tabs(*tabs), column_shares=[3, 2]), collapse_panels=True)


def ee_poses(robot, q: np.ndarray) -> dict:
    """Every limb's end-effector positions (T, 3) [m] and rotations (T, 3, 3) for joint states q (T, n)."""
    import pinocchio as pin
    q = np.atleast_2d(q)
    out = {limb: (np.empty((len(q), 3)), np.empty((len(q), 3, 3))) for limb in robot.ees}
    for k, qk in enumerate(q):
        pin.framesForwardKinematics(robot.model, robot.data, qk)
        for limb, f in robot.ees.items():
            M = robot.data.oMf[f]
            out[limb][0][k], out[limb][1][k] = M.translation, M.rotation
    return out


def relative_drift(robot, q: np.ndarray, ref_q: np.ndarray | None = None,
                   pair: tuple[str, str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The change of limb b's end-effector pose in limb a's end-effector frame along q (T, n), from its
    value at ref_q (default q[0]): position [m] (T,) and angle [rad] (T,). pair: (a, b), default the
    robot's first two limbs (Baxter: the left and right grippers)."""
    from runtime.ik import _rot_angle
    limbs = list(pair or robot.ees)
    poses = ee_poses(robot, np.vstack([q[:1] if ref_q is None else np.asarray(ref_q)[None], q]))
    (pa, Ra), (pb, Rb) = poses[limbs[0]], poses[limbs[1]]
    dp = np.einsum("tji,tj->ti", Ra, pb - pa)
    R = np.swapaxes(Ra, -1, -2) @ Rb
    return np.linalg.norm(dp[1:] - dp[0], axis=1), _rot_angle(R[:1], R[1:])


def _urdf_for_rerun(robot) -> Path:
    """A copy of the robot's URDF that Rerun's loader reads: absolute mesh paths (it does not resolve
    package://) and no collision geometry."""
    root = robot.urdf.resolve()
    while root.name != "example-robot-data" and root != root.parent:
        root = root.parent
    text = re.sub(r"<collision>.*?</collision>", "", robot.urdf.read_text(), flags=re.S)
    if root.name == "example-robot-data":
        text = text.replace("package://example-robot-data/", f"{root}/")
    out = Path(tempfile.gettempdir()) / f"lpvds-{robot.name or robot.urdf.stem}-{os.getuid()}.urdf"
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    tmp.replace(out)
    return out


def log_robot(rec, robot, t: np.ndarray, q: np.ndarray, *, rate: float = 30.0) -> None:
    """The URDF (static) and the transforms of the joints the model covers at ``rate`` [Hz] on sim_time."""
    import rerun as rr
    import rerun.urdf as rru
    from scipy.spatial.transform import Rotation
    urdf = _urdf_for_rerun(robot)
    rec.log_file_from_path(urdf, entity_path_prefix="world/robot", static=True)
    tree = rru.UrdfTree.from_file_path(urdf)
    step = max(1, int(round(1.0 / (rate * max(1e-9, float(np.median(np.diff(t))) if len(t) > 1 else 1.0)))))
    idx = np.arange(0, len(t), step)
    for k, name in enumerate(robot.joint_names):
        joint = tree.get_joint_by_name(name)
        origin = Rotation.from_euler("xyz", joint.origin_rpy)
        if joint.joint_type == "prismatic":
            rot = Rotation.from_quat(np.tile(origin.as_quat(), (len(idx), 1)))
            trans = np.asarray(joint.origin_xyz) + origin.apply(np.outer(q[idx, k], joint.axis))
        else:
            rot = origin * Rotation.from_rotvec(np.outer(q[idx, k], joint.axis))
            trans = np.tile(joint.origin_xyz, (len(idx), 1))
        n = len(idx)
        rec.send_columns(f"world/robot/joints/{joint.name}", indexes=[rr.TimeColumn(TIMELINE, duration=t[idx])],
                         columns=rr.Transform3D.columns(translation=trans, quaternion=rot.as_quat(),
                                                        parent_frame=[joint.parent_link] * n,
                                                        child_frame=[joint.child_link] * n))


def log_simulation(rec, robot, demos, result, *, robot_rate: float = 30.0) -> dict:
    """Everything of one simulated run (see the module's entities); returns the run's figures
    (for two-arm robots the largest drift of the hands' relative pose, [m] and [rad])."""
    import rerun as rr
    rec.send_blueprint(blueprint(robot))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    import rerun.urdf as rru
    frame = rr.CoordinateFrame(rru.UrdfTree.from_file_path(_urdf_for_rerun(robot)).root_link().name)
    demo_poses = [ee_poses(robot, x[::10]) for x in demos.x] if demos is not None else []
    plan_poses = ee_poses(robot, result.plan[::5]) if len(result.plan) else None
    robot_poses = ee_poses(robot, result.q[::50])
    for limb in robot.ees:
        s = _slug(limb)
        if demo_poses:
            rec.log(f"world/paths/{s}/demos", rr.LineStrips3D([p[limb][0] for p in demo_poses], colors=[RED],
                                                             radii=0.002), frame, static=True)
        if plan_poses is not None:
            rec.log(f"world/paths/{s}/ds", rr.LineStrips3D([plan_poses[limb][0]], colors=[BLUE], radii=0.003), frame,
                    static=True)
        rec.log(f"world/paths/{s}/robot", rr.LineStrips3D([robot_poses[limb][0]], colors=[BLACK], radii=0.0025),
                frame, static=True)
        for k in robot.limbs[limb]:
            j = robot.joint_names[k]
            if demos is not None:
                for d, (x, t) in enumerate(zip(demos.x, demos.t)):
                    _series(rec, f"joints/{s}/{j}/demo{d}", t - t[0], x[:, k], RED, 1.0, "demonstration")
            if len(result.plan):
                _series(rec, f"joints/{s}/{j}/ds", result.plan_t, result.plan[:, k], BLUE, 2.0, "DS rollout")
            _series(rec, f"joints/{s}/{j}/robot", result.t, result.q[:, k], BLACK, 2.0, "robot")
    _series(rec, "control/torque", result.t, result.tau, GREY, 1.0, list(robot.joint_names))
    if len(result.plan):
        ref = np.array([np.interp(result.t, result.plan_t, result.plan[:, k]) for k in range(result.q.shape[1])]).T
        _series(rec, "control/tracking_error", result.t, np.linalg.norm(ref - result.q, axis=1), BLACK, 1.5,
                "‖q_DS − q‖")
    figures, every = {}, 10
    if len(robot.ees) == 2:   # two arms: the hands' relative pose, from the start (a demo's start: the grasp's)
        dp, ang = relative_drift(robot, result.q[::every])
        _series(rec, "control/relative/position_mm", result.t[::every], dp * 1e3, BLACK, 1.5, "position [mm]")
        _series(rec, "control/relative/angle_deg", result.t[::every], np.degrees(ang), GREY, 1.5, "angle [°]")
        figures = {"relative_drift_m": float(dp.max()), "relative_drift_rad": float(ang.max())}
    if {"left leg", "right leg"} <= set(robot.ees):   # humanoid, pelvis fixed: do the feet keep their relative pose?
        dp, ang = relative_drift(robot, result.q[::every], pair=("left leg", "right leg"))
        _series(rec, "control/feet/position_mm", result.t[::every], dp * 1e3, BLACK, 1.5, "position [mm]")
        _series(rec, "control/feet/angle_deg", result.t[::every], np.degrees(ang), GREY, 1.5, "angle [°]")
        figures = {"feet_drift_m": float(dp.max()), "feet_drift_rad": float(ang.max())}
        if robot.name == "g1" and robot.nq == 29:
            from runtime.multilimb import g1_com_margin
            figures["com_margin_m"] = float(g1_com_margin(result.q[::every]).min())
    log_robot(rec, robot, result.t, result.q, rate=robot_rate)
    return figures
