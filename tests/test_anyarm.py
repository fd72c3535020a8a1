"""Raw recordings of any arm: the robot's own joint limits (or none), one end tolerance, demos ending
away from the attractor joined to it by tails, short recordings dropped by name, notes printed on failure,
and `simulate` refusing a target or plan outside the Panda's limits. Data from the generator."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("pinocchio")

from lpvds.data import from_arrays, load_demos  # noqa: E402
from lpvds.errors import DataError  # noqa: E402
from lpvds.limits import PANDA_Q_MAX, PANDA_Q_MIN  # noqa: E402
from lpvds.repair import repair  # noqa: E402
from lpvds.runtime.recordings import CLASSIC_TASKS, write_recording  # noqa: E402
from lpvds.runtime.robot import load_robot, robot_urdf  # noqa: E402


def lpvds(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def lpvds_typed(line: str, cwd):
    """A command exactly as the README types it (``lpvds ...``)."""
    assert line.startswith("lpvds ")
    return lpvds(*line.split()[1:], cwd=cwd)


@pytest.fixture(scope="module")
def xarm(tmp_path_factory):
    """A small xArm7 pour recording (6 demos + 2 aborted) and its metadata."""
    out = tmp_path_factory.mktemp("rec") / "xarm7-pour"
    meta = write_recording("xarm7", "pour", out, n_demos=6, seed=3)
    return out, meta


def roles(meta):
    return [d["role"] for d in meta["demos"]]


def test_robot_limits_come_from_the_urdf():
    panda = load_robot("panda")
    assert np.array_equal(panda.q_min, PANDA_Q_MIN) and np.array_equal(panda.q_max, PANDA_Q_MAX)
    ur5 = load_robot(robot_urdf("ur5"))           # a URDF path works like the name
    assert ur5.nq == 6 and np.allclose(ur5.q_max, np.pi) and ur5.joint_names[3] == "wrist_1_joint"
    xarm = load_robot("xarm7")
    assert xarm.nq == 7 and xarm.q_min[3] == pytest.approx(-0.19198, abs=1e-4)   # not the Panda's
    with pytest.raises(Exception, match="unknown robot|no such URDF"):
        load_robot("nobot")


def test_generator_is_deterministic_and_has_the_stress_features(tmp_path):
    a = write_recording("ur5", "wipe", tmp_path / "a", n_demos=5, seed=7)
    b = write_recording("ur5", "wipe", tmp_path / "b", n_demos=5, seed=7)
    c = write_recording("ur5", "wipe", tmp_path / "c", n_demos=5, seed=8)
    files = sorted(p.name for p in (tmp_path / "a").glob("*.csv"))
    assert len(files) == 5 + 2 and (tmp_path / "a" / "recording.json").is_file()
    assert all((tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes() for f in files)
    assert a == b and a != c
    for d in a["demos"]:
        raw = np.loadtxt(tmp_path / "a" / d["file"], delimiter=",", skiprows=1, ndmin=2)
        assert raw.shape[1] == 1 + 6 + 3
        if d["role"].startswith("aborted"):
            assert len(raw) in (1, 12)
            continue
        dt = np.diff(raw[:, 0])
        assert 0.0018 - 1e-6 <= dt.min() and dt.max() <= 0.0022 + 1e-6 and dt.std() > 1e-4  # 500 Hz ±10 %
        q = raw[:, 1:7]
        head = q[raw[:, 0] < 0.25]
        assert np.abs(head - head.mean(0)).max() < 5e-4               # at rest at the start (noise only)
        if d["role"] == "moving":
            assert np.linalg.norm(q[-1] - q[-20]) > 0.005              # still moving when the recording stops
            assert 0.5 < d["end_from_goal_rad"] <= 1.5 + 1e-9
        if d["role"] == "far":
            assert abs(d["end_from_goal_rad"] - 1.25) <= 0.25 + 1e-9   # 1.0-1.5 rad from the goal
        if d["role"] == "limit":
            j = d["limit_joint"]
            assert np.sum(np.abs(q[:, j] - d["limit_rad"]) < 2e-4) * 0.002 > 0.1   # resting on it for a stretch


def test_limit_stretch_found_on_the_right_joint_with_the_robots_limits(xarm):
    folder, meta = xarm
    robot = load_robot("xarm7")
    demos = load_demos(folder, q_min=robot.q_min, q_max=robot.q_max, robot="xarm7")
    notes = "\n".join(demos.notes)
    assert "joint limits: the xarm7's" in notes
    limit = [i for i, r in enumerate(roles(meta)) if r == "limit"]
    hits = [n for n in demos.notes if "rests on its" in n]
    assert limit and len(hits) == len(limit)
    for i in limit:
        assert any(n.startswith(f"demo {i}: joint 4 rests on its lower limit (q_3_ = -0.192") for n in hits)
    assert "warning" not in notes


def test_no_limit_cuts_without_robot_and_panda_limits_warned_on_another_arm(xarm):
    folder, _ = xarm
    plain = load_demos(folder, robot="none")
    assert "joint limits: none applied" in "\n".join(plain.notes)
    assert not any("rests on its" in n for n in plain.notes)
    wrong = load_demos(folder, robot="panda")   # the Panda's limits on an xArm: false cuts, and a warning
    notes = "\n".join(wrong.notes)
    assert notes.count("rests on its") > len(plain.x) and "joint 4 (q_3_) is outside the limits" in notes


def test_short_demos_dropped_by_name_and_the_far_one_joined(xarm):
    folder, meta = xarm
    demos = load_demos(folder)
    notes = "\n".join(demos.notes)
    r = roles(meta)
    for i, role in enumerate(r):
        if role.startswith("aborted"):
            assert f"demo {i} ({meta['demos'][i]['file']}): " in notes and "too few to estimate a velocity" in notes
    assert sorted(demos.dropped) == sorted(str(i) for i, role in enumerate(r) if role.startswith("aborted"))
    far = r.index("far")   # kept: its end counts in the attractor, and a tail joins it to that
    assert f"demo {far}: it ends" in notes and "joined to it by a" in notes and "recomputed" not in notes
    kept = [role for role in r if role not in ("aborted0", "aborted1")]
    assert demos.n_demos == len(kept) and list(demos.kept) == [str(i) for i, role in enumerate(r) if role in kept]
    assert str(far) in demos.tails
    ends = [np.loadtxt(folder / meta["demos"][i]["file"], delimiter=",", skiprows=1)[-1, 1:8]
            for i, role in enumerate(r) if role in ("normal", "limit", "far")]
    assert np.allclose(demos.target, np.mean(ends, axis=0), atol=1e-4, rtol=0)   # the mean of the resting ends
    for x in demos.x:
        assert np.linalg.norm(x[-1] - demos.target) <= 0.05 * 4.5   # every kept demo ends near it (or on it)


def test_one_tolerance_for_repair_and_validation():
    """A long demo never comes to rest: it passes the goal and goes on (cut where it comes closest); the two
    short ones end 0.1 rad apart: within the tolerance of the recordings (0.05 x their extent, the long
    one's whole way included) and joined by no tail, but not within that of the kept demos' own extent."""
    t = np.arange(0, 3.0, 0.01)
    s = (10 * (t / 3) ** 3 - 15 * (t / 3) ** 4 + 6 * (t / 3) ** 5)[:, None]
    goal = np.zeros(2)
    starts, ends = [goal + [0.3, 0.4], goal + [0.4, 0.3]], [goal + [0.05, 0.0], goal - [0.05, 0.0]]
    xs = [a + (b - a) * s for a, b in zip(starts, ends)]
    xs = [np.vstack([x, np.repeat(x[-1:], 60, axis=0)]) for x in xs]       # come to rest
    xs.append(goal + [0.3, 0.3] - (t / 3)[:, None] * [10.3, 10.3])          # through the goal, never at rest
    ts = [np.arange(len(x)) * 0.01 for x in xs]
    vs = [np.gradient(x, tt, axis=0) for x, tt in zip(xs, ts)]
    fixed = repair(xs, vs, ts, source="<test>")
    assert fixed.kept == ["0", "1", "2"] and fixed.dropped == {} and fixed.tails == {}
    assert fixed.tolerance == pytest.approx(0.05 * fixed.extent) and fixed.tolerance > 0.05
    demos = from_arrays(fixed.x, fixed.x_dot, fixed.t, target=fixed.target, extent=fixed.extent)
    assert demos.n_demos == 3
    with pytest.raises(DataError, match="more than the tolerance"):   # the kept demos' own extent is smaller
        from_arrays(fixed.x, fixed.x_dot, fixed.t, target=fixed.target)


# README commands, each run as typed (in a fresh folder) ---------------------------------------
README = [
    "lpvds record-demos ur5 wipe --out ur5-wipe",
    "lpvds learn ur5-wipe --robot ur5 --out ur5-wipe.npz --json",
    "lpvds record-demos panda stack --out panda-stack",
    "lpvds learn panda-stack --robot panda --out panda-stack.npz --json",
    "lpvds record-demos xarm7 pour --out xarm7-pour",
    "lpvds learn xarm7-pour --robot xarm7 --out xarm7-pour.npz --json",
    "lpvds learn xarm7-pour --out xarm7-declared.npz --json",
    "lpvds learn xarm7-pour --robot none --out xarm7-pour-nolimits.npz --json",
]


@pytest.fixture(scope="module")
def readme_runs(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("readme")
    return cwd, {line: lpvds_typed(line, cwd) for line in README}


@pytest.mark.parametrize("robot,task", CLASSIC_TASKS)
def test_every_generated_recording_is_learned_and_certified(readme_runs, robot, task):
    cwd, runs = readme_runs
    rec = runs[f"lpvds record-demos {robot} {task} --out {robot}-{task}"]
    assert rec.returncode == 0, rec.stderr
    r = runs[f"lpvds learn {robot}-{task} --robot {robot} --out {robot}-{task}.npz --json"]
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["certified"] is True and out["fit_rel_error"] < 0.5
    printed = r.stderr
    for repair_note in ("of rest at the start trimmed", "never comes to rest", "cut at its closest approach",
                        "rests on its", "attractor: mean final configuration", "joined to it by a",
                        "too few to estimate a velocity", f"joint limits: the {robot}'s"):
        assert "data: " in printed and repair_note in printed, repair_note
    assert (cwd / f"{robot}-{task}.npz").is_file()


def test_learn_with_robot_none_applies_no_limits(readme_runs):
    _, runs = readme_runs
    r = runs["lpvds learn xarm7-pour --robot none --out xarm7-pour-nolimits.npz --json"]
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["certified"] is True
    assert "data: joint limits: none applied" in r.stderr and "rests on its" not in r.stderr
    assert "declared by recording.json" not in r.stderr
    assert json.loads(r.stdout)["rollouts"]["limits"] is None   # nor does its check of the rollouts


def test_learn_without_robot_uses_the_robot_the_recording_declares(readme_runs, tmp_path):
    cwd, runs = readme_runs
    r = runs["lpvds learn xarm7-pour --out xarm7-declared.npz --json"]
    assert r.returncode == 0, r.stderr
    assert "data: robot xarm7 declared by recording.json" in r.stderr
    assert "joint limits: the xarm7's" in r.stderr and "joint 4 rests on its lower limit" in r.stderr
    checked = json.loads(r.stdout)["rollouts"]       # the rollouts checked against the limits declared
    assert checked["limits"] == "the xarm7's" and len(checked["beyond_limits"]) == checked["starts"]
    assert checked["leave_limits"] == [k for k, by in enumerate(checked["beyond_limits"]) if by > 0]
    explicit = runs["lpvds learn xarm7-pour --robot xarm7 --out xarm7-pour.npz --json"]
    assert json.loads(r.stdout)["fit_rel_error"] == json.loads(explicit.stdout)["fit_rel_error"]
    # check re-reads the data the way learn did: the declaration again
    c = lpvds("check", cwd / "xarm7-declared.npz", cwd / "xarm7-pour", "--json", cwd=cwd)
    assert c.returncode == 0, c.stdout + c.stderr


def test_a_broken_declaration_is_named_and_nothing_is_written(xarm, tmp_path):
    import shutil
    folder = tmp_path / "rec"
    shutil.copytree(xarm[0], folder)
    meta = json.loads((folder / "recording.json").read_text())
    meta["q_min"] = meta["q_min"][:3]
    (folder / "recording.json").write_text(json.dumps(meta))
    r = lpvds("learn", folder, "--out", tmp_path / "m.npz", "--workers", "0")
    assert r.returncode == 2 and "recording.json" in r.stderr and "q_min" in r.stderr
    assert not (tmp_path / "m.npz").exists()


def test_learn_with_a_urdf_path_and_a_robot_of_the_wrong_size(xarm, tmp_path):
    folder, _ = xarm
    urdf = robot_urdf("xarm7")
    r = lpvds("learn", folder, "--robot", urdf, "--out", tmp_path / "m.npz", "--json", "--workers", "0")
    assert r.returncode == 0, r.stderr
    assert "joint limits: the xarm7's" in r.stderr and "joint 4 rests on its lower limit" in r.stderr
    checked = json.loads(r.stdout)["rollouts"]       # the rollouts checked against the limits declared
    assert checked["limits"] == "the xarm7's" and len(checked["beyond_limits"]) == checked["starts"]
    assert checked["leave_limits"] == [k for k, by in enumerate(checked["beyond_limits"]) if by > 0]
    r = lpvds("learn", folder, "--robot", "ur5", "--out", tmp_path / "m6.npz")
    assert r.returncode == 2 and "7 joints, but the ur5's joint limits are for 6" in r.stderr
    assert not (tmp_path / "m6.npz").exists()


def test_notes_printed_before_the_error_when_learning_fails(xarm, tmp_path):
    folder, _ = xarm
    r = lpvds("learn", folder, "--robot", "xarm7", "--target", "3,1,0,2,0,2", "--out", tmp_path / "m.npz",
              "--json", "--workers", "0")
    assert r.returncode == 2 and r.stdout == "" and not (tmp_path / "m.npz").exists()
    lines = r.stderr.strip().splitlines()
    assert lines[-1].startswith("lpvds learn: error: ") and "the given attractor has 6 values" in lines[-1]
    data = [ln for ln in lines[:-1] if ln.startswith("data: ")]
    assert any("of rest at the start trimmed" in ln for ln in data)
    assert any("too few to estimate a velocity" in ln for ln in data)


# simulate: the target and the planned path inside the Panda's limits ----------------------------
def _model(tmp_path, name, starts, target, bulge=0.0):
    from lpvds import LPVDS
    t = np.linspace(0, 4, 401)
    s = (10 * (t / 4) ** 3 - 15 * (t / 4) ** 4 + 6 * (t / 4) ** 5)[:, None]
    xs = []
    for start in starts:
        x = start + (target - start) * s
        x[:, 3] += bulge * np.sin(np.pi * s[:, 0])
        xs.append(x)
    demos = from_arrays(np.array(xs), t=t, target=target)
    est = LPVDS("per-joint", n_components=2, check_samples=2000).fit_demos(demos)
    path = tmp_path / f"{name}.npz"
    est.model_.provenance["starts"] = [x[0].tolist() for x in xs]
    est.model_.save(path)
    return path


def test_simulate_refuses_a_target_or_a_plan_outside_the_limits(tmp_path):
    inside = np.array([0.0, -0.3, 0.0, -2.0, 0.0, 1.9, 0.8])
    offsets = [np.array([0.4, 0.3, -0.2, 0.3, 0.2, -0.3, 0.3]) * k for k in (1.0, 1.2, 1.4)]
    outside = inside + np.array([0, 0, 0, 2.2, 0, 0, 0])              # panda_joint4 = 0.2 > -0.0698
    m = _model(tmp_path, "target", [outside - [0, 0, 0, 2.5, 0, 0, 0] + o for o in offsets], outside)
    r = lpvds("simulate", m, "--rrd", tmp_path / "t.rrd")
    assert r.returncode == 2 and "the model's target" in r.stderr and "panda_joint4 = 0.2 rad" in r.stderr
    assert not (tmp_path / "t.rrd").exists()
    m = _model(tmp_path, "bulge", [inside + o * (1 + 0.2 * k) for k, o in enumerate(offsets)], inside, bulge=2.6)
    res = [lpvds("simulate", m, "--start", k, "--rrd", tmp_path / f"b{k}.rrd", "--seconds", "8") for k in range(3)]
    refused = [r for r in res if r.returncode == 2]
    assert refused, [r.stderr for r in res]
    for r in refused:
        assert "the planned path" in r.stderr and "panda_joint4" in r.stderr and "at t = " in r.stderr
    assert all(r.returncode in (0, 2) for r in res)


def test_a_certify_solve_that_stalls_at_the_tight_gap_is_solved_at_the_proposal_gap(readme_runs):
    """ur5 wipe without demo 5: Clarabel stalls ("optimal_inaccurate") at the 1e-7 gap in one
    subsystem's certify solve; the retry at 1e-5 (same feasibility) is optimal, and the numpy
    check certifies the model."""
    from dataclasses import replace
    from lpvds import LPVDS
    cwd, runs = readme_runs
    assert runs["lpvds record-demos ur5 wipe --out ur5-wipe"].returncode == 0
    meta = json.loads((cwd / "ur5-wipe" / "recording.json").read_text())
    d = load_demos(cwd / "ur5-wipe", q_min=np.array(meta["q_min"]), q_max=np.array(meta["q_max"]), robot="ur5")
    keep = [i for i in range(d.n_demos) if i != 5]
    d = replace(d, x=tuple(d.x[i] for i in keep), x_dot=tuple(d.x_dot[i] for i in keep), t=tuple(d.t[i] for i in keep))
    est = LPVDS("per-joint", check_samples=20_000).fit_demos(d)
    assert est.certificate_.certified and max(est.certificate_.lmi_max) < 0


def test_check_loads_the_data_as_learn_did(readme_runs, tmp_path):
    """`lpvds check MODEL FOLDER` repairs the recordings with the limits and attractor learn used
    (recorded in the model), so the model is recognised as the one learned from them."""
    cwd, runs = readme_runs
    assert runs["lpvds learn ur5-wipe --robot ur5 --out ur5-wipe.npz --json"].returncode == 0
    r = lpvds("check", "ur5-wipe.npz", "ur5-wipe", "--samples", "2000", "--json", cwd=cwd)
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.loads(r.stdout)["learned_from_data"] is True and "data loaded as for learning: robot ur5" in r.stderr
    goal = json.loads((cwd / "xarm7-pour" / "recording.json").read_text())["goal"]
    target = ",".join(f"{v:.6f}" for v in goal)
    r = lpvds("learn", str(cwd / "xarm7-pour"), f"--target={target}", "--out", str(tmp_path / "t.npz"), "--json", cwd=cwd)
    assert r.returncode == 0, r.stderr
    r = lpvds("check", str(tmp_path / "t.npz"), str(cwd / "xarm7-pour"), "--samples", "2000", "--json", cwd=cwd)
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.loads(r.stdout)["learned_from_data"] is True
