"""Rerun logging of demonstrations, DS rollouts, executed motion and solves (helpers take a stream).

Two recordings, each with its own blueprint (no empty views in either):
  a simulation (``blueprint()``):
    joints/j{k}/demos (or demo{d}), joints/j{k}/ds, joints/j{k}/robot   joint k = 1..7 (as Franka's
    documentation, panda_joint{k}) [rad]: red demos, blue DS (wide, so it shows around the executed
    motion drawn over it), black robot; legends on;  control/tracking_error [rad],
    control/torque [N·m] (τ1..τ7, a colour per joint, the same as ``JOINT_COLORS``)
    world/robot/...   the Panda's meshes (URDF), moving;  world/paths/{demos,ds,robot}  TCP paths,
    world/triads/{ds,robot}  orientation triads along them
  a solve (``solve_blueprint()``, on the ``round`` timeline; ``RoundLogger``):
    solve/fit/{proposals,certified}  relative error per round;  solve/negotiation/{primal,dual}  ADMM
    residuals;  solve/solve_s/s{i}  per-subsystem solve time [s];  solve/subsystem_fit/s{i};
    solve/margin/composition (per round), solve/margin/lmi_s{i} (the final certificate);
    solve/workers/busy_s/{worker}  seconds of solves per worker;  solve/workers/resends  re-sends after a
    lost or failed worker;  solve/log  one line per round (who solved what) and every coordinator event.
Series of a simulation are sent with ``send_columns`` after the loop, so logging never slows the 1 kHz
loop; a solve's rounds are sent (and flushed) as each ends.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from lpvds.atomic import temporary_beside

os.environ.setdefault("TELEMETRY_ENABLED", "false")  # no performance telemetry from the SDK; a rerun CLI
# process gets runtime.serve.rerun_env() (its usage analytics off too)

RED, BLUE, BLACK, GREY = [214, 39, 40], [31, 119, 180], [20, 20, 20], [150, 150, 150]
# one colour per joint 1..7 (torques, per-joint lines): distinct hues, none the demos' red or the DS's blue
JOINT_COLORS = [[255, 127, 14], [44, 160, 44], [148, 103, 189], [140, 86, 75], [227, 119, 194], [188, 189, 34],
                [23, 190, 207]]
TIMELINE = "sim_time"
SOLVE_TIMELINE = "round"
BASE_FRAME = "panda_link0"  # the URDF's root link: Pinocchio's forward kinematics are in this frame


def joint_color(k: int) -> list[int]:
    """The colour of joint k (0-based index; joint k + 1 in Franka's numbering)."""
    return JOINT_COLORS[k % len(JOINT_COLORS)]


def joint_colors(n: int) -> list[list[int]]:
    """n distinct colours, one per joint: ``JOINT_COLORS`` for the first 7, then hues spread by the
    golden angle at three levels of saturation and value (no two alike for any n ≤ 64)."""
    import colorsys
    out = [list(c) for c in JOINT_COLORS[:n]]
    levels = ((0.75, 0.80), (0.55, 0.60), (0.95, 0.95))
    for k in range(n - len(out)):
        h = (0.13 + 0.618034 * k) % 1.0
        s, v = levels[k % 3]
        out.append([int(round(255 * c)) for c in colorsys.hsv_to_rgb(h, s, v)])
    return out


def blueprint(n_joints: int = 7):
    """A simulation's views: task space, tracking error and torques, and every joint (1..n) with legends."""
    import rerun.blueprint as rrb
    legend = rrb.PlotLegend(corner="RightTop", visible=True)
    joints = rrb.Grid(*[rrb.TimeSeriesView(origin=f"joints/j{k + 1}", name=f"joint {k + 1} [rad] vs time [s]",
                                           plot_legend=legend) for k in range(n_joints)], grid_columns=2)
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Vertical(rrb.Spatial3DView(origin="world", name="task space [m]"),
                     rrb.Horizontal(rrb.TimeSeriesView(origin="control/tracking_error", name="tracking error [rad] vs time [s]",
                                                       plot_legend=legend),
                                    rrb.TimeSeriesView(origin="control/torque", name="torque [N·m] vs time [s]",
                                                       plot_legend=legend)),
                     row_shares=[3, 2]),
        joints, column_shares=[3, 2]), rrb.TimePanel(timeline=TIMELINE, state="collapsed"), collapse_panels=True)


def recording_blueprint(robot, *, runtime: bool = False):
    """The blueprint of a recording of ``robot`` (``lpvds simulate``; runtime: ``lpvds runtime``):
    the Panda's (``blueprint()``, ``runtime.live.runtime_blueprint``), or for any other robot its
    meshes, every end effector's path and one joint-series view per limb (``runtime.limbs.blueprint``)."""
    if getattr(robot, "name", "") in ("", "panda"):
        if runtime:
            from lpvds.runtime.live import runtime_blueprint
            return runtime_blueprint(robot.nq)
        return blueprint(robot.nq)
    from lpvds.runtime import limbs
    return limbs.blueprint(robot, runtime=runtime)


def solve_blueprint():
    """A solve's views, all on the ``round`` timeline: fits, ADMM residuals, solve times, margins,
    workers and re-sends, and the round-by-round log."""
    import rerun.blueprint as rrb
    legend = rrb.PlotLegend(corner="RightTop", visible=True)

    def view(origin, name):
        return rrb.TimeSeriesView(origin=origin, name=name, plot_legend=legend)

    return rrb.Blueprint(rrb.Vertical(
        rrb.Grid(view("solve/fit", "relative error per round (proposals, certified)"),
                 view("solve/negotiation", "ADMM residuals per round (primal ‖D − Z‖, dual ρ‖ΔZ‖)"),
                 view("solve/solve_s", "solve time per subsystem [s]"),
                 view("solve/subsystem_fit", "relative error per subsystem"),
                 view("solve/margin", "margins (> 0: composes; final: −λmax of each LMI)"),
                 view("solve/workers", "per worker: solve time [s]; re-sends after a loss [count]"),
                 grid_columns=2),
        rrb.TextLogView(origin="solve/log", name="rounds: who solved what; coordinator events"),
        row_shares=[4, 1], name="solve"), rrb.TimePanel(timeline=SOLVE_TIMELINE, state="collapsed"), collapse_panels=True)


def open_recording(*, rrd: Path | None = None, connect: str | None = None, app_id: str = "lpvds",
                   kind: str = "simulation"):
    """A RecordingStream writing to ``rrd`` (written to a temporary file, renamed by ``close_recording``)
    or streaming to a running viewer at ``connect`` (a rerun+http:// URL). kind: "simulation" or
    "solve", which blueprint the viewer opens on, or a blueprint of the caller's
    (``recording_blueprint(robot)``: the robot's; then the loggers send none of their own)."""
    import rerun as rr
    own = not isinstance(kind, str)
    if not own and kind not in ("simulation", "solve"):
        raise ValueError(f"kind must be simulation or solve, got {kind!r}")
    bp = kind if own else solve_blueprint() if kind == "solve" else blueprint()
    rec = rr.RecordingStream(app_id)
    rec._lpvds_own_blueprint = own
    if rrd is not None:
        rrd = Path(rrd)
        rrd.parent.mkdir(parents=True, exist_ok=True)
        tmp = temporary_beside(rrd)   # streamed into while it runs; renamed over rrd when it closes
        try:
            rec.save(tmp, default_blueprint=bp)
        except BaseException:   # e.g. a stop signal meanwhile (lpvds.procs.Stopped): leave no file
            rec.disconnect()
            Path(tmp).unlink(missing_ok=True)
            raise
        rec._lpvds_paths = (Path(tmp), rrd)
    elif connect is not None:
        rec.connect_grpc(connect, default_blueprint=bp)
    return rec


def close_recording(rec) -> Path | None:
    """Flush and disconnect ``rec``; a recording to a file is renamed into place: its .rrd path, else None."""
    rec.flush()
    paths = getattr(rec, "_lpvds_paths", None)
    rec.disconnect()
    if paths:
        tmp, final = paths
        os.replace(tmp, final)
        return final
    return None


def _series(rec, path: str, t: np.ndarray, y: np.ndarray, color, width: float = 1.5, name: str | list[str] = ""):
    """One entity's line series in one ``send_columns``: y (T,) one line, or (T, k) k lines named ``name``;
    color: one RGB for every line, or one per line."""
    import rerun as rr
    k = 1 if y.ndim == 1 else y.shape[1]
    names = name if isinstance(name, list) else [name or path.rsplit("/", 1)[-1]] * k
    colors = color if np.ndim(color) == 2 else [color] * k
    rec.log(path, rr.SeriesLines(colors=colors, widths=[width] * k, names=names), static=True)
    rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t)], columns=rr.Scalars.columns(scalars=y))


def _same_clock(demos) -> bool:
    t0 = demos.t[0] - demos.t[0][0]
    return all(len(t) == len(t0) and np.allclose(t - t[0], t0) for t in demos.t)


def log_joint_series(rec, demos, result) -> None:
    """Per joint j1..j7: demonstrations (red, thin; one entity ``demos`` when they share a clock, else
    ``demo{d}``), DS rollout (blue, wide) and executed motion (black, thin, drawn over the DS so that
    both show); tracking error and torques τ1..τ7 (one entity, a colour per joint)."""
    n = result.q.shape[1]
    shared = demos is not None and _same_clock(demos)
    for k in range(n):
        j = f"joints/j{k + 1}"
        if shared:  # one legend entry: every demo line carries the same name
            _series(rec, f"{j}/demos", demos.t[0] - demos.t[0][0], np.stack([x[:, k] for x in demos.x], axis=1),
                    RED, 1.0, ["demonstrations"] * demos.n_demos)
        for d, (x, t) in enumerate(zip(demos.x, demos.t)) if demos is not None and not shared else []:
            _series(rec, f"{j}/demo{d}", t - t[0], x[:, k], RED, 1.0, "demonstrations")
        if len(result.plan):
            _series(rec, f"{j}/ds", result.plan_t, result.plan[:, k], BLUE, 4.0, "DS rollout")
        _series(rec, f"{j}/robot", result.t, result.q[:, k], BLACK, 1.2, "executed (robot)")
    _series(rec, "control/torque", result.t, result.tau, [joint_color(k) for k in range(n)], 1.2,
            [f"τ{k + 1}" for k in range(n)])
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
    """TCP paths of demos, DS and robot with orientation triads, and the robot's meshes moving
    (at robot_rate [Hz]); positions in [m]."""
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
    """on_round callback for LPVDS: logs each negotiation round on the ``round`` timeline as it ends,
    and flushes, so a viewer shows it at once.

    workers: called after each round, returns {subsystem: worker} (who solved each subsystem's last
    request of the round) or None (this process); resends: called after each round, returns the
    number of re-sends so far (requests that went to another worker after a loss)."""

    def __init__(self, rec, *, workers=None, resends=None, flush_s: float = 2.0):
        """flush_s: longest wait for a round to reach the viewer (a slow or gone viewer never stops the solve)."""
        import rerun as rr
        self.rec, self.rr = rec, rr
        self.workers, self.resends, self.flush_s = workers, resends, flush_s
        self._resent, self._round = 0, 0
        rec.log("solve/fit/proposals", rr.SeriesLines(colors=[BLUE], widths=[2.0], names=["proposals"]), static=True)
        rec.log("solve/fit/certified", rr.SeriesPoints(colors=[BLACK], markers=["circle"], marker_sizes=[5.0],
                                                       names=["certified"]), static=True)
        rec.log("solve/negotiation/primal", rr.SeriesLines(colors=[JOINT_COLORS[0]], names=["primal ‖D − Z‖"]),
                static=True)
        rec.log("solve/negotiation/dual", rr.SeriesLines(colors=[JOINT_COLORS[1]], names=["dual ρ‖ΔZ‖"]), static=True)
        rec.log("solve/margin/composition", rr.SeriesLines(colors=[BLACK], names=["composition −λmax"]), static=True)
        rec.log("solve/workers/resends", rr.SeriesPoints(colors=[RED], markers=["cross"], marker_sizes=[6.0],
                                                         names=["re-sends"]), static=True)
        self._styled: set[str] = set()

    def _style(self, path: str, i: int, name: str, points: bool = False) -> None:
        if path not in self._styled:
            self._styled.add(path)
            arch = (self.rr.SeriesPoints(colors=[joint_color(i)], marker_sizes=[5.0], names=[name]) if points else
                    self.rr.SeriesLines(colors=[joint_color(i)], names=[name]))
            self.rec.log(path, arch, static=True)

    def _flush(self) -> None:
        try:
            self.rec.flush(timeout_sec=self.flush_s)
        except RuntimeError:   # "Flush timed out": the viewer lags or is gone; the data stay queued
            pass

    def event(self, msg: str) -> None:
        """A coordinator event (a worker ready, lost, re-sent to): a line of the log, at the current round."""
        self.rec.set_time(SOLVE_TIMELINE, sequence=self._round)
        self.rec.log("solve/log", self.rr.TextLog(f"coordinator: {msg}", level="INFO"))

    def __call__(self, r) -> None:
        rr, rec = self.rr, self.rec
        self._round = r.round
        rec.set_time(SOLVE_TIMELINE, sequence=r.round)
        rec.log("solve/fit/proposals", rr.Scalars(r.fit))
        if r.certified_fit is not None:
            rec.log("solve/fit/certified", rr.Scalars(r.certified_fit))
        rec.log("solve/margin/composition", rr.Scalars(r.margin))
        rec.log("solve/negotiation/primal", rr.Scalars(r.primal))
        rec.log("solve/negotiation/dual", rr.Scalars(r.dual))
        for i, (f, s) in enumerate(zip(r.subsystem_fit, r.solve_s)):
            self._style(f"solve/subsystem_fit/s{i}", i, f"s{i}")
            self._style(f"solve/solve_s/s{i}", i, f"s{i}")
            rec.log(f"solve/subsystem_fit/s{i}", rr.Scalars(f))
            rec.log(f"solve/solve_s/s{i}", rr.Scalars(s))
        who = (self.workers() if self.workers else None) or {i: "this process" for i in range(len(r.solve_s))}
        busy: dict[str, float] = {}
        for i, s in enumerate(r.solve_s):
            busy[who.get(i, "?")] = busy.get(who.get(i, "?"), 0.0) + float(s)
        for k, (w, s) in enumerate(sorted(busy.items())):
            path = f"solve/workers/busy_s/{w.replace(' ', '_')}"
            self._style(path, k + 2, f"{w} [s]")
            rec.log(path, rr.Scalars(s))
        total = int(self.resends()) if self.resends else 0
        rec.log("solve/workers/resends", rr.Scalars(total - self._resent))
        resent, self._resent = total - self._resent, total
        by_worker: dict[str, list[int]] = {}
        for i in range(len(r.solve_s)):
            by_worker.setdefault(who.get(i, "?"), []).append(i)
        solved = "; ".join(f"{w}: " + " ".join(f"s{i}" for i in subs) for w, subs in sorted(by_worker.items()))
        rec.log("solve/log", rr.TextLog(
            f"round {r.round}: fit {r.fit:.4f}"
            + (f", certified {r.certified_fit:.4f}" if r.certified_fit is not None else "")
            + f", primal {r.primal:.2g}, dual {r.dual:.2g}, margin {r.margin:.2g}, {r.wall_s:.2f} s; solved by {solved}"
            + (f"; {resent} re-sent after a loss" if resent else ""),
            level="WARN" if resent else "INFO"))
        self._flush()

    def final(self, certificate) -> None:
        """Log the final certificate: each subsystem's LMI margin −λ_max and one line certified or not."""
        rr, rec = self.rr, self.rec
        for i, v in enumerate(certificate.lmi_max):
            self._style(f"solve/margin/lmi_s{i}", i, f"LMI s{i} (final)", points=True)
            rec.log(f"solve/margin/lmi_s{i}", rr.Scalars(-v))
        rec.log("solve/log", rr.TextLog(("certified" if certificate.certified else "NOT certified")
                                        + f", margin {certificate.margin:.3g}",
                                        level="INFO" if certificate.certified else "ERROR"))
        self._flush()
