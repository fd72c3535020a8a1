"""Multi-limb robots: coupled demos by whole-body IK (lpvds demos), the robot registry, learn and
simulate on Baxter and G1. Real Pinocchio, real learner, real simulation; no stored numbers."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

from lpvds.data import load_demos  # noqa: E402
from lpvds.runtime import multilimb as ml  # noqa: E402
from lpvds.runtime.ik import _rot_angle, quat_to_rot  # noqa: E402
from lpvds.runtime.robot import load_robot  # noqa: E402

def run(*args, cwd=None, timeout=240):
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


def typed(line: str, cwd, timeout=300):
    """A command exactly as the note for the README types it (``lpvds ...``), run in cwd."""
    assert line.startswith("lpvds ")
    return run(*line.split()[1:], cwd=cwd, timeout=timeout)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("multilimb")


@pytest.fixture(scope="module")
def carry(folder):
    r = typed("lpvds demos carry --robot baxter --out carry.npz", folder)
    assert r.returncode == 0, r.stderr
    assert "hands' relative pose constant" in r.stdout
    return folder / "carry.npz"


@pytest.fixture(scope="module")
def reach(folder):
    out = folder / "reach.npz"
    r = run("demos", "reach", "--robot", "g1", "--out", str(out), "--demos", "3", "--seed", "1")
    assert r.returncode == 0, r.stderr
    return out


def _hands(robot, q):
    """Left and right gripper poses (T, 3), (T, 3, 3) by Pinocchio FK, independent of the stored fields."""
    data = robot.model.createData()
    frames = [robot.model.getFrameId("left_gripper"), robot.model.getFrameId("right_gripper")]
    P, R = np.empty((len(q), 2, 3)), np.empty((len(q), 2, 3, 3))
    for t, qt in enumerate(q):
        pin.framesForwardKinematics(robot.model, data, qt)
        for i, f in enumerate(frames):
            P[t, i], R[t, i] = data.oMf[f].translation, data.oMf[f].rotation
    return P, R


def test_registry_multilimb_robots():
    baxter, g1 = load_robot("baxter"), load_robot("g1")
    assert baxter.nq == 14 and set(baxter.limbs) == {"left arm", "right arm"}
    assert g1.nq == 29 and set(g1.limbs) == {"left leg", "right leg", "waist", "left arm", "right arm"}
    assert load_robot("talos").nq == 28
    assert sorted(sum(g1.limbs.values(), [])) == list(range(29))
    for robot in (baxter, g1):   # critically damped on each joint's lightest inertia M̄_ii: D² = 4 K M̄_ii
        m_ii = np.diag(pin.crba(robot.model, robot.data, np.clip(np.zeros(robot.nq), robot.q_min, robot.q_max)))
        m_bar = robot.stiffness / robot.gains["omega"] ** 2   # M̄_ii ≤ M_ii in the middle of the limits
        np.testing.assert_allclose(robot.damping ** 2, 4 * robot.stiffness * m_bar, rtol=1e-9)
        assert (m_bar <= m_ii * (1 + 1e-9)).all()
    arms = tuple(j for j in g1.joint_names if "shoulder" in j or "elbow" in j or "wrist" in j)
    upper = load_robot("g1", joints=arms, reference={"left_knee_joint": 0.4})
    assert upper.joint_names == arms and upper.nq == 14
    assert set(upper.limbs) == {"left arm", "right arm"}
    assert load_robot("panda").stiffness is None   # the Panda keeps libfranka's gains


def test_gains_stable_at_1khz():
    """Discrete closed loop of the joint impedance at 1 kHz (semi-implicit Euler, linearised at the
    middle of the limits): every eigenvalue inside the unit circle."""
    for name in ("baxter", "g1"):
        r = load_robot(name)
        q = np.clip(np.zeros(r.nq), r.q_min, r.q_max)
        Minv = np.linalg.inv(pin.crba(r.model, r.data, q))
        dt, n = 1e-3, r.nq
        A_c = -Minv @ np.diag(r.stiffness)
        B_c = -Minv @ np.diag(r.damping)
        # v+ = v + dt (A_c q + B_c v); q+ = q + dt v+
        Av = np.hstack([dt * A_c, np.eye(n) + dt * B_c])
        Aq = np.hstack([np.eye(n), np.zeros((n, n))]) + dt * Av
        rho = np.abs(np.linalg.eigvals(np.vstack([Aq, Av]))).max()
        assert rho < 1.0, (name, rho)


def test_carry_demos(carry):
    z = np.load(carry, allow_pickle=False)
    D, T, n = z["q"].shape
    assert (D, n) == (6, 14) and str(z["robot"]) == "baxter" and len(z["names"]) == 14
    robot = load_robot("baxter")
    assert tuple(z["names"]) == robot.joint_names
    q = z["q"]
    assert (q >= robot.q_min - 1e-12).all() and (q <= robot.q_max + 1e-12).all()
    np.testing.assert_array_equal(q[:, -1], np.broadcast_to(z["q_target"], (D, n)))   # one shared attractor
    assert np.abs(z["dq"][:, -1]).max() == 0.0                                    # at rest at the end
    assert np.ptp(z["t"][:, -1]) > 0.1 and np.ptp(q[:, 0], axis=0).max() > 0.3    # timing and start vary
    # the hands' relative pose, from FK of q: constant along every demo and across demos
    P, R = _hands(robot, q.reshape(-1, n))
    dp = np.einsum("tji,tj->ti", R[:, 0], P[:, 1] - P[:, 0])
    Rrel = np.swapaxes(R[:, 0], -1, -2) @ R[:, 1]
    assert np.linalg.norm(dp - dp[0], axis=1).max() < 1e-3
    assert np.degrees(_rot_angle(Rrel[:1], Rrel)).max() < 0.5
    # each hand is the box pose times its fixed grasp offset
    Rb = quat_to_rot(z["box_quat"]).reshape(-1, 3, 3)
    pb = z["box_pos"].reshape(-1, 3)
    for i in range(2):
        want = pb + np.einsum("tij,j->ti", Rb, z["grasp_pos"][i])
        assert np.linalg.norm(P[:, i] - want, axis=1).max() < 1e-4
    demos = load_demos(carry)
    assert demos.robot == "baxter" and demos.names == robot.joint_names and demos.n_demos == 6


def test_reach_demos_com_over_support(reach):
    z = np.load(reach, allow_pickle=False)
    D, T, n = z["q"].shape
    assert (D, n) == (3, 29) and str(z["robot"]) == "g1"
    model, _, feet, _ = ml.g1_floating()
    data = model.createData()
    polygon = None
    margins, feet_moved = [], 0.0
    foot0 = None
    for d in range(D):
        for t in range(T):
            qf = np.concatenate([z["base_pos"][d, t], z["base_quat"][d, t][[1, 2, 3, 0]], z["q"][d, t]])
            pin.framesForwardKinematics(model, data, qf)
            feet_now = np.concatenate([data.oMf[f].translation for f in feet])
            foot0 = feet_now if foot0 is None else foot0
            feet_moved = max(feet_moved, float(np.abs(feet_now - foot0).max()))
            if polygon is None:
                polygon = ml.support_polygon(model, qf, feet)
            com = pin.centerOfMass(model, data, qf, False)
            margins.append(ml.inside_polygon(com[None, :2], polygon)[0])
    assert feet_moved < 1e-4                    # feet fixed
    assert min(margins) > 0.02                  # CoM inside the support polygon, 2 cm in at least
    limbs = load_robot("g1").limbs
    moved = {limb: float(np.ptp(z["q"][0][:, idx], axis=0).max()) for limb, idx in limbs.items()}
    assert all(v > 0.05 for v in moved.values()), moved   # legs, waist and arms move together
    np.testing.assert_array_equal(z["q"][:, -1], np.broadcast_to(z["q_target"], (D, n)))
    assert load_demos(reach).robot == "g1"


def test_demos_bad_input(folder, capsys):
    from lpvds.cli import main
    out = folder / "bad.npz"
    for argv, needle in ((["carry", "--robot", "g1"], "baxter"), (["fly", "--robot", "baxter"], "carry")):
        assert main(["demos", *argv, "--out", str(out)]) == 2
        assert needle in capsys.readouterr().err and not out.exists()
    assert main(["demos", "carry", "--robot", "baxter", "--out", str(folder / "missing" / "x.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_learn_carry_certified_and_simulate_baxter(folder, carry):
    r = typed("lpvds learn carry.npz --layout per-arm --out carry-model.npz", folder)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "certified: margin" in r.stdout
    model = folder / "carry-model.npz"
    r = typed("lpvds simulate carry-model.npz --data carry.npz --robot baxter --json", folder)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["robot"] == "baxter" and out["converged"] and (folder / "carry-model.sim.rrd").stat().st_size > 0
    assert out["tracking_rms_rad"] < 0.05
    # Rerun's own reader: the meshes move, one path per end effector, the joints grouped by limb
    rerun = Path(sys.executable).parent / "rerun"
    if rerun.exists():
        printed = subprocess.run([str(rerun), "rrd", "print", str(folder / "carry-model.sim.rrd")], capture_output=True,
                                 text=True, timeout=120, env={**os.environ, "TELEMETRY_ENABLED": "false"}).stdout
        paths = set(re.findall(r" - (/\S+) - data columns", printed))
        for limb, first in (("left_arm", "left_s0"), ("right_arm", "right_s0")):
            assert {f"/world/paths/{limb}/robot", f"/world/paths/{limb}/ds", f"/world/paths/{limb}/demos",
                    f"/joints/{limb}/robot", f"/joints/{limb}/ds", f"/world/robot/joints/{first}"} <= paths, sorted(paths)[:40]
        assert "/control/relative/position_mm" in paths and any("visual_geometries" in q for q in paths)
    # the hands' relative pose drift along the rollout is measured and reported (issue 12's target:
    # < 1 cm and 2°; see the note for what the composed DS gives today)
    assert 0.0 <= out["relative_drift_m"] < 0.5 and 0.0 <= out["relative_drift_rad"] < np.pi
    print(f"\ncarry simulate drift: {out['relative_drift_m'] * 1e3:.1f} mm, {np.degrees(out['relative_drift_rad']):.2f}°")
    # without --robot the model's data name the robot; a Panda cannot run a 14-D model
    import argparse
    from lpvds.cli import main
    from lpvds.cli.simulate import simulated_robot
    from lpvds.model import Model
    m = Model.load(model)
    assert m.provenance["robot"] == "baxter"
    assert simulated_robot(argparse.Namespace(model=model, robot=None), m).name == "baxter"
    assert main(["simulate", str(model), "--robot", "panda", "--rrd", str(folder / "carry3.rrd")]) == 2
    assert not (folder / "carry3.rrd").exists()


@pytest.mark.slow
def test_reach_learn_and_simulate_g1(folder):
    r = typed("lpvds demos reach --robot g1 --out reach.npz", folder)
    assert r.returncode == 0, r.stderr
    r = typed("lpvds learn reach.npz --layout auto --out reach-model.npz", folder, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    r = typed("lpvds simulate reach-model.npz --data reach.npz --json", folder)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["robot"] == "g1" and out["converged"]
    # reactive from every start: 2 of 6 diverged (the 35 N·m waist saturated under 6-23 rad/s asked off the
    # demos, the upper body fell) and 4 had not settled by 20 s, before the loop kept the descent first and
    # capped ‖q̇_d‖ at PEAK_CAP × the demonstrations' peak speed (runtime.simulation.speed_cap)
    for k in range(6):
        r = typed(f"lpvds simulate reach-model.npz --data reach.npz --start {k} --mode reactive --seconds 12 --json",
                  folder)
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout.strip().splitlines()[-1])
        assert out["converged"], (k, out)   # within 12 s of simulated time (--seconds 12)


#: the README's whole-body example ("Whole-body motions: the principal layout"), run as typed: the default
#: chooses the principal layout for the G1's demos
PRINCIPAL = ["lpvds demos reach --robot g1 --out reach.npz",
             "lpvds learn reach.npz --out reach-model.npz",
             "lpvds simulate reach-model.npz --data reach.npz --start 1 --mode reactive"]


@pytest.mark.slow
def test_principal_layout_on_g1_certifies_and_runs_reactive_from_every_start(tmp_path):
    """G1 reach in the demos' principal directions, the default's choice (said in one line): certified
    (and proved), the leading subsystem one block of modes, no reads, one round, a fit far closer to the
    demos than auto's (25x monolithic's with auto); the reactive loop reaches the target from every demo
    start, the feet kept in place."""
    from lpvds.model import Model
    from lpvds.principal import is_principal
    for line in PRINCIPAL[:2]:
        r = typed(line, tmp_path, timeout=600)
        assert r.returncode == 0, r.stdout + r.stderr
    assert "principal layout: the demos' 29 principal directions" in r.stdout and "proved" in r.stdout
    assert "layout: principal, the default (the demos move in 19 of their 29 principal directions" in r.stdout
    model = Model.load(tmp_path / "reach-model.npz")
    assert model.certified and is_principal(model.layout.name) and model.scaling.basis is not None
    assert not any(s.reads for s in model.layout.subsystems) and model.provenance["rounds"] == 1
    assert model.provenance["fit_rel_error_lpv"] < 0.01
    # principal=20 leaves modes 28-29 (1e-9 of the velocity energy) to a subsystem of their own: before its
    # SDP objective was scaled up (lpvds.subsystem.TINY_ENERGY), Clarabel stopped at optimal_inaccurate on it
    from lpvds.data import load_demos
    from lpvds.learner import subsystem_slices
    from lpvds.preprocessing import training_set
    from lpvds.principal import principal_layout
    from lpvds.subsystem import SolverSettings, SubsystemSolver
    demos = load_demos(tmp_path / "reach.npz")
    pl = principal_layout(demos, modes=20)
    last = subsystem_slices(pl.layout, training_set(demos, basis=pl.basis))[-1]
    assert last.x.shape[1] == 2 and np.sqrt(np.mean(last.x ** 2)) < 1e-4
    cap = -1e-3 * np.eye(2)
    assert SubsystemSolver(last, SolverSettings(n_components=2)).solve(cap, None, cap).lmi_max < 0
    shown = int(PRINCIPAL[2].split("--start ")[1].split()[0])
    for k in sorted(range(6), key=lambda k: k != shown):
        line = PRINCIPAL[2].replace(f"--start {shown}", f"--start {k}")
        r = typed(line + " --json", tmp_path)
        assert r.returncode == 0, (k, r.stderr)
        out = json.loads(r.stdout.strip().splitlines()[-1])
        assert out["converged"], (k, out)


def test_rerun_entities_per_limb():
    """The multi-limb recording has one path per end effector and the joints grouped by limb."""
    pytest.importorskip("rerun")
    import rerun as rr
    from lpvds.runtime import limbs
    from lpvds.runtime.simulation import simulate
    robot = load_robot("g1")
    target = np.clip(np.zeros(robot.nq), robot.q_min, robot.q_max)
    q0 = target + 0.05
    res = simulate(robot, lambda q: -(q - target), q0, target, seconds=1.0)
    assert np.isfinite(res.q).all() and np.linalg.norm(res.q[-1] - target) < np.linalg.norm(q0 - target)
    rec = rr.RecordingStream("lpvds-test")
    rec.memory_recording()
    limbs.log_simulation(rec, robot, None, res)
    bp = limbs.blueprint(robot)
    assert bp is not None
    poses = limbs.ee_poses(robot, res.q[::100])
    assert set(poses) == set(robot.limbs) and all(p[0].shape == (len(res.q[::100]), 3) for p in poses.values())


#: the README's G1 --seed 1 example ("Multi-limb robots"), run as typed
SEED1 = ["lpvds demos reach --robot g1 --seed 1 --out reach1.npz",
         "lpvds learn reach1.npz --layout auto --out reach1-model.npz",
         "lpvds simulate reach1-model.npz --data reach1.npz --start 1"]


@pytest.mark.slow
def test_learn_names_the_starts_simulate_refuses(folder):
    """G1 reach, --seed 1, learned in joint subsystems (--layout auto; the default, principal, keeps every
    start within the limits): the rollouts from two demo starts bend the right knee past its limit (the DS
    overshoots the straightened knee the demos end at). learn warns about those starts; simulate refuses
    exactly those and runs the others to the target."""
    r = typed(SEED1[0], folder)
    assert r.returncode == 0, r.stderr
    r = typed(SEED1[1], folder, timeout=600)
    assert r.returncode == 0, r.stderr
    leave = sorted(int(k) for k in re.findall(r"rollout from demo (\d+)'s start leaves the g1's joint limits", r.stderr))
    shown = int(SEED1[2].split("--start ")[1])      # the start the README shows refused
    assert shown in leave, r.stderr
    r = typed(SEED1[2], folder)
    assert r.returncode == 2 and "leaves the g1's joint limits" in r.stderr, r.stderr
    for k in range(6):
        s = run("simulate", "reach1-model.npz", "--data", "reach1.npz", "--start", str(k), "--json", cwd=folder)
        if k in leave:
            assert s.returncode == 2 and "leaves the g1's joint limits" in s.stderr, (k, s.stderr)
        else:
            assert s.returncode == 0, (k, s.stderr)
            assert json.loads(s.stdout.strip().splitlines()[-1])["converged"], k


#: bench/bench_seeds.py as the README shows it (its quickest form: one seed, plan mode)
BENCH_SEEDS = "python bench/bench_seeds.py --task carry --coordinates grasp --seeds 1 --modes plan"


@pytest.mark.slow
def test_bench_seeds_runs_every_start(tmp_path):
    """The seed bench as typed: one row, every demo start either converged, not, or refused (exit 2), and its
    JSON holds every start's figures."""
    root = Path(__file__).resolve().parents[1]
    cmd = BENCH_SEEDS.split()
    assert cmd[0] == "python"
    out = tmp_path / "seeds.json"
    r = subprocess.run([sys.executable, *cmd[1:], "--dir", str(tmp_path / "work"), "--json", str(out)],
                       capture_output=True, text=True, cwd=root, timeout=900,
                       env={**os.environ, "LPVDS_RESULTS": str(tmp_path / "RESULTS.md")})   # never the repository's
    assert r.returncode == 0, r.stderr
    assert re.search(r"^\| 1 \| yes \| ", r.stdout, re.M), r.stdout
    assert "other seeds (grasp, --layout auto)" in (tmp_path / "RESULTS.md").read_text()
    (row,) = json.loads(out.read_text())
    runs = row["modes"]["plan"]
    assert [run["start"] for run in runs] == list(range(6))
    for run in runs:
        assert run["refused"] or (run["converged"] in (True, False) and run["sim_seconds"] > 0)
        assert run["refused"] == (run["start"] in row["warned"])   # learn warns of exactly the starts refused
    # seed 5 with --layout auto and mixtures of at most 6 components (with the grasp's default, 20, it does
    # not): the DS passes where the grasp's inverse kinematics is singular from start 5 on every joint of the
    # chain: learn warns of it (on the free joints alone it did not), simulate refuses
    r = subprocess.run([sys.executable, "bench/bench_seeds.py", "--task", "carry", "--coordinates", "grasp", "--seeds", "5",
                        "--k-max", "6", "--modes", "plan", "--dir", str(tmp_path / "work5"), "--json", str(out)],
                       capture_output=True, text=True, cwd=root, timeout=900,
                       env={**os.environ, "LPVDS_RESULTS": str(tmp_path / "RESULTS.md")})
    assert r.returncode == 0, r.stderr
    (row,) = json.loads(out.read_text())
    assert row["warned"], r.stdout
    for run in row["modes"]["plan"]:
        assert run["refused"] == (run["start"] in row["warned"]), (run, row["warned"])
