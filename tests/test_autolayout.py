"""Tests of lpvds.autolayout (``--layout auto``) and lpvds.stacking: independent mechanisms are
found as subsystems, one mechanism stays whole, and the CLI prints and saves what it chose."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import make_demos
from lpvds.autolayout import deviations, propose_layout
from lpvds.data import from_arrays, load_demos
from lpvds.errors import LayoutError
from lpvds.examples import OPENBOX
from lpvds.layout import Layout, Subsystem, parse_layout
from lpvds.stacking import stack_arms


def mechanism_demos(k: int, seed: int, demos: int = 16):
    """Demos of one k-coordinate mechanism: all coordinates follow one path g(s) (a random cubic
    ending at the origin), each demo with its own timing s(t) (delay, duration) and width: what
    its coordinates share from demo to demo, as the joints of one arm do."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 8.0, 0.02)
    c = rng.normal(size=(3, k))                                      # g(s) = Σ_m c_m (1 − s)^(m+1)
    xs, vs = [], []
    for _ in range(demos):
        delay, duration, width = rng.uniform(0, 1.5), rng.uniform(3, 5), rng.uniform(0.8, 1.2)
        u = np.clip((t - delay) / duration, 0, 1)
        s, ds = u * u * (3 - 2 * u), 6 * u * (1 - u) / duration     # smoothstep and its rate [1/s]
        r = 1 - s
        x = width * sum(np.outer(r ** (m + 1), c[m]) for m in range(3))
        v = -width * sum(np.outer((m + 1) * r ** m * ds, c[m]) for m in range(3))
        xs.append(x)
        vs.append(v)
    return from_arrays(np.array(xs), np.array(vs), t=t, target=np.zeros(k))


def side_by_side(systems, order):
    """Demos of independent systems as one data set, coordinates permuted by ``order``."""
    x = np.concatenate([np.stack(s.x) for s in systems], axis=2)[:, :, order]
    v = np.concatenate([np.stack(s.x_dot) for s in systems], axis=2)[:, :, order]
    return from_arrays(x, v, t=systems[0].t[0], target=np.zeros(x.shape[2]))


def owners(layout) -> list[set[int]]:
    return sorted((set(s.owns) for s in layout.subsystems), key=min)


def test_independent_systems_become_subsystems():
    """A 3-D and a 2-D mechanism with their own timing, coordinates interleaved."""
    a, b = mechanism_demos(3, seed=1), mechanism_demos(2, seed=2)
    order = [0, 3, 1, 4, 2]  # new coordinate c is old coordinate order[c]: a=0,1,2 → 0,2,4; b → 1,3
    auto = propose_layout(side_by_side([a, b], order))
    assert owners(auto.layout) == [{0, 2, 4}, {1, 3}]
    assert all(s.p == 0 for s in auto.layout.subsystems)  # independent: nobody reads anybody
    assert auto.layout.name == "auto" and auto.merges and min(z for z, _ in auto.merges) >= 4.0


def test_one_arm_stays_whole():
    """The 7 joints of one Panda demonstration move as one: a single subsystem."""
    auto = propose_layout(load_demos(OPENBOX))
    assert owners(auto.layout) == [set(range(7))]


def test_stacked_arms_are_recovered():
    """Three arms replaying openbox demos with their own delays: the arms, and no reads."""
    demos = stack_arms([load_demos(OPENBOX)], 3, offset_s=2.0, n_demos=18, seed=0)
    auto = propose_layout(demos)
    assert owners(auto.layout) == [set(range(0, 7)), set(range(7, 14)), set(range(14, 21))]
    assert "3 subsystems" in auto.describe(tuple(demos.names))


def test_unrelated_coordinates_are_not_merged():
    """Six 1-D mechanisms with their own timing: no coordinate pair passes the permutation test."""
    systems = [mechanism_demos(1, seed=10 + k) for k in range(6)]
    auto = propose_layout(side_by_side(systems, list(range(6))))
    assert len(auto.layout.subsystems) == 6


def test_deviations_have_unit_rms_and_zero_mean_over_demos():
    R = deviations(make_demos(3, seed=1, starts=8), samples=50)
    assert R.shape == (8, 50, 3)
    np.testing.assert_allclose(R.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.sqrt(np.mean(R ** 2, axis=(0, 1))), 1.0, rtol=1e-12)


def test_too_few_demos_is_a_clear_error():
    with pytest.raises(LayoutError, match="at least 4"):
        propose_layout(make_demos(3, seed=1, starts=3))


def test_stack_arms_sessions_delays_and_copies():
    task = load_demos(OPENBOX)
    d = stack_arms([task], 3, offset_s=1.0, n_demos=18, seed=4)
    assert d.n_demos == 18 and d.x[0].shape == (len(task.x[0]) + 100, 21)
    first = np.stack([x[0] for x in d.x])  # each arm waits at its demo's start: which demo it replays
    starts = np.stack([x[0] for x in task.x])
    replayed = np.array([[int(np.argmin(np.linalg.norm(starts - s[7 * a:7 * a + 7], axis=1))) for a in range(3)]
                         for s in first])
    assert all(len(set(row)) == 3 for row in replayed)  # never the same demo in the same session
    assert all(np.bincount(replayed[:, a], minlength=9).tolist() == [2] * 9 for a in range(3))  # each twice
    ten = stack_arms([task], 10, offset_s=1.0)   # more arms than demos: still no two arms in step (test_stacking.py)
    arms = np.stack(ten.x)                       # (sessions, T, 70)
    assert all(not np.array_equal(arms[:, :, 7 * a:7 * a + 7], arms[:, :, 63:70]) for a in range(9))


def test_cli_learn_auto_prints_and_saves_the_layout(tmp_path):
    data = tmp_path / "arms.npz"
    r = subprocess.run([sys.executable, "-m", "lpvds.cli", "stack", str(OPENBOX), "--arms", "2", "--sessions", "18",
                        "--out", str(data)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    saved = tmp_path / "layout.json"
    r = subprocess.run([sys.executable, "-m", "lpvds.cli", "learn", str(data), "--layout", "auto", "--save-layout",
                        str(saved), "--out", str(tmp_path / "m.npz"), "--workers", "0", "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "auto layout: 2 subsystems" in r.stderr + r.stdout
    out = json.loads(r.stdout)
    assert out["layout"] == "auto" and out["certified"]
    layout = parse_layout(str(saved), 14)
    assert owners(layout) == [set(range(7)), set(range(7, 14))]
    assert [s["owns"] for s in out["subsystems"]] == [list(s.owns) for s in layout.subsystems]


def test_cli_save_layout_into_a_missing_folder_changes_nothing(tmp_path):
    r = subprocess.run([sys.executable, "-m", "lpvds.cli", "learn", str(OPENBOX), "--save-layout",
                        str(tmp_path / "no" / "l.json"), "--out", str(tmp_path / "m.npz")], capture_output=True, text=True)
    assert r.returncode != 0 and "does not exist" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "m.npz").exists()


def test_stack_arms_weak_coupling_is_consistent():
    """Arm a follows c × arm a−1's distance to its target: positions and velocities agree, the
    targets do not move, and the coupled arm's deviations now co-vary with its neighbour's."""
    task = load_demos(OPENBOX)
    free = stack_arms([task], 2, offset_s=1.0, n_demos=18, seed=1)
    coupled = stack_arms([task], 2, offset_s=1.0, n_demos=18, coupling=0.3, seed=1)
    np.testing.assert_allclose(coupled.target, free.target, atol=1e-9)
    d = 3
    dt = coupled.t[d][1] - coupled.t[d][0]
    fd = np.gradient(coupled.x[d][:, 7:], dt, axis=0) - np.gradient(free.x[d][:, 7:], dt, axis=0)
    np.testing.assert_allclose(coupled.x_dot[d][:, 7:] - free.x_dot[d][:, 7:], fd, atol=0.05)
    np.testing.assert_array_equal(coupled.x[d][:, :7], free.x[d][:, :7])


def test_a_coordinate_that_swings_out_and_back_reads_what_explains_it():
    """x1 swings out and back (the same x1 on the way out and back, with opposite velocities) while x0
    moves on; their widths vary independently from demo to demo, so the demos do not differ together
    and steps 1-4 keep them apart. x1's velocity is not a function of x1, but it is one of (x0, x1):
    step 5 makes subsystem {1} read coordinate 0, and only that."""
    rng = np.random.default_rng(7)
    t = np.arange(0.0, 6.0, 0.01)
    u = np.clip((t - 0.5) / 4.0, 0, 1)
    s, ds = u * u * (3 - 2 * u), 6 * u * (1 - u) / 4.0
    xs, vs = [], []
    for _ in range(12):
        w0, w1 = rng.uniform(0.7, 1.3, size=2)
        xs.append(np.column_stack([w0 * (1 - s), w1 * np.sin(np.pi * s)]))
        vs.append(np.column_stack([-w0 * ds, w1 * np.pi * np.cos(np.pi * s) * ds]))
    demos = from_arrays(np.array(xs), np.array(vs), t=t, target=np.zeros(2))
    plain = propose_layout(demos, read_gain=None, linear_gain=None)
    assert owners(plain.layout) == [{0}, {1}] and all(sub.p == 0 for sub in plain.layout.subsystems)
    auto = propose_layout(demos)
    reads = {sub.owns: sub.reads for sub in auto.layout.subsystems}
    assert reads[(1,)] == (0,)


def test_screen_gains_find_the_coordinate_a_residual_depends_on():
    """A residual that is a step function of coordinate 3 (plus noise): the binned held-out fit on
    coordinate 3 explains most of it, on the unrelated coordinates next to nothing."""
    from lpvds.autolayout import quantile_bins, screen_gains
    rng = np.random.default_rng(3)
    X = rng.normal(size=(1000, 6))
    r = np.column_stack([np.sign(X[:, 3]), -np.sign(X[:, 3])]) + 0.1 * rng.normal(size=(1000, 2))
    folds = np.arange(1000) % 5
    gains = screen_gains(r, quantile_bins(X), folds, [0, 1, 2, 3, 4, 5])
    total = float(np.sum(r ** 2))
    assert gains[3] > 0.8 * total
    assert np.all(np.abs(np.delete(gains, 3)) < 0.05 * total)


def test_the_explaining_read_is_found_among_many_candidates():
    """The swinging x1 and the x0 that explains it, among 30 unrelated coordinates with their own
    timing, each coordinate its own subsystem: step 5 tries only the screened candidates (31 > 16)
    and still makes {1} read x0, with the reads it gets when every candidate is tried (the
    unrelated coordinates' own chance reads may differ: the screen ranks, it does not decide)."""
    from lpvds.autolayout import explaining_reads
    rng = np.random.default_rng(7)
    t = np.arange(0.0, 6.0, 0.01)

    def smooth(delay, duration):
        u = np.clip((t - delay) / duration, 0, 1)
        return u * u * (3 - 2 * u), 6 * u * (1 - u) / duration

    s, ds = smooth(0.5, 4.0)
    xs, vs = [], []
    for _ in range(12):
        w0, w1 = rng.uniform(0.7, 1.3, size=2)
        cols = [w0 * (1 - s), w1 * np.sin(np.pi * s)]
        dcols = [-w0 * ds, w1 * np.pi * np.cos(np.pi * s) * ds]
        for _ in range(30):
            sk, dsk = smooth(rng.uniform(0, 1.5), rng.uniform(3, 4.5))
            w = rng.uniform(0.7, 1.3)
            cols.append(w * (1 - sk))
            dcols.append(-w * dsk)
        xs.append(np.column_stack(cols))
        vs.append(np.column_stack(dcols))
    demos = from_arrays(np.array(xs), np.array(vs), t=t, target=np.zeros(32))
    singles = Layout(32, tuple(Subsystem((i,)) for i in range(32)), "singles")   # step 5 on its own
    screened = explaining_reads(demos, singles)
    assert 0 in screened.subsystems[1].reads
    full = explaining_reads(demos, singles, screen=None)
    assert screened.subsystems[1] == full.subsystems[1]


def shared_timing_demos(sizes, share: float, seed: int, demos: int):
    """Mechanisms of the given sizes, each following its own random cubic path to the origin, whose
    delay and duration in a demo are share × a draw common to all of them + (1 − share) × their own:
    mechanisms coupled through part of their timing, as the limbs of one body are."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 8.0, 0.02)
    paths = [rng.normal(size=(3, k)) for k in sizes]
    xs, vs = [], []
    for _ in range(demos):
        common = rng.uniform(0, 1, size=2)
        cols, dcols = [], []
        for c in paths:
            u_delay, u_duration = share * common + (1 - share) * rng.uniform(0, 1, size=2)
            delay, duration, width = 1.5 * u_delay, 3 + 2 * u_duration, rng.uniform(0.8, 1.2)
            u = np.clip((t - delay) / duration, 0, 1)
            s, ds = u * u * (3 - 2 * u), 6 * u * (1 - u) / duration
            cols.append(width * sum(np.outer((1 - s) ** (m + 1), c[m]) for m in range(3)))
            dcols.append(-width * sum(np.outer((m + 1) * (1 - s) ** m * ds, c[m]) for m in range(3)))
        xs.append(np.concatenate(cols, axis=1))
        vs.append(np.concatenate(dcols, axis=1))
    return from_arrays(np.array(xs), np.array(vs), t=t, target=np.zeros(sum(sizes)))


def test_few_demos_cannot_reach_z_merge_so_the_threshold_follows_them():
    """Three 2-D mechanisms sharing 70 % of their timing, 6 demos: the permutation null of 6 demos is
    so wide that even a coordinate against itself scores z ≈ 4.5, and the pairs' z stay below 3. With
    the threshold at a third of that score they are one subsystem; at z_merge alone they split."""
    demos = shared_timing_demos([2, 2, 2], 0.7, seed=0, demos=6)
    auto = propose_layout(demos, read_gain=None)
    assert 3.0 < auto.z_perfect < 6.0
    assert owners(auto.layout) == [set(range(6))]
    assert len(propose_layout(demos, read_gain=None, z_relative=None).layout.subsystems) > 1
    assert min(z for z, _ in auto.merges) < 3.0


def test_the_last_pair_is_one_comparison():
    """Two 2-D mechanisms sharing half of their timing, 16 demos: each is found at once (z ≫ 3); the
    two then score z below 3 (the chance maximum of the many pairs at the start), but as the only
    pair left they are one comparison, whose threshold is 1.9: merged. Without that (family_rate
    None) they stay two subsystems."""
    demos = shared_timing_demos([2, 2], 0.5, seed=1, demos=16)
    auto = propose_layout(demos, read_gain=None)
    assert owners(auto.layout) == [set(range(4))]
    assert 1.9 < auto.merges[-1][0] < 3.0 and all(z > 3.0 for z, _ in auto.merges[:-1])
    assert owners(propose_layout(demos, read_gain=None, family_rate=None).layout) == [{0, 1}, {2, 3}]


def test_no_merge_below_the_floor_however_few_the_demos():
    """4 demos: a coordinate against itself scores only z ≈ 2-3, so a third of it would merge at z
    below 1 (noise: 4 Baxter carry demos merged into 4 mixed subsystems whose field the arm could
    not follow). No merge is taken below z_floor = 1.5; with the floor at 0 more are."""
    demos = shared_timing_demos([2, 2, 2], 0.3, seed=2, demos=4)
    auto = propose_layout(demos, read_gain=None)
    assert all(z >= 1.5 for z, _ in auto.merges)
    assert auto.z_perfect / 3 < 1.5                            # the premise: the relative bar is below it
    loose = propose_layout(demos, read_gain=None, z_floor=0.0)
    assert len(loose.merges) > len(auto.merges)


def driven_demos(demos: int = 12, seed: int = 5):
    """x0 moves to the origin on its own timing and width; x1 is driven by it, ẋ1 = −2 x1 + 3 x0 (integrated
    along each demo); x2 is a mechanism of its own. x1's velocity is a linear function of (x0, x1)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 8.0, 0.01)

    def smooth(delay, duration, width):
        u = np.clip((t - delay) / duration, 0, 1)
        return width * (1 - u * u * (3 - 2 * u)), -width * 6 * u * (1 - u) / duration

    xs, vs = [], []
    for _ in range(demos):
        x0, v0 = smooth(rng.uniform(0, 1.5), rng.uniform(3, 5), rng.uniform(0.7, 1.3))
        x2, v2 = smooth(rng.uniform(0, 1.5), rng.uniform(3, 5), rng.uniform(0.7, 1.3))
        x1 = np.empty_like(t)
        x1[0] = rng.uniform(-0.5, 0.5)
        for k in range(len(t) - 1):              # the exact step of ẋ1 = −2 x1 + 3 x0 for x0 held over dt
            dt = t[k + 1] - t[k]
            x1[k + 1] = x1[k] * np.exp(-2 * dt) + 1.5 * x0[k] * (1 - np.exp(-2 * dt))
        v1 = -2 * x1 + 3 * x0
        xs.append(np.column_stack([x0, x1, x2]))
        vs.append(np.column_stack([v0, v1, v2]))
    return from_arrays(np.array(xs), np.array(vs), t=t, target=np.zeros(3))


def test_a_driven_coordinate_reads_its_driver_and_nothing_else():
    """Step 6 on single-coordinate subsystems: x1, whose velocity is −2 x1 + 3 x0, reads x0; x2, a
    mechanism of its own, reads nothing (a coordinate that fits it only by chance raises the held-out error)."""
    from lpvds.autolayout import linear_reads
    demos = driven_demos()
    singles = Layout(3, tuple(Subsystem((i,)) for i in range(3)), "singles")
    reads = {s.owns: s.reads for s in linear_reads(demos, singles).subsystems}
    assert reads[(1,)] == (0,)
    assert reads[(2,)] == ()


def test_the_bordered_linear_fits_equal_their_direct_solves():
    """linear_heldout_added (one block elimination per candidate) gives the held-out error of each
    candidate's own least-squares fit; adding x1's driver lowers x1's error to almost nothing."""
    from lpvds.autolayout import _fold_grams, linear_heldout, linear_heldout_added
    grams = _fold_grams(driven_demos())
    fast = linear_heldout_added(grams, [1], [1], [0, 2])
    direct = np.array([linear_heldout(grams, [1, j], [1]) for j in (0, 2)])
    np.testing.assert_allclose(fast, direct, rtol=1e-9, atol=1e-12)
    assert direct[0] < 1e-3 < linear_heldout(grams, [1], [1])
