"""Every demonstration counts: demos of a redundant arm whose elbow ends elsewhere (and demos that stop short)
are kept and joined to the attractor by tails; joints that never move are kept at their value. Recordings
from ``lpvds record-demos panda elbow`` and ``panda planar``, made and learned as the README types them."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("pinocchio")

from lpvds.data import load_demos  # noqa: E402
from lpvds.learner import LPVDS  # noqa: E402


#: the README's commands for these recordings, run as typed
README = ["lpvds record-demos panda elbow --out panda-elbow", "lpvds learn panda-elbow --out panda-elbow.npz --json",
          "lpvds record-demos panda planar --out panda-planar", "lpvds learn panda-planar --out panda-planar.npz --json"]


@pytest.fixture(scope="module")
def typed(tmp_path_factory):
    """Each README command's CompletedProcess, run in one folder in order."""
    cwd = tmp_path_factory.mktemp("typed")
    out = {}
    for line in README:
        out[line] = subprocess.run([sys.executable, "-m", "lpvds.cli", *line.split()[1:]], cwd=cwd,
                                   capture_output=True, text=True, timeout=600)
        assert out[line].returncode == 0, (line, out[line].stderr[-2000:])
    return cwd, out


def recording(typed, name):
    cwd, _ = typed
    return cwd / name, json.loads((cwd / name / "recording.json").read_text())


@pytest.fixture(scope="module")
def elbow(typed):
    return recording(typed, "panda-elbow")


@pytest.fixture(scope="module")
def planar(typed):
    return recording(typed, "panda-planar")


def moving(meta):
    return [str(i) for i, d in enumerate(meta["demos"]) if not d["role"].startswith("aborted")]


def test_the_recordings_have_their_stress_features(elbow, planar):
    folder, meta = elbow
    lo, hi = meta["end_spread_rad"]
    assert 0.4 <= lo and hi <= 1.7 and hi - lo > 0.3              # the elbow ends elsewhere in every demo
    demos = [d for d in meta["demos"] if not d["role"].startswith("aborted")]
    assert all(d["hand_offset_m"] < 1e-6 for d in demos)           # the hand at one place
    ends = [np.loadtxt(folder / d["file"], delimiter=",", skiprows=1)[-1, -3:] for d in demos]
    short = [d for d in demos if d["role"] == "short"]
    assert short and all(0.1 - 1e-6 <= d["short_of_goal_rad"] <= 0.2 + 1e-6 for d in short)
    full = [e for e, d in zip(ends, demos) if d["role"] == "normal"]
    assert np.ptp(np.array(full), axis=0).max() < 1e-3            # the hand's position column agrees
    folder, meta = planar
    assert meta["moving_joints"] == [1, 3]
    for d in meta["demos"]:
        q = np.loadtxt(folder / d["file"], delimiter=",", skiprows=1, ndmin=2)[:, 1:8]
        for j, value in meta["constant_joints"].items():
            assert np.all(q[:, int(j)] == value)                  # exactly one value, in every sample


def test_redundant_elbow_every_demo_kept_joined_and_certified(elbow):
    folder, meta = elbow
    demos = load_demos(folder)
    assert list(demos.kept) == moving(meta)                        # every demo that moves
    assert sorted(demos.dropped) == sorted(set(map(str, range(len(meta["demos"])))) - set(moving(meta)))
    assert all("too few to estimate a velocity" in why for why in demos.dropped.values())
    notes = "\n".join(demos.notes)
    assert set(demos.tails) == set(demos.kept)                     # each ends away from the mean end
    for label in demos.kept:
        assert f"demo {label}: it ends " in notes
    assert "joined to it by a" in notes and "learn it separately" not in notes
    for x, v in zip(demos.x, demos.x_dot):
        assert np.array_equal(x[-1], demos.target) and not v[-1].any()
    est = LPVDS(seed=0).fit_demos(demos)
    assert est.certificate_.certified and est.fit_rel_error_ < 0.9


def test_joints_that_never_move_are_kept_and_held(planar):
    folder, meta = planar
    demos = load_demos(folder)
    assert list(demos.kept) == moving(meta)
    still = [int(j) for j in meta["constant_joints"]]
    assert np.array_equal(demos.target[still], [meta["constant_joints"][str(j)] for j in still])
    assert any("never move in any demo: kept at that value" in n and "'q_0_'" in n for n in demos.notes)
    est = LPVDS(seed=0).fit_demos(demos)
    assert est.certificate_.certified and est.fit_rel_error_ < 0.5
    q = demos.x[0][::200]
    assert np.abs(est.predict(q)[:, still]).max() < 1e-9          # ẋ = 0 on them


def test_learn_json_says_which_demos_were_kept(typed, elbow, planar):
    _, runs = typed
    for (folder, meta), line in ((elbow, README[1]), (planar, README[3])):
        r = runs[line]
        out = json.loads(r.stdout)
        assert out["certified"] is True and out["demos_kept"] == moving(meta)
        assert [d["demo"] for d in out["demos_dropped"]] == sorted((d["demo"] for d in out["demos_dropped"]), key=int)
        assert len(out["demos_dropped"]) == 2 and all("too few" in d["reason"] for d in out["demos_dropped"])
        assert set(out["demos_tails"]) <= set(out["demos_kept"])
        total = len(meta["demos"])
        assert f"demos: kept {total - 2} of {total}" in r.stderr and "dropped demo" in r.stderr
        figures = out["rollouts"]   # the bars: every rollout at the attractor within 1.5x, no faster than 1.2x
        assert max(figures["time_to_target_ratio"]) <= 1.5 and max(figures["peak_speed_ratio"]) <= 1.2
