"""Baxter carry in the grasp's coordinates (lpvds.chain, runtime.chain): the closed chain's kinematics
checked against finite differences and forward kinematics computed here, the data fields' validation,
and the README's commands as typed: the DS learned on the joints the grasp leaves free keeps the hands'
relative pose along its rollout (to IK precision), and the executed run within the issue's 1 cm and 2°."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

from lpvds.chain import ChainSpec  # noqa: E402
from lpvds.data import load_demos  # noqa: E402
from lpvds.errors import DataError  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402

#: the README's block, as typed
NOTE = ["lpvds demos carry --robot baxter --coordinates grasp --out grasp.npz",
        "lpvds learn grasp.npz --out grasp-model.npz",
        "lpvds simulate grasp-model.npz --data grasp.npz --start 1 --json",
        "lpvds simulate grasp-model.npz --data grasp.npz --start 2 --mode reactive --json",
        "lpvds check grasp-model.npz grasp.npz --json"]
#: the README's block for joint demos of one's own (here the generated ones on every joint)
CONVERT = ["lpvds demos carry --robot baxter --out carry.npz",
           "lpvds grasp carry.npz --out carry-grasp.npz"]
#: the README's multi-limb block: joint demos of both hands, learned with the defaults
DEFAULT = ["lpvds demos carry --robot baxter --out carry.npz",
           "lpvds learn carry.npz --out carry-model.npz",
           "lpvds simulate carry-model.npz --data carry.npz --start 1 --json",
           "lpvds simulate carry-model.npz --data carry.npz --start 2 --mode reactive --json"]


def typed(line: str, cwd, timeout=300):
    assert line.startswith("lpvds ")
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *line.split()[1:]], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


def last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("grasp")
    for line in NOTE[:2]:
        r = typed(line, folder)
        assert r.returncode == 0, line + "\n" + r.stdout + r.stderr
    return folder


@pytest.fixture(scope="module")
def chain(folder):
    from lpvds.runtime.chain import ClosedChain
    return ClosedChain(load_demos(folder / "grasp.npz").chain)


def hands_relative(robot, q: np.ndarray):
    """The right gripper's pose in the left gripper's frame at q (14,), by forward kinematics here."""
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    L, R = data.oMf[robot.model.getFrameId("left_gripper")], data.oMf[robot.model.getFrameId("right_gripper")]
    return L.inverse() * R


def test_the_data_are_the_free_joints_and_map_back_to_every_joint(folder, chain):
    demos = load_demos(folder / "grasp.npz")
    raw = np.load(folder / "grasp.npz")
    assert demos.n == 8 and demos.robot == "baxter" and demos.chain is not None
    assert len(demos.chain.follower) == 6 and set(demos.names) == set(demos.chain.joints) - set(demos.chain.follower)
    # the free state maps back to the demos' joints (the IK branch of the demos), to the demos' own IK
    # tolerance (their grasp holds to 1e-6 m, 1e-5 rad: the joints agree to a few of that)
    for d in range(demos.n_demos):
        Q = chain.joints_along(demos.x[d])
        assert np.abs(Q - raw["q_joints"][d]).max() < 1e-5
    assert np.allclose(chain.q_target[chain.free], demos.target)


def test_the_default_layout_of_a_chain_is_one_mechanism(folder):
    from lpvds.model import Model
    model = Model.load(folder / "grasp-model.npz")
    assert model.layout.name == "monolithic" and len(model.layout.subsystems) == 1 and model.n == 8
    assert model.provenance["chain"]["robot"] == "baxter"


def test_the_default_learns_two_hands_holding_one_object_in_the_grasps_coordinates(folder, capsys):
    """Joint demos of Baxter's two hands holding one box, learned with the defaults: the learner finds the
    grasp (said in one line, with the override), learns the 8 free joints, and simulate, given the joint
    demos, keeps the hands' relative pose within the issue's 1 cm and 2° in plan and reactive mode.
    The same data on all 14 joints (--coordinates joints) is what the grasp saves the user from."""
    for line in DEFAULT[:2]:
        r = typed(line, folder)
        assert r.returncode == 0, line + "\n" + r.stdout + r.stderr
    assert "coordinates: the grasp's (the baxter's right arm and left arm keep one relative pose" in r.stdout
    assert "--coordinates joints learns all 14" in r.stdout and "layout: monolithic, the default" in r.stdout
    from lpvds.model import Model
    model = Model.load(folder / "carry-model.npz")
    assert model.n == 8 and model.certified and model.provenance["chain"]["robot"] == "baxter"
    for line in DEFAULT[2:]:
        r = typed(line, folder)
        assert r.returncode == 0, line + "\n" + r.stderr
        out = last_json(r.stdout)
        assert out["converged"] and out["robot"] == "baxter"
        assert out["relative_drift_mm"] < 10.0 and out["relative_drift_deg"] < 2.0, out
    # check takes the joint demos too, and finds the model learned from them
    r = typed("lpvds check carry-model.npz carry.npz --json", folder)
    assert r.returncode == 0 and last_json(r.stdout)["learned_from_data"] is True, r.stdout + r.stderr
    # --coordinates grasp on demos whose hands let go: exit 2 naming why; nothing written
    arrays = dict(np.load(folder / "carry.npz"))
    arrays["q"] = arrays["q"].copy()
    arrays["q"][1, 150:, 3] += 0.05
    np.savez(folder / "loose.npz", **arrays)
    r = typed("lpvds learn loose.npz --coordinates grasp --out loose-model.npz", folder)
    assert r.returncode == 2 and "hold no one object" in r.stderr and not (folder / "loose-model.npz").exists()
    # auto on them: the joints, and why (in process: the choice, not another learn)
    import argparse
    from lpvds.cli.learn import learned_coordinates
    args = argparse.Namespace(coordinates="auto", robot=None, layout=None, data="loose.npz", quiet=False, json=False)
    loose = load_demos(folder / "loose.npz")
    assert learned_coordinates(args, loose) is loose and args.coordinates == "joints"
    assert "coordinates: the joints (the baxter's hands hold no one object" in capsys.readouterr().out


def test_the_residual_jacobian_is_the_derivative(chain):
    rng = np.random.default_rng(0)
    q = chain.q_target + rng.uniform(-0.2, 0.2, len(chain.q_target))
    c, J = chain.residual(q)
    h = 1e-6
    J_fd = np.array([(chain.residual(q + h * e)[0] - chain.residual(q - h * e)[0]) / (2 * h)
                     for e in np.eye(len(q))]).T
    assert np.abs(J - J_fd).max() < 1e-6 * max(1.0, np.abs(J).max())
    assert np.linalg.norm(chain.residual(chain.q_target)[0]) < 1e-9     # the attractor holds the grasp


def test_joints_of_holds_the_grasp_and_the_velocity_restores_it(chain):
    rng = np.random.default_rng(1)
    z = chain.target + rng.uniform(-0.15, 0.15, len(chain.target))
    q = chain.start_joints(z)
    assert np.allclose(q[chain.free], z)
    G0, G = hands_relative(chain.robot, chain.q_target), hands_relative(chain.robot, q)
    assert np.linalg.norm(G.translation - G0.translation) < 1e-8
    assert np.linalg.norm(pin.log3(G0.rotation.T @ G.rotation)) < 1e-8
    # off the grasp, the velocity makes the residual decay at the grasp rate, whatever ż is
    q_off = q.copy()
    q_off[chain.follower] += 0.01
    z_dot = rng.normal(size=len(z))
    v = chain.velocity(q_off, z_dot, rate=10.0)
    c, J = chain.residual(q_off)
    assert np.allclose(v[chain.free], z_dot)
    assert np.abs(J @ v + 10.0 * c).max() < 1e-9


def test_simulate_keeps_the_grip(folder, chain):
    r = typed(NOTE[2], folder)
    assert r.returncode == 0, r.stderr
    out = last_json(r.stdout)
    assert out["robot"] == "baxter" and out["converged"] and out["certified"]
    assert out["plan_relative_drift_mm"] < 0.1 and out["plan_relative_drift_deg"] < 0.01   # the rollout: exact
    assert out["relative_drift_mm"] < 10.0 and out["relative_drift_deg"] < 2.0              # the executed run
    # the DS rollout on every joint, checked here by forward kinematics: the grasp holds along it
    from lpvds.model import Model
    from lpvds.runtime.simulation import robot_plan
    model, demos = Model.load(folder / "grasp-model.npz"), load_demos(folder / "grasp.npz")
    f = chain.field(model.f, chain.robot.v_max)
    plan = robot_plan(f, chain.start_joints(demos.x[1][0]), chain.q_target, 20.0, chain.robot.v_max, 0.01)
    assert np.linalg.norm(plan[-1] - chain.q_target) < 1e-3
    G0 = hands_relative(chain.robot, plan[0])
    worst = max(np.linalg.norm(hands_relative(chain.robot, q).translation - G0.translation) for q in plan[::10])
    assert worst * 1e3 == pytest.approx(out["plan_relative_drift_mm"], abs=0.05) and worst < 1e-4


def test_the_reactive_loop_converges_and_keeps_the_grip(folder):
    """The runtime's loop (q̇_d = f(q) at the robot's own state): Baxter's 6-demo carry models are far
    stiffer near their target (eigenvalues to −220 1/s) than the 120 1/s velocity loop, which fell into a
    limit cycle 0.02-0.1 rad from the target from every start until the loop followed f no faster than
    30 1/s and half the velocity limits."""
    r = typed(NOTE[3], folder)
    assert r.returncode == 0, r.stderr
    out = last_json(r.stdout)
    assert out["mode"] == "reactive" and out["converged"] and out["final_error_rad"] <= 1e-3
    assert out["relative_drift_mm"] < 10.0 and out["relative_drift_deg"] < 2.0


def test_trackable_scales_the_velocity_as_a_whole():
    from lpvds.runtime.simulation import trackable
    e, v = np.array([0.01, -0.02, 0.0]), np.array([3.0, 1.0, -2.0])
    w = trackable(v, e, rate=30.0)
    assert np.linalg.norm(w) == pytest.approx(30.0 * np.linalg.norm(e)) and np.allclose(np.cross(w, v), 0.0)
    assert w @ v > 0                                           # the same direction: V̇ keeps its sign
    assert np.array_equal(trackable(0.1 * e, e, rate=30.0), 0.1 * e)   # slower than the rate: unchanged


def test_auto_finds_the_arms_among_every_joint_and_projects_them(folder):
    """--layout auto on a chain's data: the layout of all 14 joints, each subsystem owning its free joints;
    a read of a joint the grasp determines, or owning one, becomes reads of the state it is a function
    of; a subsystem of free joints alone keeps its reads of free joints."""
    from lpvds.autolayout import project_onto_chain, propose_chain_layout
    from lpvds.layout import Layout, Subsystem
    demos = load_demos(folder / "grasp.npz")
    spec = demos.chain
    left = [i for i, j in enumerate(spec.joints) if j.startswith("left_")]
    right = [i for i, j in enumerate(spec.joints) if j.startswith("right_")]
    free_left = [spec.state.index(j) for j in spec.state if j.startswith("left_")]
    state_right = [spec.state.index(j) for j in spec.state if j.startswith("right_")]
    follower_read = left[1] if spec.joints[left[1]] in spec.follower else next(i for i in left
                                                                             if spec.joints[i] in spec.follower)
    joints = Layout(14, (Subsystem(tuple(left), (right[3],)), Subsystem(tuple(right), (follower_read,))), "auto")
    projected = project_onto_chain(joints, spec)
    assert projected.n == demos.n
    (l_owns, l_reads), (r_owns, r_reads) = ((s.owns, s.reads) for s in projected.subsystems)
    assert list(l_owns) == free_left and list(l_reads) == state_right      # it owned joints the grasp determines
    assert list(r_owns) == state_right and list(r_reads) == free_left       # it read one
    free_only = Layout(14, (Subsystem(tuple(right[:4]), (right[5],)), Subsystem(tuple(right[4:] + left), ())), "x")
    (a_owns, a_reads), (b_owns, b_reads) = ((s.owns, s.reads) for s in project_onto_chain(free_only, spec).subsystems)
    assert list(a_owns) == state_right[:4] and list(a_reads) == [state_right[5]]   # free joints only: as it was
    assert list(b_reads) == state_right[:4]                                   # owns left joints the grasp determines
    auto = propose_chain_layout(demos)
    assert auto.z.shape == (14, 14) and auto.layout.n == demos.n
    owned = sorted(k for s in auto.layout.subsystems for k in s.owns)
    assert owned == list(range(demos.n))


def test_the_model_checks_against_its_data(folder):
    r = typed(NOTE[4], folder)
    assert r.returncode == 0, r.stdout + r.stderr
    out = last_json(r.stdout)
    assert out["certified"] and out["learned_from_data"], out


def test_refusals_name_the_flag(folder):
    r = typed("lpvds simulate grasp-model.npz --data grasp.npz --robot g1 --json", folder)
    assert r.returncode == 2 and "grasp" in r.stderr and "g1" in r.stderr
    r = typed("lpvds demos reach --robot g1 --coordinates grasp --out reach.npz", folder)
    assert r.returncode == 2 and "--coordinates grasp" in r.stderr and not (folder / "reach.npz").exists()


def test_a_chain_with_a_missing_or_wrong_field_is_refused(folder, tmp_path):
    arrays = dict(np.load(folder / "grasp.npz"))
    for field, value in (("chain_follower", None), ("chain_grasp_quat", np.array([1.0, 1.0, 0.0, 0.0])),
                         ("chain_q_target", arrays["chain_q_target"][:5]),
                         ("chain_follower", arrays["chain_joints"][:5])):
        bad = dict(arrays)
        if value is None:
            del bad[field]
        else:
            bad[field] = value
        path = tmp_path / f"bad-{field}.npz"
        np.savez(path, **bad)
        with pytest.raises(DataError, match=field):
            load_demos(path)
    bad = dict(arrays, q_target=arrays["q_target"] + 1e-3)   # the attractor is not the chain's
    np.savez(tmp_path / "bad-target.npz", **bad)
    with pytest.raises(DataError, match="q_target"):
        load_demos(tmp_path / "bad-target.npz")
    spec = load_demos(folder / "grasp.npz").chain
    assert ChainSpec.from_dict(spec.to_dict()).state == spec.state


def live_commands(ep: str) -> list[str]:
    """The README's live block for a grasp model (with its endpoint), one command per line."""
    return [f"lpvds router --listen {ep}",
            f"lpvds worker --connect {ep}",
            f"lpvds runtime --connect {ep} --robot baxter --model grasp --rrd grasp.rrd",
            f"lpvds learn grasp.npz --out grasp-live.npz --connect {ep} --publish grasp"]


def test_the_runtime_drives_a_grasp_model_over_zenoh(folder, procs):
    """Real processes on loopback: the runtime (Baxter's 14 joints) accepts the 8-D model in the grasp's
    coordinates, starts at the first demo's start on every joint, reaches the target, and the recorded
    joints keep the hands' relative pose (forward kinematics here) within 1 cm and 2°."""
    import signal

    from test_robots import LPVDS, PORT, _free, _read_rrd, _start

    from lpvds.coordinator.local_workers import free_loopback_port
    from lpvds.runtime.robot import load_robot
    ep = f"tcp/127.0.0.1:{PORT if _free(PORT) else free_loopback_port()}"   # the README's port when it is free
    router_cmd, worker_cmd, runtime_cmd, learn_cmd = live_commands(ep)
    _start(procs, router_cmd, folder).wait("listening on")
    _start(procs, worker_cmd, folder)
    runtime = _start(procs, runtime_cmd, folder)
    runtime.wait(r"waiting for certified models on lpvds/model/grasp")
    learn = subprocess.run([LPVDS, *learn_cmd.split()[1:]], capture_output=True, text=True, cwd=folder, timeout=180)
    assert learn.returncode == 0, learn.stdout + learn.stderr
    runtime.wait(r"accepted: certificate re-checked here: certified.*in the grasp's coordinates")
    runtime.wait(r"reached the target of #\d+", timeout=60)
    runtime.proc.send_signal(signal.SIGINT)
    assert runtime.proc.wait(30) == 0, "\n".join(runtime.seen[-20:])
    m = runtime.wait(r"stopped after \S+ s simulated \((\d+) steps\): (\d+) deadline misses, step p50 (\d+) µs, "
                     r"p99 (\d+) µs; models accepted 1, refused 0")
    print("\nlive grasp model: {} steps, {} deadline misses, step p50 {} µs, p99 {} µs".format(*m.groups()))
    rows, values, _ = _read_rrd(folder / "grasp.rrd")
    robot = load_robot("baxter")
    q = np.zeros((min(len(values["/joints/left_arm/robot"]), len(values["/joints/right_arm/robot"])), 14))
    for limb, idx in robot.limbs.items():
        q[:, idx] = np.array(values[f"/joints/{limb.replace(' ', '_')}/robot"], float)[:len(q)]
    start = load_demos(folder / "grasp.npz").joints[0][0]
    assert np.abs(q[0] - start).max() < 1e-3 and np.ptp(q, axis=0).max() > 0.1
    G0 = hands_relative(robot, q[0])
    mm = max(np.linalg.norm(hands_relative(robot, qk).translation - G0.translation) for qk in q[::5]) * 1e3
    deg = max(np.degrees(np.linalg.norm(pin.log3(G0.rotation.T @ hands_relative(robot, qk).rotation))) for qk in q[::5])
    print(f"\nlive grasp model: hands' relative pose drift {mm:.2f} mm, {deg:.3f}°")
    assert mm < 10.0 and deg < 2.0


def test_the_wire_carries_the_chain_and_refuses_one_that_lies(folder):
    """A model message keeps the chain (the runtime maps the state with it); a chain whose attractor is not the
    model's, or that is not a chain, is a WireError (nothing reaches the loop)."""
    import msgpack

    from lpvds import wire
    from lpvds.errors import WireError
    from lpvds.model import Model
    model = Model.load(folder / "grasp-model.npz")
    box = np.array(model.provenance["box"])
    payload = wire.encode_model("grasp", 1, model, box=box, starts=model.provenance["starts"])
    assert wire.decode_model(payload)[2].provenance["chain"] == model.provenance["chain"]
    msg = msgpack.unpackb(payload, raw=False)
    for lie in ({**msg["chain"], "q_target": [q + 0.01 for q in msg["chain"]["q_target"]]},
                {**msg["chain"], "follower": msg["chain"]["follower"][:3]}, {"robot": "baxter"}):
        with pytest.raises(WireError, match="chain"):
            wire.decode_model(msgpack.packb({**msg, "chain": lie}, use_bin_type=True))


def test_trackable_keeps_every_joint_within_its_share_of_the_limit():
    from lpvds.runtime.simulation import REACTIVE_SPEED, trackable
    v_max = np.array([1.5, 1.5, 4.0])
    v = np.array([3.0, 0.1, -2.0])
    w = trackable(v, np.ones(3), v_max=v_max)
    assert np.max(np.abs(w) / v_max) == pytest.approx(REACTIVE_SPEED) and np.allclose(np.cross(w, v), 0.0) and w @ v > 0


def test_grasp_converts_joint_demos_and_refuses_demos_that_do_not_hold_one_object(folder, tmp_path):
    for line in CONVERT:
        r = typed(line, folder)
        assert r.returncode == 0, line + "\n" + r.stdout + r.stderr
    converted, made = np.load(folder / "carry-grasp.npz"), np.load(folder / "grasp.npz")
    for key in ("q", "dq", "q_target", "names", "q_joints", "t", "robot", *(k for k in made.files if k.startswith("chain_"))):
        assert np.array_equal(converted[key], made[key]), key
    # the left hand let go in demo 1: refused, naming the demo and the sample; nothing written
    arrays = dict(np.load(folder / "carry.npz"))
    arrays["q"] = arrays["q"].copy()
    arrays["q"][1, 150:, 3] += 0.05
    np.savez(tmp_path / "loose.npz", **arrays)
    r = typed(f"lpvds grasp {tmp_path / 'loose.npz'} --out {tmp_path / 'out.npz'}", folder)
    assert r.returncode == 2 and "demo 1, sample 150" in r.stderr and "do not hold one object" in r.stderr
    assert not (tmp_path / "out.npz").exists()
    r = typed(f"lpvds grasp {OPENBOX} --out {tmp_path / 'out.npz'}", folder)
    assert r.returncode == 2 and "robot" in r.stderr and not (tmp_path / "out.npz").exists()


@pytest.mark.slow
def test_bench_carry_prints_its_table(tmp_path):
    """bench/bench_carry.py, small: 4 demos, the grasp's default layout, plan mode (the README's bench)."""
    from pathlib import Path
    bench = Path(__file__).resolve().parents[1] / "bench" / "bench_carry.py"
    r = subprocess.run([sys.executable, str(bench), "--demos", "4", "--modes", "plan", "--joints", "", "--grasp",
                        "monolithic", "--dir", str(tmp_path)], capture_output=True, text=True, timeout=600,
                       env={**os.environ, "LPVDS_RESULTS": str(tmp_path / "RESULTS.md")})   # never the repository's
    assert r.returncode == 0, r.stderr
    assert "## Baxter carry (4 demos, seed 0)" in (tmp_path / "RESULTS.md").read_text()
    assert "grasp   monolithic" in r.stdout and "rollout mm/°" in r.stdout
    rows = json.loads((tmp_path / "bench_carry.json").read_text())
    assert [r["layout"] for r in rows] == ["monolithic"] and rows[0]["certified"]
    assert rows[0]["runs"]["plan"]["mm"] < 10.0 and rows[0]["runs"]["plan"]["converged"] == 4
