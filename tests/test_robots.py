"""Any robot in the runtime and in simulate: the gains (stable 1 kHz loops at postures they were not
chosen at), the meshes from Pinocchio's visual model (placed as Pinocchio's own geometry placements
of the full model put them), `lpvds runtime --robot baxter` fed over real Zenoh (router, worker,
`lpvds learn --publish` of Baxter carry demos) moving both arms, with its Rerun recording read back
(one view and one entity per limb, an end-effector path per hand, no empty view), and `lpvds simulate
--robot FILE.urdf`. Every `lpvds ...` line here is a command of the README note, run as typed."""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")
pytest.importorskip("rerun")

from lpvds.examples import OPENBOX  # noqa: E402
from lpvds.runtime.robot import _closed_loop_radii, load_robot, robot_urdf  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LPVDS = str(Path(sys.executable).with_name("lpvds"))
ENV = dict(os.environ, TELEMETRY_ENABLED="false", PYTHONPATH=str(ROOT))
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="loopback processes on Linux")
PORT = 7447   # the note's commands use it; another free port when it is taken


def note_commands(ep: str) -> list[str]:
    """The README note's Baxter runtime block (with its endpoint), one command per line."""
    return ["lpvds demos carry --robot baxter --demos 4 --out carry.npz",
            f"lpvds router --listen {ep}",
            f"lpvds worker --connect {ep}",
            f"lpvds runtime --connect {ep} --robot baxter --model carry --rrd baxter.rrd",
            f"lpvds learn carry.npz --out carry-model.npz --connect {ep} --publish carry"]


#: the note's simulate block: a URDF file given by its path (here a copy of example-robot-data's Panda)
SIMULATE_URDF = ["lpvds learn lpvds/examples/openbox.npz --workers 0 --out box.npz",
                 "lpvds simulate box.npz --robot ./myarm.urdf --rrd myarm.rrd --json"]


def test_gains_stable_at_postures_they_were_not_chosen_at(tmp_path):
    """K = M̄ ω², D = 2 M̄ ω, M̄_ii the lightest diagonal inertia over the sampled postures: both 1 kHz
    loops (plan: K, D; reactive: computed torque on the velocity error), linearised at 40 fresh postures, have
    every eigenvalue inside the unit circle; for a URDF file too."""
    urdf = tmp_path / "myarm.urdf"
    urdf.write_text(robot_urdf("panda").read_text())
    rng = np.random.default_rng(123)
    for name in ("baxter", "g1", "talos", str(urdf)):
        r = load_robot(name)
        assert r.gains["omega"] > 0 and r.gains["rho_plan"] < 1 and r.gains["rho_reactive"] < 1
        m_bar = r.stiffness / r.gains["omega"] ** 2
        np.testing.assert_allclose(r.damping, 2 * m_bar * r.gains["omega"], rtol=1e-12)
        assert (m_bar >= r.model.armature - 1e-12).all()      # the rotor inertia is a floor
        for _ in range(40):
            q = rng.uniform(r.q_min, r.q_max)
            M = pin.crba(r.model, r.data, q).copy()
            M = np.triu(M) + np.triu(M, 1).T
            rho_plan, rho_reactive = _closed_loop_radii(M, r.stiffness, r.damping, 1e-3)
            assert rho_plan < 1 and rho_reactive < 1, (name, rho_plan, rho_reactive)
    assert load_robot("panda").gains == {}   # the Panda keeps libfranka's


def test_meshes_are_where_pinocchio_puts_them():
    """Every visual geometry of G1 with only its arms free (legs and waist locked, a knee bent):
    its world pose from the reduced model's joint placement times its placement equals the full
    model's geometry placement (pinocchio.updateGeometryPlacements) at the same posture."""
    from lpvds.runtime.limbs import Visuals, _package_dirs
    g1 = load_robot("g1")
    arms = tuple(j for j in g1.joint_names if "shoulder" in j or "elbow" in j or "wrist" in j)
    robot = load_robot("g1", joints=arms, reference={"left_knee_joint": 0.6, "waist_yaw_joint": 0.3})
    vis = Visuals(robot)
    assert len(vis.shapes) > 20 and {s[1] for s in vis.shapes} == {"mesh"}
    full = pin.buildModelFromUrdf(str(robot.urdf))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        geom = pin.buildGeomFromUrdf(full, str(robot.urdf), pin.GeometryType.VISUAL, _package_dirs(robot.urdf))
    q = np.random.default_rng(0).uniform(robot.q_min, robot.q_max)
    q_full = robot.q_reference.copy()
    for k, j in enumerate(robot.joint_names):
        q_full[full.joints[full.getJointId(j)].idx_q] = q[k]
    data, gdata = full.createData(), geom.createData()
    pin.forwardKinematics(full, data, q_full)
    pin.updateGeometryPlacements(full, data, geom, gdata)
    want = {geom.geometryObjects[i].name: gdata.oMg[i] for i in range(geom.ngeoms)}
    pos, quat = vis.placements(q[None])
    from scipy.spatial.transform import Rotation
    for entity, kind, t, R, color, arrays, name in vis.shapes:
        joint = entity.split("/")[3]
        if joint == "base":
            Mj = pin.SE3.Identity()
        else:
            i = vis.joints.index(vis.model.getJointId(joint))
            Mj = pin.SE3(Rotation.from_quat(quat[0, i]).as_matrix(), pos[0, i])
        M = Mj * pin.SE3(R, t)
        assert np.allclose(M.translation, want[name].translation, atol=1e-9), name
        assert np.allclose(M.rotation, want[name].rotation, atol=1e-9), name
        assert arrays["v"].shape[1] == 3 and arrays["f"].max() < len(arrays["v"])
    # (the locked legs and waist are drawn at the reference posture, bent knee included: compared above)
    assert robot.nq == 14 and set(robot.limbs) == {"left arm", "right arm"}


def _read_rrd(path: Path):
    """(data rows per entity, data values per entity (lists of the component's values), blueprint columns)."""
    from rerun.chunk import RrdReader
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = RrdReader(path)
    rows, values, bp = {}, {}, []
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        if chunk.is_static:   # static data (meshes, paths of a finished run) count one row each
            if any(n.split(":")[0] in ("LineStrips3D", "Mesh3D", "Scalars") for n in batch.schema.names if ":" in n):
                rows.setdefault(chunk.entity_path, 0)
                rows[chunk.entity_path] += chunk.num_rows
            continue
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        for col in ("Scalars:scalars", "LineStrips3D:strips"):
            if col in batch.schema.names:
                values.setdefault(chunk.entity_path, []).extend(batch.column(col).to_pylist())
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            bp.append({n: batch.column(n).to_pylist() for n in batch.schema.names if ":" in n})
    return rows, values, bp


def _views(bp) -> dict:
    """{view name: (class, origin)} of a blueprint."""
    def first(v):
        while isinstance(v, list):
            v = v[0] if v else None
        return v
    out = {}
    for c in bp:
        if "ViewBlueprint:display_name" in c and "ViewBlueprint:space_origin" in c:
            out[first(c["ViewBlueprint:display_name"])] = (first(c.get("ViewBlueprint:class_identifier")),
                                                            first(c["ViewBlueprint:space_origin"]))
    return out


def _free(port: int) -> bool:
    import socket
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


class Lines:
    """A process's merged stdout and stderr, line by line, as they come; ``wait`` for a pattern."""

    def __init__(self, proc: subprocess.Popen):
        self.proc, self.seen, self.q = proc, [], queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.seen.append(line.rstrip("\n"))
            self.q.put(line.rstrip("\n"))
        self.q.put(None)

    def wait(self, pattern: str, timeout: float = 60.0) -> re.Match:
        rx, deadline = re.compile(pattern), time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.q.get(timeout=0.2)
            except queue.Empty:
                continue
            if line is None:
                break
            if m := rx.search(line):
                return m
        raise AssertionError(f"no line matching {pattern!r} (exit {self.proc.poll()}):\n" + "\n".join(self.seen[-40:]))


def _start(procs, cmd: str, cwd: Path):
    argv = cmd.split()
    argv[0] = LPVDS
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True,
                         bufsize=1, cwd=cwd, env=ENV)
    procs.append(p)
    return Lines(p)


def test_runtime_drives_baxter_over_zenoh(tmp_path, procs):
    from lpvds.coordinator.local_workers import free_loopback_port
    ep = f"tcp/127.0.0.1:{PORT if _free(PORT) else free_loopback_port()}"
    demos_cmd, router_cmd, worker_cmd, runtime_cmd, learn_cmd = note_commands(ep)
    demos = subprocess.Popen([LPVDS, *demos_cmd.split()[1:]], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, cwd=tmp_path, env=ENV)
    router = _start(procs, router_cmd, tmp_path)
    router.wait("listening on")
    _start(procs, worker_cmd, tmp_path)
    runtime = _start(procs, runtime_cmd, tmp_path)
    runtime.wait(r"waiting for certified models on lpvds/model/carry")
    out, _ = demos.communicate(timeout=120)
    assert demos.returncode == 0, out
    learn = subprocess.run([LPVDS, *learn_cmd.split()[1:]], capture_output=True, text=True, cwd=tmp_path, env=ENV,
                           timeout=180)
    assert learn.returncode == 0, learn.stdout + learn.stderr
    seq = int(re.search(r"^model #(\d+) published on lpvds/model/carry$", learn.stdout, re.M).group(1))
    runtime.wait(rf"model #{seq} from carry-model.npz accepted: certificate re-checked here: certified")
    runtime.wait(rf"driving the baxter with model #{seq}")
    runtime.wait(rf"reached the target of #{seq}", timeout=60)   # paced at 1 kHz: the demos last 3.5-5 s
    runtime.proc.send_signal(signal.SIGINT)
    assert runtime.proc.wait(30) == 0, "\n".join(runtime.seen[-20:])
    runtime.wait(r"rerun recording written to baxter.rrd")
    m = runtime.wait(r"stopped after \S+ s simulated \((\d+) steps\): (\d+) deadline misses, step p50 (\d+) µs, "
                     r"p99 (\d+) µs; models accepted 1, refused 0")
    steps, misses, p50, p99 = map(int, m.groups())
    print(f"\nbaxter runtime: {steps} steps, {misses} deadline misses, step p50 {p50} µs, p99 {p99} µs")

    rows, values, bp = _read_rrd(tmp_path / "baxter.rrd")
    robot = load_robot("baxter")
    z = np.load(tmp_path / "carry.npz")
    start, target = z["q"][0, 0], z["q_target"]
    from lpvds.runtime.limbs import ee_poses
    at_target = {limb: pos[0] for limb, (pos, _) in ee_poses(robot, target[None]).items()}
    for limb, idx in robot.limbs.items():
        s = limb.replace(" ", "_")
        path = f"/joints/{s}/robot"   # 100 Hz, one entity per limb: a line per joint
        assert abs(rows[path] - steps / 10) <= 1, (path, rows.get(path), steps)
        q = np.array(values[path], float)
        assert q.shape[1] == len(idx) == 7
        assert np.abs(q[0] - start[idx]).max() < 1e-3 and np.abs(q[-1] - target[idx]).max() < 5e-3, (limb, q[[0, -1]])
        assert np.ptp(q, axis=0).max() > 0.1, (limb, np.ptp(q, axis=0))   # both arms move
        strips = values[f"/world/paths/{s}/robot"]   # the hand's path so far, re-sent every 0.5 s: one strip a row
        last = np.array(strips[-1][0], float)
        assert len(strips) >= 2 and last.shape[1] == 3 and np.linalg.norm(last[-1] - last[0]) > 0.05, (limb, last[[0, -1]])
        plan = np.array(values[f"/world/paths/{s}/ds"][-1][0], float)   # the DS plan from the start, in blue
        # it starts where the robot's path does and ends at the hand's pose at the target (the robot's path
        # is re-sent every 0.5 s: its last strip may end short of where the run stopped)
        assert np.linalg.norm(plan[0] - last[0]) < 0.01 and np.linalg.norm(plan[-1] - at_target[limb]) < 0.01, \
            (limb, plan[[0, -1]])
        assert rows[f"/world/robot/joints/{robot.joint_names[idx[0]]}"] >= steps / 30 - 1   # the meshes move
    views = _views(bp)
    per_limb = {o: n for n, (c, o) in views.items() if o.startswith("joints")}
    assert per_limb == {"joints/left_arm": "left arm: joints 1-7 [rad] vs time [s]",
                        "joints/right_arm": "right arm: joints 8-14 [rad] vs time [s]"}, views
    entities = {p.lstrip("/") for p in rows}
    for name, (cls, origin) in views.items():   # no empty view: every origin has data under it
        assert any(e == origin or e.startswith(origin.rstrip("/") + "/") for e in entities), (name, origin)


def test_simulate_a_urdf_file(tmp_path, capsys):
    (tmp_path / "lpvds" / "examples").mkdir(parents=True)
    (tmp_path / "lpvds" / "examples" / "openbox.npz").write_bytes(OPENBOX.read_bytes())   # as in a clone
    (tmp_path / "myarm.urdf").write_text(robot_urdf("panda").read_text())   # package:// meshes, resolved by Pinocchio
    for cmd in SIMULATE_URDF:
        r = subprocess.run([LPVDS, *cmd.split()[1:]], capture_output=True, text=True, cwd=tmp_path, env=ENV, timeout=180)
        assert r.returncode == 0, (cmd, r.stdout + r.stderr)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["robot"] == "myarm" and out["converged"] and out["max_torque_ratio"] < 1
    assert "Could not resolve package URI" not in r.stderr
    rows, values, bp = _read_rrd(tmp_path / "myarm.rrd")
    assert np.array(values["/joints/arm/robot"], float).shape == (rows["/joints/arm/robot"], 7)
    for k in range(1, 8):
        assert rows[f"/world/robot/joints/panda_joint{k}"] > 0
    assert rows["/world/paths/arm/robot"] == rows["/world/paths/arm/ds"] == 1                   # the hand's paths
    assert sum(1 for p in rows if "/visual_geometries/" in p) == 11                           # every mesh of the URDF
    views = _views(bp)
    assert {o for _, o in views.values() if o.startswith("joints")} == {"joints/arm"}, views
    # a URDF whose joint declares no effort limit (torques would be clipped to 0): refused, exit 2, nothing written
    from lpvds.cli import main
    text = (tmp_path / "myarm.urdf").read_text()
    (tmp_path / "bad.urdf").write_text(re.sub(r'(name="panda_joint4".*?effort=")[0-9.]+', r"\g<1>0", text, count=1,
                                              flags=re.S))
    assert main(["simulate", str(tmp_path / "box.npz"), "--robot", str(tmp_path / "bad.urdf"),
                 "--rrd", str(tmp_path / "bad.rrd")]) == 2
    assert "joint 'panda_joint4' declares no effort limit" in capsys.readouterr().err
    assert not (tmp_path / "bad.rrd").exists()


def test_runtime_on_a_humanoid_in_process(tmp_path):
    """The loop and its live logger on G1 (29 joints, pelvis fixed), paced: a view and an entity per
    limb (legs, waist, arms), a path per end effector, the meshes moving; the robot converges."""
    import threading

    from lpvds.runtime import viz
    from lpvds.runtime.live import Field, LiveLogger, Runtime, runtime_robot
    robot = runtime_robot("g1")
    target = np.clip(np.zeros(robot.nq), robot.q_min, robot.q_max)
    q0 = np.clip(target + 0.15, robot.q_min, robot.q_max)

    class Linear:   # a stable field q̇ = −(q − q*), V = ‖q − q*‖²: enough for the loop and the logger
        n = robot.nq

        def f(self, q):
            return -(q - target)

        def dV(self, q):
            return 2 * (q - target)
    m = Linear()
    m.target = target
    rec = viz.open_recording(rrd=tmp_path / "g1.rrd", kind=viz.recording_blueprint(robot, runtime=True))
    logger = LiveLogger(rec, robot, robot.nq)
    rt = Runtime(robot, q0, Field(m, 1, "linear", target), say=logger.event)
    logger.start(rt)
    logger.event("driving the g1 with a linear field")   # the runtime's first line (live.run says it)
    rt.run(threading.Event(), seconds=3.0, pace=True)   # paced: the logger's 0.1 s batches see the whole run
    logger.stop()
    viz.close_recording(rec)
    assert np.linalg.norm(rt.q - target) < 0.1 * np.linalg.norm(q0 - target)
    rows, values, bp = _read_rrd(tmp_path / "g1.rrd")
    views = _views(bp)
    limbs = {o for _, o in views.values() if o.startswith("joints/")}
    assert limbs == {"joints/left_leg", "joints/right_leg", "joints/waist", "joints/left_arm", "joints/right_arm"}
    for limb, idx in robot.limbs.items():
        s = limb.replace(" ", "_")
        assert np.array(values[f"/joints/{s}/robot"], float).shape == (rows[f"/joints/{s}/robot"], len(idx))
        assert rows[f"/world/paths/{s}/robot"] >= 2 and rows[f"/world/paths/{s}/ds"] == 1   # robot so far; the plan
        assert rows[f"/world/robot/joints/{robot.joint_names[idx[-1]]}"] >= 3000 / 30 - 1
    entities = {p.lstrip("/") for p in rows}
    for name, (cls, origin) in views.items():   # no empty view
        assert any(e == origin or e.startswith(origin.rstrip("/") + "/") for e in entities), (name, origin)
    assert len(bp) and not any(o.startswith("joints/j") for _, o in views.values())   # no Panda-shaped views


def test_runtime_robot_flags_refused_before_any_work(capsys):
    from lpvds.cli import main
    assert main(["runtime", "--robot", "nosuch"]) == 2
    assert "robot 'nosuch': no such URDF file" in capsys.readouterr().err
    assert main(["runtime", "--robot", "baxter", "--joints", "left_s0,elbow_of_nobody"]) == 2
    assert "elbow_of_nobody" in capsys.readouterr().err
    assert main(["runtime", "--robot", "panda", "--joints", "panda_joint1"]) == 2
    assert "--joints" in capsys.readouterr().err
    # --joints: those joints driven, in the URDF's order, the rest locked (G1's arms: two limbs of 7)
    from lpvds.runtime.live import runtime_robot
    arms = [j for j in load_robot("g1").joint_names if "shoulder" in j or "elbow" in j or "wrist" in j]
    upper = runtime_robot("g1", ",".join(arms))
    assert list(upper.joint_names) == arms and upper.nq == 14 and set(upper.limbs) == {"left arm", "right arm"}


@pytest.mark.parametrize("name", ["baxter", "panda"])
def test_the_reactive_loop_drives_every_velocity_error_down_at_its_rate(name):
    """Computed-torque velocity tracking: from rest, a constant q̇_d is reached with the error of every
    joint decaying as (1 − λ dt)^k, whatever the posture's inertia couples (checked at 4 postures
    whose gravity leaves room, the command kept inside the effort limits)."""
    from lpvds.runtime.robot import REACTIVE_RATE, robot_for
    from lpvds.runtime.simulation import advance, reactive_torque
    robot = robot_for(name, 14 if name == "baxter" else 7)
    rng = np.random.default_rng(0)
    lo, hi = robot.q_min, robot.q_max
    import pinocchio as pin
    held = 0
    while held < 4:     # postures the arm can hold with room to spare (Baxter's URDF has no shoulder springs)
        q = rng.uniform(lo + 0.2 * (hi - lo), hi - 0.2 * (hi - lo))
        if (np.abs(pin.computeGeneralizedGravity(robot.model, robot.data, q)) > 0.7 * robot.tau_max).any():
            continue
        held += 1
        v, vd = np.zeros(len(q)), rng.uniform(-0.02, 0.02, len(q))
        for _ in range(20):
            tau = reactive_torque(robot, q, v, vd)
            assert (np.abs(tau) < robot.tau_max).all()
            q, v = advance(robot, q, v, tau)
        expected = (1.0 - 1e-3 * REACTIVE_RATE) ** 20 * np.abs(vd)
        assert np.allclose(np.abs(vd - v), expected, rtol=0.05, atol=1e-6)
