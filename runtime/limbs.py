"""Rerun logging of any robot but the Panda (Baxter, G1, Talos, any URDF of ``load_robot``), for
``lpvds simulate`` (``log_simulation``, after the run) and ``lpvds runtime`` (``RobotLog``, live).

Entities (blueprint ``blueprint(robot)``: the robot and every end effector's path in task space,
the control views, and one joint-series view per limb):
  world/robot/joints/{joint}/visual_geometries/{geometry}   the robot's visual meshes from Pinocchio's
        visual model of its URDF (meshes of any format its loader reads: STL, DAE, ...; boxes, spheres,
        cylinders), each static in its joint's frame; the locked joints' links where the reference
        posture holds them (world/robot/joints/base: the links fixed to the root)
  world/robot/joints/{joint}   the placement of each joint the model covers in the world [m], moving
  world/paths/{limb}/{demos,ds,robot}   the limb's end-effector path [m]: red demos, blue DS plan, black robot
  joints/{limb}/{robot,ds,demos}   the limb's joint angles [rad], one line per joint (``demos``: every
        demo's, when they share a clock; else ``demo{d}``); joint k (1-based, in the model's order) is
        "j{k} {joint}" in the legend and has its own colour (``viz.joint_colors``): demos thin and pale,
        the DS wide and translucent, the robot solid over it
  control/torque [N·m] (τ1..τn, the joints' colours), control/tracking_error [rad]
  control/relative/{position_mm,angle_deg}   (two arms) the drift of the hands' relative pose
  control/feet/{position_mm,angle_deg}       (two legs) the drift of the feet's relative pose
Paths and meshes are in the URDF's root-link frame (Pinocchio's fixed-base forward kinematics), which
is the world here.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from lpvds.atomic import atomic_file
from lpvds.runtime.viz import BLACK, BLUE, GREY, RED, TIMELINE, _series, joint_colors

os.environ.setdefault("TELEMETRY_ENABLED", "false")


def _slug(limb: str) -> str:
    return re.sub(r"\W+", "_", limb).strip("_")


def _two_arms(robot) -> bool:
    return len(robot.limbs) == 2 and all("arm" in limb for limb in robot.limbs)


def _two_legs(robot) -> bool:
    return {"left leg", "right leg"} <= set(robot.ees)


def _joint_range(idx) -> str:
    ks = [k + 1 for k in idx]
    return f"joint {ks[0]}" if len(ks) == 1 else f"joints {ks[0]}-{ks[-1]}" if ks == list(range(ks[0], ks[-1] + 1)) \
        else "joints " + ", ".join(map(str, ks))


def blueprint(robot, *, runtime: bool = False):
    """The robot and its end effectors' paths in task space, the control views below, and one
    joint-series view per limb (each joint its own colour); runtime: the live runtime's views
    (distance to the target, step time, the event log) instead of the tracking error and drifts.
    Every view shows something the recording has: no empty tab."""
    import rerun.blueprint as rrb
    legend = rrb.PlotLegend(corner="RightTop", visible=True)

    def view(origin, name):
        return rrb.TimeSeriesView(origin=origin, name=name, plot_legend=legend)

    limbs = [view(f"joints/{_slug(limb)}", f"{limb}: {_joint_range(idx)} [rad] vs time [s]")
             for limb, idx in robot.limbs.items()]
    task = rrb.Spatial3DView(origin="world", name=f"{robot.name}: meshes, end-effector paths [m]")
    if runtime:
        left = rrb.Vertical(task, rrb.Horizontal(view("control/torque", "torque [N·m] vs time [s]"),
                                                 view("runtime/distance", "distance to the target [rad] vs time [s]")),
                            rrb.TextLogView(origin="runtime/log", name="models, swaps, refusals, targets, pushes"),
                            row_shares=[3, 2, 1])
        right = rrb.Vertical(rrb.Grid(*limbs, grid_columns=1 if len(limbs) < 3 else 2, name="joints per limb"),
                             view("runtime/step", "step time [µs], deadline misses vs time [s]"),
                             row_shares=[4, 1])
    else:
        control = [view("control/tracking_error", "tracking error [rad] vs time [s]"),
                   view("control/torque", "torque [N·m] vs time [s]")]
        if _two_arms(robot):
            control.append(view("control/relative", "hands' relative pose drift [mm, °] vs time [s]"))
        if _two_legs(robot):
            control.append(view("control/feet", "feet's relative pose drift [mm, °] vs time [s]"))
        left = rrb.Vertical(task, rrb.Horizontal(*control), row_shares=[3, 2])
        right = rrb.Grid(*limbs, grid_columns=1 if len(limbs) < 3 else 2, name="joints per limb")
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2]),
                         rrb.TimePanel(timeline=TIMELINE, state="collapsed"), collapse_panels=True)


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
    from lpvds.runtime.ik import _rot_angle
    limbs = list(pair or robot.ees)
    poses = ee_poses(robot, np.vstack([q[:1] if ref_q is None else np.asarray(ref_q)[None], q]))
    (pa, Ra), (pb, Rb) = poses[limbs[0]], poses[limbs[1]]
    dp = np.einsum("tji,tj->ti", Ra, pb - pa)
    R = np.swapaxes(Ra, -1, -2) @ Rb
    return np.linalg.norm(dp[1:] - dp[0], axis=1), _rot_angle(R[:1], R[1:])


# -- the robot's meshes: Pinocchio's visual model -----------------------------------------------------
def _package_dirs(urdf: Path) -> list[str]:
    """Where package:// URIs of ``urdf`` are looked for: example-robot-data's share folder, the folders
    above the URDF (a ROS package layout: PKG/urdf/robot.urdf), and $ROS_PACKAGE_PATH."""
    from lpvds.runtime.robot import robots_dir
    dirs = [robots_dir().parents[1], *list(urdf.resolve().parents)[:3]]
    dirs += [Path(p) for p in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if p]
    return [str(d) for d in dirs if d.is_dir()]


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.zeros_like(v)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    for i in range(3):
        np.add.at(n, f[:, i], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


_VISUALS: dict = {}


def cache_dir() -> Path:
    """Where the robots' visual shapes are cached: $LPVDS_CACHE, else a folder of this user's in the
    temporary directory."""
    import tempfile
    return Path(os.environ.get("LPVDS_CACHE") or Path(tempfile.gettempdir()) / f"lpvds-meshes-{os.getuid()}")


class Visuals:
    """The robot's visual model (``pinocchio.buildGeomFromUrdf``, VISUAL) reduced as the robot is (its
    locked joints held at ``robot.q_reference``): per geometry its joint, placement in that joint's
    frame, shape and colour; ``placements(q)`` gives the joints' world placements for joint states q.
    Loading meshes (and the collision trees Pinocchio builds for them) takes seconds: the shapes are
    kept in a cache file per URDF text, joint set and posture (``cache_dir()``), and ``Visuals.of(robot)``
    keeps one per robot in this process."""

    def __init__(self, robot):
        import pinocchio as pin
        urdf = Path(robot.urdf)
        full = pin.buildModelFromUrdf(str(urdf))
        self.lock = [i for i in range(1, full.njoints) if full.names[i] not in robot.joint_names]
        self.q_ref = np.asarray(robot.q_reference if robot.q_reference is not None else pin.neutral(full), float)
        model = pin.buildReducedModel(full, self.lock, self.q_ref) if self.lock else full
        names = tuple(model.names[i] for i in range(1, model.njoints))
        if names != tuple(robot.joint_names):
            raise ValueError(f"{urdf}: the visual model's joints {names} are not the robot's {robot.joint_names}")
        self.model, self.data = model, model.createData()
        self.joints = list(range(1, model.njoints))   # every joint the model covers moves a link
        #: [(entity, kind, placement in the joint's frame t (3,) [m], R (3, 3), colour RGBA, arrays, geometry name)]
        self.shapes = self._cached(urdf, full)

    def _cached(self, urdf: Path, full) -> list:
        import hashlib
        # the URDF's text (a copy elsewhere shares the entry), the joints locked and where, the format
        key = hashlib.sha1(urdf.read_bytes() + repr((self.lock, np.round(self.q_ref, 12).tolist(), 2)).encode())
        key = key.hexdigest()[:20]
        path = cache_dir() / f"{urdf.stem}-{key}.npz"
        try:
            with np.load(path, allow_pickle=False) as z:
                out = []
                for i in range(int(z["count"])):
                    arrays = {k.split(".", 1)[1]: z[k] for k in z.files if k.startswith(f"{i}.")}
                    out.append((str(z[f"entity{i}"]), str(z[f"kind{i}"]), z[f"t{i}"], z[f"R{i}"], z[f"color{i}"],
                                arrays, str(z[f"name{i}"])))
                return out
        except (OSError, KeyError, ValueError):
            pass
        out = self._build(urdf, full)
        flat = {"count": np.array(len(out))}
        for i, (entity, kind, t, R, color, arrays, name) in enumerate(out):
            flat.update({f"entity{i}": np.array(entity), f"kind{i}": np.array(kind), f"t{i}": t, f"R{i}": R,
                         f"color{i}": color, f"name{i}": np.array(name), **{f"{i}.{k}": v for k, v in arrays.items()}})
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_file(path) as fh:
                np.savez(fh, **flat)
        except OSError:
            pass   # no cache: the next run loads the meshes again
        return out

    def _build(self, urdf: Path, full) -> list:
        import warnings

        import pinocchio as pin
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # "package dir(s) via argument geometry_model and package_dirs"
            geom = pin.buildGeomFromUrdf(full, str(urdf), pin.GeometryType.VISUAL, _package_dirs(urdf))
        if self.lock:
            _, geom = pin.buildReducedModel(full, geom, self.lock, self.q_ref)
        out, used = [], set()
        for obj in geom.geometryObjects:
            shape = self._shape(obj)
            if shape is None:
                continue
            j = obj.parentJoint
            base = "world/robot/joints/" + ("base" if j == 0 else self.model.names[j])
            leaf = _slug(obj.name) or "geometry"
            while leaf in used:
                leaf += "_"
            used.add(leaf)
            kind, arrays = shape
            color = (np.clip(np.asarray(obj.meshColor, float), 0, 1) * 255).astype(np.uint8)
            if tuple(color[:3]) == (0, 0, 0) or color[3] == 0:
                color = np.array([180, 180, 180, 255], np.uint8)
            out.append((f"{base}/visual_geometries/{leaf}", kind, obj.placement.translation.copy(),
                        obj.placement.rotation.copy(), color, arrays, obj.name))
        return out

    @staticmethod
    def _shape(obj):
        g = obj.geometry
        kind = type(g).__name__
        if hasattr(g, "vertices") and hasattr(g, "tri_indices") and g.num_tris > 0:
            v = np.asarray(g.vertices(), float)
            tri = g.tri_indices
            f = np.array([(t[0], t[1], t[2]) for t in map(tri, range(g.num_tris))], np.uint32).reshape(-1, 3)
            return "mesh", {"v": v.astype(np.float32), "f": f, "n": _vertex_normals(v, f).astype(np.float32)}
        if kind == "Box":
            return "box", {"half": np.asarray(g.halfSide, float)}
        if kind == "Sphere":
            return "sphere", {"r": np.array([g.radius])}
        if kind == "Cylinder":
            return "cylinder", {"r": np.array([g.radius]), "len": np.array([2.0 * g.halfLength])}
        return None   # other primitives (capsules, cones, planes): not drawn

    @staticmethod
    def _archetype(kind: str, color, a: dict):
        import rerun as rr
        if kind == "mesh":
            return rr.Mesh3D(vertex_positions=a["v"], triangle_indices=a["f"], vertex_normals=a["n"],
                             albedo_factor=color)
        if kind == "box":
            return rr.Boxes3D(half_sizes=[a["half"]], colors=[color], fill_mode="solid")
        if kind == "sphere":
            return rr.Ellipsoids3D(half_sizes=[[float(a["r"][0])] * 3], colors=[color], fill_mode="solid")
        return rr.Cylinders3D(lengths=[float(a["len"][0])], radii=[float(a["r"][0])], colors=[color], fill_mode="solid")

    @classmethod
    def of(cls, robot) -> Visuals:
        """The robot's visuals, built once per (URDF, joints, reference posture) and then cached."""
        key = (str(Path(robot.urdf).resolve()), tuple(robot.joint_names),
               None if robot.q_reference is None else tuple(np.round(robot.q_reference, 12)))
        if key not in _VISUALS:
            _VISUALS[key] = cls(robot)
        return _VISUALS[key]

    def log_static(self, rec) -> None:
        """Every geometry, static, in its joint's frame."""
        import rerun as rr
        from scipy.spatial.transform import Rotation
        for path, kind, t, R, color, arrays, _ in self.shapes:
            rec.log(path, rr.Transform3D(translation=t, quaternion=Rotation.from_matrix(R).as_quat()),
                    self._archetype(kind, color, arrays), static=True)

    def placements(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World placements of the model's joints for joint states q (T, n): translations (T, J, 3) [m]
        and quaternions (T, J, 4) (x, y, z, w), J = len(self.joints)."""
        import pinocchio as pin
        from scipy.spatial.transform import Rotation
        q = np.atleast_2d(q)
        T, J = len(q), len(self.joints)
        pos, rot = np.empty((T, J, 3)), np.empty((T, J, 3, 3))
        for k, qk in enumerate(q):
            pin.forwardKinematics(self.model, self.data, qk)
            for i, j in enumerate(self.joints):
                M = self.data.oMi[j]
                pos[k, i], rot[k, i] = M.translation, M.rotation
        return pos, Rotation.from_matrix(rot.reshape(-1, 3, 3)).as_quat().reshape(T, J, 4)

    def send(self, rec, t: np.ndarray, q: np.ndarray) -> None:
        """The joints' placements at times t (T,) [s] for joint states q (T, n), one send_columns per joint."""
        import rerun as rr
        if not len(t):
            return
        pos, quat = self.placements(q)
        idx = [rr.TimeColumn(TIMELINE, duration=np.asarray(t, float))]
        for i, j in enumerate(self.joints):
            rec.send_columns(f"world/robot/joints/{self.model.names[j]}", indexes=idx,
                             columns=rr.Transform3D.columns(translation=pos[:, i], quaternion=quat[:, i]))


def log_robot(rec, robot, t: np.ndarray, q: np.ndarray, *, rate: float = 30.0) -> None:
    """The robot's meshes (static) and its joints' placements at ``rate`` [Hz] on sim_time, for
    times t (T,) [s] and joint states q (T, nq) [rad]."""
    vis = Visuals.of(robot)
    vis.log_static(rec)
    step = max(1, int(round(1.0 / (rate * max(1e-9, float(np.median(np.diff(t))) if len(t) > 1 else 1.0)))))
    idx = np.arange(0, len(t), step)
    vis.send(rec, t[idx], q[idx])


def style_joints(rec, robot, roles=("robot",), n_demos: int = 0, demo_entities: int = 0) -> None:
    """The series styles (static) of every limb's joint entities: each joint its colour; per role a
    width, an opacity and legend names "j{k} ..." (k 1-based in the model's order). n_demos: demos on
    one clock (one entity ``demos`` of n_demos lines per joint); demo_entities: demos each on its own
    clock (entities ``demo{d}``)."""
    import rerun as rr
    colors = joint_colors(robot.nq)
    for limb, idx in robot.limbs.items():
        base = f"joints/{_slug(limb)}"
        c = [colors[k] for k in idx]
        if "robot" in roles:
            rec.log(f"{base}/robot", rr.SeriesLines(colors=c, widths=[1.5] * len(idx),
                                                    names=[f"j{k + 1} {robot.joint_names[k]}" for k in idx]),
                    static=True)
        if "ds" in roles:
            rec.log(f"{base}/ds", rr.SeriesLines(colors=[[*x, 110] for x in c], widths=[5.0] * len(idx),
                                                 names=[f"j{k + 1} DS" for k in idx]), static=True)
        if n_demos:   # columns: demo 0's joints, demo 1's, ...
            rec.log(f"{base}/demos", rr.SeriesLines(colors=[[*x, 90] for x in c] * n_demos,
                                                    widths=[0.8] * len(idx) * n_demos,
                                                    names=[f"j{k + 1} demos" for k in idx] * n_demos), static=True)
        for d in range(demo_entities):
            rec.log(f"{base}/demo{d}", rr.SeriesLines(colors=[[*x, 90] for x in c], widths=[0.8] * len(idx),
                                                      names=[f"j{k + 1} demos" for k in idx]), static=True)
    rec.log("control/torque", rr.SeriesLines(colors=colors, widths=[1.0] * robot.nq,
                                             names=[f"τ{k + 1}" for k in range(robot.nq)]), static=True)


def _columns(rec, path: str, t: np.ndarray, y: np.ndarray) -> None:
    import rerun as rr
    rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(t, float))],
                     columns=rr.Scalars.columns(scalars=y))


def log_simulation(rec, robot, demos, result, *, robot_rate: float = 30.0) -> dict:
    """Everything of one simulated run (see the module's entities); returns the run's figures
    (for two-arm robots the largest drift of the hands' relative pose, [m] and [rad])."""
    import rerun as rr
    if not getattr(rec, "_lpvds_own_blueprint", False):   # not opened with it (viz.recording_blueprint)
        rec.send_blueprint(blueprint(robot))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    demo_poses = [ee_poses(robot, x[::10]) for x in demos.x] if demos is not None else []
    plan_poses = ee_poses(robot, result.plan[::5]) if len(result.plan) else None
    robot_poses = ee_poses(robot, result.q[::50])
    for limb in robot.ees:
        s = _slug(limb)
        if demo_poses:
            rec.log(f"world/paths/{s}/demos", rr.LineStrips3D([p[limb][0] for p in demo_poses], colors=[RED],
                                                             radii=0.002), static=True)
        if plan_poses is not None:
            rec.log(f"world/paths/{s}/ds", rr.LineStrips3D([plan_poses[limb][0]], colors=[BLUE], radii=0.003),
                    static=True)
        rec.log(f"world/paths/{s}/robot", rr.LineStrips3D([robot_poses[limb][0]], colors=[BLACK], radii=0.0025),
                static=True)
    # demos on one clock: one entity of D·k lines per limb; else one entity per demo
    shared = demos is not None and all(len(t) == len(demos.t[0]) and np.allclose(t - t[0], demos.t[0] - demos.t[0][0])
                                       for t in demos.t)
    n_demos = 0 if demos is None else demos.n_demos
    style_joints(rec, robot, ("robot", "ds") if len(result.plan) else ("robot",), n_demos if shared else 0,
                 0 if shared else n_demos)
    for limb, idx in robot.limbs.items():
        base = f"joints/{_slug(limb)}"
        if shared:
            _columns(rec, f"{base}/demos", demos.t[0] - demos.t[0][0], np.concatenate([x[:, idx] for x in demos.x], 1))
        elif demos is not None:
            for d, (x, t) in enumerate(zip(demos.x, demos.t)):
                _columns(rec, f"{base}/demo{d}", t - t[0], x[:, idx])
        if len(result.plan):
            _columns(rec, f"{base}/ds", result.plan_t, result.plan[:, idx])
        _columns(rec, f"{base}/robot", result.t, result.q[:, idx])
    _columns(rec, "control/torque", result.t, result.tau)
    if len(result.plan):
        ref = np.array([np.interp(result.t, result.plan_t, result.plan[:, k]) for k in range(result.q.shape[1])]).T
        _series(rec, "control/tracking_error", result.t, np.linalg.norm(ref - result.q, axis=1), BLACK, 1.5,
                "‖q_DS − q‖")
    figures, every = {}, 10
    if _two_arms(robot):   # two arms: the hands' relative pose, from the start (a demo's start: the grasp's)
        dp, ang = relative_drift(robot, result.q[::every])
        _series(rec, "control/relative/position_mm", result.t[::every], dp * 1e3, BLACK, 1.5, "position [mm]")
        _series(rec, "control/relative/angle_deg", result.t[::every], np.degrees(ang), GREY, 1.5, "angle [°]")
        figures = {"relative_drift_m": float(dp.max()), "relative_drift_rad": float(ang.max())}
    if _two_legs(robot):   # humanoid, pelvis fixed: do the feet keep their relative pose?
        dp, ang = relative_drift(robot, result.q[::every], pair=("left leg", "right leg"))
        _series(rec, "control/feet/position_mm", result.t[::every], dp * 1e3, BLACK, 1.5, "position [mm]")
        _series(rec, "control/feet/angle_deg", result.t[::every], np.degrees(ang), GREY, 1.5, "angle [°]")
        figures = {"feet_drift_m": float(dp.max()), "feet_drift_rad": float(ang.max())}
        if robot.name == "g1" and robot.nq == 29:
            from lpvds.runtime.multilimb import g1_com_margin
            figures["com_margin_m"] = float(g1_com_margin(result.q[::every]).min())
    log_robot(rec, robot, result.t, result.q, rate=robot_rate)
    return figures


class RobotLog:
    """The live runtime's robot-specific entities for any robot but the Panda (``runtime.live.LiveLogger``
    calls it): the blueprint, the meshes, the joint series per limb, every end effector's path so far
    (the last ``path_s`` seconds at ``path_hz``, re-sent every ``path_every_s``) and the plan of each
    field swapped in (``plan``: blue, from where the robot was)."""

    def __init__(self, rec, robot, *, path_hz: float = 20.0, path_s: float = 60.0, path_every_s: float = 0.5):
        import rerun as rr
        self.rec, self.robot, self.rr = rec, robot, rr
        self.path_hz, self.path_every_s = path_hz, path_every_s
        self.path_max = int(path_s * path_hz)
        self.vis = Visuals.of(robot)
        self.where = [(f"joints/{_slug(limb)}/robot", idx) for limb, idx in robot.limbs.items()]
        self.paths = {limb: [] for limb in robot.ees}
        self._last_path_t = -np.inf
        self._last_path_sample = -np.inf
        if not getattr(rec, "_lpvds_own_blueprint", False):
            rec.send_blueprint(blueprint(robot, runtime=True))
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        style_joints(rec, robot, ("robot",))
        self.vis.log_static(rec)

    def plan(self, t: float, field, q: np.ndarray, v_max: np.ndarray, seconds: float = 30.0) -> None:
        """The DS plan from q (the field integrated, velocities clipped to v_max, until it converges or
        ``seconds``): every end effector's path on world/paths/{limb}/ds from time t [s] on; q (nq,)
        [rad], v_max (nq,) [rad/s]."""
        import rerun as rr

        from lpvds.runtime.simulation import plan_trajectory
        target = field.target
        plan = plan_trajectory(lambda x: np.minimum(np.maximum(field(x), -v_max), v_max), q, target, seconds, 0.05)
        self.rec.set_time(TIMELINE, duration=float(t))
        for limb, (pos, _) in ee_poses(self.robot, plan[::2]).items():
            self.rec.log(f"world/paths/{_slug(limb)}/ds", rr.LineStrips3D([pos], colors=[BLUE], radii=0.003))

    def send(self, t: np.ndarray, q: np.ndarray, mesh_idx) -> None:
        """A batch of samples: times t (T,) [s], joint states q (T, n); meshes at the samples mesh_idx."""
        import rerun as rr
        for path, idx in self.where:
            _columns(self.rec, path, t, q[:, idx])
        if len(mesh_idx):
            self.vis.send(self.rec, t[mesh_idx], q[mesh_idx])
        keep = []
        for i, ti in enumerate(t):
            if ti - self._last_path_sample >= 1.0 / self.path_hz - 1e-9:
                keep.append(i)
                self._last_path_sample = ti
        if keep:
            for limb, (pos, _) in ee_poses(self.robot, q[keep]).items():
                self.paths[limb].extend(pos)
                del self.paths[limb][:-self.path_max]
        if t[-1] - self._last_path_t >= self.path_every_s:
            self._last_path_t = t[-1]
            self.rec.set_time(TIMELINE, duration=float(t[-1]))
            for limb, pts in self.paths.items():
                if len(pts) > 1:
                    self.rec.log(f"world/paths/{_slug(limb)}/robot",
                                 rr.LineStrips3D([np.array(pts)], colors=[BLACK], radii=0.0025))
