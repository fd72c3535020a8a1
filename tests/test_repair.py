"""Raw libfranka-style recordings: jittered clock, rest, a demo that never stops, a joint on its limit."""

from __future__ import annotations

import numpy as np
import pytest

from lpvds import LPVDS
from lpvds.data import load_franka_csv
from lpvds.limits import PANDA_Q_MAX

TARGET = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.8])


def min_jerk(s):
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def write_recording(path, start, *, move_s=3.0, rest_before=0.5, rest_after=0.5, drift=0.0, limit_joint=None,
                    seed=0):
    """A 1 kHz recording with ±10 % timestamp jitter: rest, a min-jerk motion start -> TARGET, rest."""
    rng = np.random.default_rng(seed)
    total = rest_before + move_s + rest_after
    t = np.cumsum(1e-3 * (1 + rng.uniform(-0.1, 0.1, int(total * 1000))))
    s = np.clip((t - rest_before) / move_s, 0, 1)[:, None]
    q = start + (TARGET - start) * min_jerk(s)
    q += drift * np.clip(t - rest_before - move_s, 0, None)[:, None] * np.ones(7)  # never comes to rest
    if limit_joint is not None:  # the joint's path bulges past its upper limit: it rests there a while
        q[:, limit_joint] += 1.0 * np.sin(np.pi * s[:, 0])
        q[:, limit_joint] = np.minimum(q[:, limit_joint], PANDA_Q_MAX[limit_joint])
    q += rng.normal(0, 2e-5, q.shape)  # encoder noise
    header = ",".join(["time"] + [f"q_{i}_" for i in range(7)])
    np.savetxt(path, np.column_stack([t, q]), delimiter=",", header=header, comments="")


@pytest.fixture
def recordings(tmp_path):
    starts = [TARGET + np.array(d) for d in ([0.5, 1.7, -0.3, 0.4, 0.3, -0.2, 0.4], [0.4, 0.4, -0.2, 0.5, 0.2, -0.3, 0.5],
                                             [0.6, 0.2, -0.4, 0.3, 0.4, -0.1, 0.3], [0.5, 0.35, -0.25, 0.45, 0.25, -0.25, 0.35])]
    write_recording(tmp_path / "d0.csv", starts[0], limit_joint=1, seed=0)   # joint 2 held on its limit
    write_recording(tmp_path / "d1.csv", starts[1], rest_after=3.0, seed=1)  # stops late
    write_recording(tmp_path / "d2.csv", starts[2], drift=0.05, seed=2)      # never stops
    write_recording(tmp_path / "d3.csv", starts[3], seed=3)
    return tmp_path


def test_repairs_are_printed_and_the_model_is_certified(recordings):
    demos = load_franka_csv(recordings, robot="panda")  # the Panda's limits only when asked for
    notes = "\n".join(demos.notes)
    assert "demo 1: 2.9" in notes and "s of rest at the end trimmed" in notes
    assert "demo 2: never comes to rest" in notes
    assert "demo 0: joint 2 rests on its upper limit" in notes
    assert "attractor: mean final configuration" in notes
    assert np.linalg.norm(demos.target - TARGET) < 1e-3
    assert max(len(x) for x in demos.x) < 3000 + 2 * 200 + 1   # rest trimmed to 0.2 s each side
    est = LPVDS("per-joint", n_components=2, check_samples=20_000).fit_demos(demos)
    assert est.certificate_.certified and est.fit_rel_error_ < 0.5


def test_no_limits_unless_the_robot_is_given(recordings):
    notes = "\n".join(load_franka_csv(recordings).notes)
    assert "joint limits: none applied" in notes and "rests on its" not in notes


def test_given_attractor_and_far_ends_joined_by_tails(recordings):
    """At the given attractor nothing is joined; far from every demo's end, every demo is kept and joined
    to it by a smooth tail: at the demo's step, ending there at rest, never faster than the demo."""
    near = load_franka_csv(recordings, target=TARGET)
    assert "attractor: the one given" in " ".join(near.notes)
    assert near.tails == {} and near.kept == ("0", "1", "2", "3") and near.dropped == {}
    far = TARGET + 0.8
    demos = load_franka_csv(recordings, target=far)
    assert demos.kept == ("0", "1", "2", "3") and set(demos.tails) == set(demos.kept)
    notes = "\n".join(demos.notes)
    assert "kept 4 of 4 demos (4 joined to the attractor by a tail)" in notes
    for label, x, v, t in zip(demos.kept, demos.x, demos.x_dot, demos.t):
        assert f"demo {label}: " in notes and "joined to it by a" in notes
        assert np.array_equal(x[-1], far) and np.array_equal(v[-1], np.zeros(7))
        n_tail = int(round(demos.tails[label] / np.median(np.diff(t))))
        tail = slice(len(x) - n_tail - 1, None)
        assert np.allclose(np.diff(t[tail]), np.median(np.diff(t)))
        speed = np.linalg.norm(v, axis=1)
        if label != "2":   # (demo 2, never at rest, is cut where it comes closest: at its start)
            assert speed[tail].max() <= 0.5 * speed[:tail.start + 1].max() + 1e-9   # brisk, slower than the demo
        assert np.linalg.norm(np.diff(x[tail], axis=0), axis=1).max() <= speed.max() * np.diff(t).max() * 1.01
