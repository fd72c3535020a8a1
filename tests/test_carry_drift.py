"""Baxter carry: the hands' relative-pose drift that `lpvds simulate --robot baxter --json` reports, in the
units it is judged in (mm, °), split into the DS rollout's own drift (before any controller) and the
executed run's, checked against forward kinematics computed here (Pinocchio, not the CLI's code); and
the plan mode's inverse-dynamics feed-forward (the 1 kHz loop follows the plan much closer than with
gravity compensation alone, with the same gains). Every `lpvds ...` line is a command of the note,
run as typed. No stored numbers, no timing."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")
pytest.importorskip("rerun")

from lpvds.runtime.ik import _rot_angle  # noqa: E402
from lpvds.runtime.robot import load_robot  # noqa: E402

#: the note's block, as typed (four demos keep the test short; the note's default is six)
NOTE = ["lpvds demos carry --robot baxter --demos 4 --out carry.npz",
        "lpvds learn carry.npz --layout per-arm --out carry-model.npz",
        "lpvds simulate carry-model.npz --robot baxter --data carry.npz --start 1 --json"]


def typed(line: str, cwd, timeout=300):
    assert line.startswith("lpvds ")
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *line.split()[1:]], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


def hands_relative(robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The right gripper's pose in the left gripper's frame along q (T, 14): positions (T, 3), rotations (T, 3, 3)."""
    data = robot.model.createData()
    fl, fr = robot.model.getFrameId("left_gripper"), robot.model.getFrameId("right_gripper")
    P, R = np.empty((len(q), 3)), np.empty((len(q), 3, 3))
    for t, qt in enumerate(q):
        pin.framesForwardKinematics(robot.model, data, qt)
        L, Rt = data.oMf[fl], data.oMf[fr]
        P[t], R[t] = L.rotation.T @ (Rt.translation - L.translation), L.rotation.T @ Rt.rotation
    return P, R


def drift(robot, q: np.ndarray) -> tuple[float, float]:
    """Largest change from q[0] of the hands' relative pose along q: [mm], [°]."""
    P, R = hands_relative(robot, q)
    return (float(np.linalg.norm(P - P[0], axis=1).max() * 1e3),
            float(np.degrees(_rot_angle(R[:1], R)).max()))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("carry-drift")
    for line in NOTE[:2]:
        r = typed(line, folder)
        assert r.returncode == 0, line + "\n" + r.stdout + r.stderr
    r = typed(NOTE[2], folder)
    assert r.returncode == 0, r.stderr
    return folder, json.loads(r.stdout.strip().splitlines()[-1]), r.stderr


def test_simulate_reports_the_drift_in_mm_and_degrees(run):
    folder, out, printed = run
    assert out["robot"] == "baxter" and out["converged"] and out["certified"]
    for key in ("relative_drift_m", "relative_drift_rad", "relative_drift_mm", "relative_drift_deg",
                "plan_relative_drift_mm", "plan_relative_drift_deg", "tracking_max_rad", "tracking_rms_rad"):
        assert isinstance(out[key], float) and np.isfinite(out[key]) and out[key] >= 0.0, key
    assert out["relative_drift_mm"] == pytest.approx(out["relative_drift_m"] * 1e3, rel=1e-12)
    assert out["relative_drift_deg"] == pytest.approx(np.degrees(out["relative_drift_rad"]), rel=1e-12)
    assert "hands' relative pose drift along the run" in printed
    # a joint-space DS that drifts off the grasp points to the grasp's coordinates
    assert ("lpvds grasp DEMOS.npz --out GRASP.npz" in printed) == (out["plan_relative_drift_mm"] > 10.0)
    # the DS rollout's drift, by FK here: the model integrated from demo 1's start (no controller)
    from lpvds.data import load_demos
    from lpvds.model import Model
    from lpvds.runtime.simulation import robot_plan
    model, demos, robot = Model.load(folder / "carry-model.npz"), load_demos(folder / "carry.npz"), load_robot("baxter")
    plan = robot_plan(model.f, demos.x[1][0], model.target, 20.0, robot.v_max, 0.01)
    mm, deg = drift(robot, plan)
    assert out["plan_relative_drift_mm"] == pytest.approx(mm, abs=0.05)
    assert out["plan_relative_drift_deg"] == pytest.approx(deg, abs=0.01)
    # the demos themselves keep the grasp: their drift is far below the rollout's
    assert max(drift(robot, x)[0] for x in demos.x) < 0.01
    # with the feed-forward the controller adds little to the rollout's drift (the executed run
    # follows the plan to a few mrad): what drifts is the DS's path, not the tracking
    assert out["tracking_max_rad"] < 0.05
    assert abs(out["relative_drift_mm"] - out["plan_relative_drift_mm"]) < 2.0


def test_feedforward_tracks_closer_with_the_same_gains():
    """A plan on Baxter's 14 joints that starts almost at rest and accelerates (so that neither run
    starts behind it): inverse-dynamics feed-forward follows it far closer than gravity and Coriolis
    alone, with the same K, D; both runs converge within the effort limits."""
    from lpvds.runtime.simulation import simulate
    robot = load_robot("baxter")
    target = np.clip(np.array([-0.08, -1.0, -1.19, 1.94, 0.67, 1.03, -0.50, 0.08, -1.0, 1.19, 1.94, -0.67, 1.03, 0.50]),
                     robot.q_min, robot.q_max)
    q0 = np.clip(target + np.array([0.3, 0.2, -0.2, -0.3, 0.2, -0.2, 0.3] * 2), robot.q_min, robot.q_max)

    def f(q):   # q̇ = −2 (q − q*) · ramp, the ramp from 0.01 at q0 to 1 after 0.2 rad
        return -2.0 * (q - target) * (0.01 + min(1.0, float(np.linalg.norm(q - q0)) / 0.2))

    runs = {ff: simulate(robot, f, q0, target, seconds=8.0, feedforward=ff) for ff in ("gravity", "dynamics")}
    for r in runs.values():
        assert r.converged and r.max_torque_ratio <= 1.0 + 1e-12
    assert runs["dynamics"].tracking_rms_rad < 0.2 * runs["gravity"].tracking_rms_rad
    with pytest.raises(ValueError, match="feedforward"):
        simulate(robot, f, q0, target, seconds=0.1, feedforward="none")


def test_simulate_feedforward_flag_keeps_the_keys(run):
    folder, out, _ = run
    r = typed("lpvds simulate carry-model.npz --robot baxter --data carry.npz --start 1 --feedforward gravity "
              "--rrd gravity.rrd --json", folder)
    assert r.returncode == 0, r.stderr
    grav = json.loads(r.stdout.strip().splitlines()[-1])
    assert set(out) <= set(grav)
    # the same plan: the DS rollout's drift does not depend on the controller
    assert grav["plan_relative_drift_mm"] == pytest.approx(out["plan_relative_drift_mm"], abs=1e-6)


def test_workers_may_fit_up_to_k_max_components():
    """`lpvds learn --k-max K` over workers: the coordinator accepts a worker's mixture of up to K
    components (it refused every K > 6, the BIC range's default top, and the learn then failed with
    "no worker left whose replies pass verification")."""
    from lpvds.subsystem import SolverSettings
    from lpvds.verify import ReplyRejected, max_components, verify_ready
    assert max_components(SolverSettings(k_max=12), 5000) == 12
    assert max_components(SolverSettings(k_max=12), 9) == 9
    assert max_components(SolverSettings(n_components=3, k_max=12), 5000) == 3
    verify_ready({"K": 7, "setup_s": 0.1}, SolverSettings(k_max=12), 5000)
    with pytest.raises(ReplyRejected):
        verify_ready({"K": 7, "setup_s": 0.1}, SolverSettings(), 5000)
