"""Rerun logging of demonstrations, DS rollouts, executed motion and solves (helpers take a stream).

Entities (one default blueprint, ``blueprint()``):
  joints/j{k}/demos (or demo{d}), joints/j{k}/ds, joints/j{k}/robot   joint k [rad]: red demos, blue DS,
  black robot;  control/tracking_error [rad], control/torque [N·m] (7 lines)
  world/robot/...   the Panda's meshes (URDF), moving;  world/paths/{demos,ds,robot}  TCP paths,
  world/triads/{ds,robot}  orientation triads along them
  solve/...         live solve monitoring (``RoundLogger``)
Series are sent with ``send_columns`` after the loop, so logging never slows the 1 kHz loop.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from lpvds.procs import new_file_mode

os.environ.setdefault("TELEMETRY_ENABLED", "false")  # no usage analytics from the SDK or the rerun CLI

RED, BLUE, BLACK, GREY = [214, 39, 40], [31, 119, 180], [20, 20, 20], [150, 150, 150]
TIMELINE = "sim_time"
BASE_FRAME = "panda_link0"  # the URDF's root link: Pinocchio's forward kinematics are in this frame


def blueprint(n_joints: int = 7):
    import rerun.blueprint as rrb
    # no legends on the joint plots (9 demos would cover them): red demos, blue DS, black robot
    joints = rrb.Grid(*[rrb.TimeSeriesView(origin=f"joints/j{k}", name=f"joint {k + 1} [rad]",
                                           plot_legend=rrb.PlotLegend(visible=False)) for k in range(n_joints)],
                      grid_columns=2)
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Vertical(rrb.Spatial3DView(origin="world", name="task space"),
                     rrb.Horizontal(rrb.TimeSeriesView(origin="control/tracking_error", name="tracking error [rad]"),
                                    rrb.TimeSeriesView(origin="control/torque", name="torque [N·m]")),
                     row_shares=[3, 2]),
        rrb.Tabs(joints, rrb.Vertical(rrb.TimeSeriesView(origin="solve/fit", name="relative error per round"),
                                      rrb.TimeSeriesView(origin="solve/margin", name="certificate margins"),
                                      rrb.TimeSeriesView(origin="solve/solve_s", name="solve time [s]"),
                                      name="solve")),
        column_shares=[3, 2]), collapse_panels=True)


def open_recording(*, rrd: Path | None = None, connect: str | None = None, app_id: str = "lpvds"):
    """A RecordingStream writing to ``rrd`` (written to a temporary file, renamed by ``close_recording``)
    or streaming to a running viewer at ``connect`` (a rerun+http:// URL)."""
    import rerun as rr
    rec = rr.RecordingStream(app_id)
    if rrd is not None:
        rrd = Path(rrd)
        rrd.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=rrd.parent, prefix=f".{rrd.name}.", suffix=".tmp")
        os.close(fd)
        try:
            rec.save(tmp, default_blueprint=blueprint())
        except BaseException:   # e.g. a stop signal meanwhile (lpvds.procs.Stopped): leave no file
            rec.disconnect()
            Path(tmp).unlink(missing_ok=True)
            raise
        rec._lpvds_paths = (Path(tmp), rrd)
    elif connect is not None:
        rec.connect_grpc(connect, default_blueprint=blueprint())
    return rec


def close_recording(rec) -> Path | None:
    rec.flush()
    paths = getattr(rec, "_lpvds_paths", None)
    rec.disconnect()
    if paths:
        tmp, final = paths
        os.chmod(tmp, new_file_mode())  # mkstemp made it 0o600
        tmp.replace(final)
        return final
    return None


def _series(rec, path: str, t: np.ndarray, y: np.ndarray, color, width: float = 1.5, name: str | list[str] = ""):
    """One entity's line series in one ``send_columns``: y (T,) one line, or (T, k) k lines named ``name``."""
    import rerun as rr
    k = 1 if y.ndim == 1 else y.shape[1]
    names = name if isinstance(name, list) else [name or path.rsplit("/", 1)[-1]] * k
    rec.log(path, rr.SeriesLines(colors=[color] * k, widths=[width] * k, names=names), static=True)
    rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t)], columns=rr.Scalars.columns(scalars=y))


def _same_clock(demos) -> bool:
    t0 = demos.t[0] - demos.t[0][0]
    return all(len(t) == len(t0) and np.allclose(t - t[0], t0) for t in demos.t)


def log_joint_series(rec, demos, result) -> None:
    """Demonstrations (red; one entity ``demos`` per joint when they share a clock, else ``demo{d}``),
    DS rollout (blue), executed (black); tracking error and torques (one entity, 7 lines)."""
    n = result.q.shape[1]
    shared = demos is not None and _same_clock(demos)
    for k in range(n):
        if shared:
            _series(rec, f"joints/j{k}/demos", demos.t[0] - demos.t[0][0], np.stack([x[:, k] for x in demos.x], axis=1),
                    RED, 1.0, [f"demonstration {d}" for d in range(demos.n_demos)])
        for d, (x, t) in enumerate(zip(demos.x, demos.t)) if demos is not None and not shared else []:
            _series(rec, f"joints/j{k}/demo{d}", t - t[0], x[:, k], RED, 1.0, "demonstration")
        if len(result.plan):
            _series(rec, f"joints/j{k}/ds", result.plan_t, result.plan[:, k], BLUE, 2.0, "DS rollout")
        _series(rec, f"joints/j{k}/robot", result.t, result.q[:, k], BLACK, 2.0, "robot")
    _series(rec, "control/torque", result.t, result.tau, GREY, 1.0, [f"τ{k + 1}" for k in range(n)])
    if len(result.plan):
        ref = np.array([np.interp(result.t, result.plan_t, result.plan[:, k]) for k in range(n)]).T
        _series(rec, "control/tracking_error", result.t, np.linalg.norm(ref - result.q, axis=1), BLACK, 1.5,
                "‖q_DS − q‖")


def _triads(rec, path, pos, rot, every, length=0.04):
    import rerun as rr
    idx = np.arange(0, len(pos), every)
    origins = np.repeat(pos[idx], 3, axis=0)
    vectors = np.concatenate([rot[i].T * length for i in idx])  # columns of R: the frame's x, y, z axes
    colors = np.tile([[220, 40, 40], [40, 180, 40], [40, 80, 220]], (len(idx), 1))
    rec.log(path, rr.Arrows3D(origins=origins, vectors=vectors, colors=colors), rr.CoordinateFrame(BASE_FRAME),
            static=True)


def log_task_space(rec, robot, demos, result, *, robot_rate: float = 30.0, meshes: str = "light") -> None:
    """TCP paths of demos, DS and robot with orientation triads, and the robot's meshes moving."""
    import rerun as rr
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if demos is not None:
        paths = [robot.ee_pose(x[::10])[0] for x in demos.x]
        rec.log("world/paths/demos", rr.LineStrips3D(paths, colors=[RED], radii=0.002), rr.CoordinateFrame(BASE_FRAME),
                static=True)
    if len(result.plan):
        pos, rot = robot.ee_pose(result.plan[::5])
        rec.log("world/paths/ds", rr.LineStrips3D([pos], colors=[BLUE], radii=0.003), rr.CoordinateFrame(BASE_FRAME),
                static=True)
        _triads(rec, "world/triads/ds", pos, rot, max(1, len(pos) // 12))
    pos, rot = robot.ee_pose(result.q[::50])
    rec.log("world/paths/robot", rr.LineStrips3D([pos], colors=[BLACK], radii=0.0025), rr.CoordinateFrame(BASE_FRAME),
            static=True)
    _triads(rec, "world/triads/robot", pos, rot, max(1, len(pos) // 12))
    log_robot(rec, robot, result.t, result.q, rate=robot_rate, meshes=meshes)


def _urdf_for_rerun(robot, meshes: str) -> Path:
    """A copy of panda.urdf that Rerun's loader can read: absolute mesh paths (it does not resolve
    package://), no collision geometry, and with ``meshes="light"`` the 136 KB collision STLs
    standing in for the 11 MB visual meshes."""
    import re
    root = robot.urdf.parents[3]  # .../share/example-robot-data
    text = re.sub(r"<collision>.*?</collision>", "", robot.urdf.read_text(), flags=re.S)
    if meshes == "light":
        def light(m):
            stl = root / "robots" / "panda_description" / "meshes" / "collision" / f"{m.group(1)}.stl"
            return f"package://example-robot-data/robots/panda_description/meshes/collision/{m.group(1)}.stl" \
                if stl.exists() else m.group(0)
        text = re.sub(r"package://example-robot-data/robots/panda_description/meshes/visual/(\w+)\.dae", light, text)
    elif meshes != "visual":
        raise ValueError(f"meshes must be visual or light, got {meshes!r}")
    text = text.replace("package://example-robot-data/", f"{root}/")
    out = Path(tempfile.gettempdir()) / f"lpvds-panda-{meshes}-{os.getuid()}.urdf"
    out.write_text(text)
    return out


def log_robot(rec, robot, t: np.ndarray, q: np.ndarray, *, rate: float = 30.0, meshes: str = "light") -> None:
    """The URDF (static) and its 7 joint transforms at ``rate`` [Hz] on the sim_time timeline,
    sent as columns: T_joint(q) = T_origin · Rot(axis, q), as the URDF defines a revolute joint."""
    import rerun as rr
    import rerun.urdf as rru
    from scipy.spatial.transform import Rotation
    urdf = _urdf_for_rerun(robot, meshes)
    rec.log_file_from_path(urdf, entity_path_prefix="world/robot", static=True)
    tree = rru.UrdfTree.from_file_path(urdf)
    step = max(1, int(round(1.0 / (rate * max(1e-9, float(np.median(np.diff(t))))))))
    idx = np.arange(0, len(t), step)
    for k in range(q.shape[1]):
        joint = tree.get_joint_by_name(f"panda_joint{k + 1}")
        origin = Rotation.from_euler("xyz", joint.origin_rpy)   # URDF rpy: fixed axes x, y, z
        rot = origin * Rotation.from_rotvec(np.outer(q[idx, k], joint.axis))
        n = len(idx)
        rec.send_columns(f"world/robot/joints/{joint.name}", indexes=[rr.TimeColumn(TIMELINE, duration=t[idx])],
                         columns=rr.Transform3D.columns(translation=np.tile(joint.origin_xyz, (n, 1)),
                                                        quaternion=rot.as_quat(),  # x, y, z, w
                                                        parent_frame=[joint.parent_link] * n,
                                                        child_frame=[joint.child_link] * n))


class RoundLogger:
    """on_round callback for LPVDS: logs each negotiation round on the ``round`` timeline."""

    def __init__(self, rec):
        import rerun as rr
        self.rec, self.rr = rec, rr
        rec.log("solve/fit/proposals", rr.SeriesLines(colors=[BLUE], names=["proposals"]), static=True)
        rec.log("solve/fit/certified", rr.SeriesLines(colors=[BLACK], names=["certified"]), static=True)

    def __call__(self, r) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time("round", sequence=r.round)
        rec.log("solve/fit/proposals", rr.Scalars(r.fit))
        if r.certified_fit is not None:
            rec.log("solve/fit/certified", rr.Scalars(r.certified_fit))
        rec.log("solve/margin/composition", rr.Scalars(r.margin))
        rec.log("solve/negotiation/primal", rr.Scalars(r.primal))
        rec.log("solve/negotiation/dual", rr.Scalars(r.dual))
        for i, (f, s) in enumerate(zip(r.subsystem_fit, r.solve_s)):
            rec.log(f"solve/subsystem_fit/s{i}", rr.Scalars(f))
            rec.log(f"solve/solve_s/s{i}", rr.Scalars(s))
        rec.log("solve/log", rr.TextLog(f"round {r.round}: fit {r.fit:.4f}"
                                        + (f", certified {r.certified_fit:.4f}" if r.certified_fit is not None else "")))

    def final(self, certificate) -> None:
        rr, rec = self.rr, self.rec
        for i, v in enumerate(certificate.lmi_max):
            rec.log(f"solve/margin/lmi_s{i}", rr.Scalars(-v))
        rec.log("solve/log", rr.TextLog(("certified" if certificate.certified else "NOT certified")
                                        + f", margin {certificate.margin:.3g}"))
