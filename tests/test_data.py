"""Tests of lpvds.data: construction, every validation failure, and each file format."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io

from lpvds.data import (Demos, from_arrays, load_demos, load_franka_csv, load_lasa_mat,
                        load_npz, validate)
from lpvds.errors import DataError

PANDA = Path("/work/shared/data/panda_joint/openbox.npz")
SRC = "demo-source.npz"


def _arrays(D=3, T=50, n=2, seed=0):
    """D demos (D, T, n) that start apart and reach the origin with zero velocity."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, T)
    x = rng.uniform(-1, 1, (D, 1, n)) * (1 - s)[None, :, None] ** 2
    return x, np.gradient(x, s * 0.49, axis=1), np.linspace(0.0, 0.49, T)


def _demos(**changes) -> Demos:
    """Valid Demos from `_arrays` as lists, with fields replaced by `changes`."""
    x, xd, t = _arrays()
    fields = dict(x=tuple(x), x_dot=tuple(xd), t=(t,) * 3, target=np.zeros(2), source=SRC,
                  names=("shoulder", "elbow"))
    return Demos(**{**fields, **changes})


def _with(field, d, fn):
    """The tuple `field` of a valid Demos, with demo d replaced by fn(copy of it)."""
    arrs = [a.copy() for a in getattr(_demos(), field)]
    arrs[d] = fn(arrs[d])
    return {field: tuple(arrs)}


def _set(a, idx, value):
    a[idx] = value
    return a


# --- from_arrays ------------------------------------------------------------------------------

def test_from_arrays_layouts_agree():
    x, xd, t = _arrays()
    a = from_arrays(x, xd, t, target=np.zeros(2))
    b = from_arrays(list(x), list(xd), [t] * 3, target=np.zeros(2))
    assert a.n == b.n == 2 and a.n_demos == b.n_demos == 3 and a.n_samples == 150
    for xa, xb in zip(a.x, b.x):
        np.testing.assert_array_equal(xa, xb)
    one = from_arrays(x[0], xd[0], t)
    assert one.n_demos == 1 and one.names == ("x0", "x1")


def test_from_arrays_defaults_are_noted():
    x, _, _ = _arrays()
    d = from_arrays(x)
    notes = " ".join(d.notes)
    assert "0.01 s" in notes and "np.gradient" in notes and "mean final sample of 3 demo" in notes
    np.testing.assert_allclose(d.t[0][1] - d.t[0][0], 0.01)
    np.testing.assert_allclose(d.x_dot[0], np.gradient(x[0], d.t[0], axis=0))
    np.testing.assert_allclose(d.target, x[:, -1].mean(axis=0))


def test_arrays_are_read_only():
    d = from_arrays(*_arrays())
    with pytest.raises(ValueError):
        d.x[0][0, 0] = 1.0


# --- validate: every bad input ----------------------------------------------------------------

BAD = {
    "nan in x": (_with("x", 1, lambda a: _set(a, (7, 0), np.nan)),
                 ["demo 1", "'x'", "1 non-finite", "sample 7"]),
    "inf in x_dot": (_with("x_dot", 2, lambda a: _set(a, (slice(3, 5), 1), np.inf)),
                     ["demo 2", "'x_dot'", "2 non-finite", "sample 3"]),
    "nan in t": (_with("t", 0, lambda a: _set(a, 4, np.nan)), ["demo 0", "'t'", "sample 4"]),
    "x_dot shape": (_with("x_dot", 1, lambda a: a[:-1]), ["demo 1", "'x_dot'", "shape"]),
    "t shape": (_with("t", 2, lambda a: a[:-3]), ["demo 2", "'t'", "shape"]),
    "n differs across demos": (
        {**_with("x", 1, lambda a: np.hstack([a, a[:, :1]])),
         **_with("x_dot", 1, lambda a: np.hstack([a, a[:, :1]]))}, ["demo 1", "'x'", "(T, 2)"]),
    "one sample": ({**_with("x", 2, lambda a: a[-1:]), **_with("x_dot", 2, lambda a: a[-1:]),
                    **_with("t", 2, lambda a: a[-1:])}, ["demo 2", "'x'", "at least 2"]),
    "t not increasing": (_with("t", 1, lambda a: _set(a, 10, a[9])),
                         ["demo 1", "'t'", "strictly increasing", "sample 10"]),
    "ends far from target": (_with("x", 2, lambda a: _set(a, -1, [0.5, 0.0])),
                             ["demo 2", "'x'", "0.5 from the target", "tolerance"]),
    "target shape": ({"target": np.zeros(3)}, ["'target'", "(3,)"]),
    "target nan": ({"target": np.array([0.0, np.nan])}, ["'target'", "non-finite"]),
    "x_dot missing a demo": ({"x_dot": _demos().x_dot[:2]}, ["demo 2", "'x_dot'"]),
    "zero demos": ({"x": (), "x_dot": (), "t": ()}, ["zero demos", "'x'"]),
    "names length": ({"names": ("a",)}, ["'names'"]),
}


@pytest.mark.parametrize("case", BAD, ids=list(BAD))
def test_validate_rejects(case):
    changes, words = BAD[case]
    with pytest.raises(DataError) as err:
        validate(_demos(**changes))
    msg = str(err.value)
    for word in [SRC, *words]:
        assert word in msg, f"{word!r} not in {msg!r}"


def test_a_constant_coordinate_is_kept_at_its_value_and_scaled_safely():
    """A coordinate no demo moves is no error: a note names it, the scaling gives it a finite scale (x = 0,
    ẋ = 0 there) and the learned model holds it (certified)."""
    from lpvds import LPVDS
    from lpvds.preprocessing import training_set
    x, xd, t = _arrays()
    xs = [np.column_stack([a[:, 0], np.full(len(a), 0.3), a[:, 1]]) for a in x]
    vs = [np.column_stack([v[:, 0], np.zeros(len(v)), v[:, 1]]) for v in xd]
    demos = from_arrays(xs, vs, t, target=np.array([0.0, 0.3, 0.0]), names=["shoulder", "elbow", "wrist"])
    validate(demos)
    assert any("'elbow' (0.3) never moves" in n for n in demos.notes)
    ts = training_set(demos)
    assert np.all(np.isfinite(ts.scaling.scale)) and ts.scaling.scale[1] > 0
    assert np.all(ts.x[:, 1] == 0) and np.all(ts.x_dot[:, 1] == 0)
    est = LPVDS("per-joint", n_components=1).fit_demos(demos)
    assert est.certificate_.certified and est.still_subsystems_ == (1,)
    assert abs(est.predict(np.array([[0.5, 0.3, -0.5]]))[0, 1]) < 1e-9   # it stays where it is


def test_validate_accepts_valid_and_respects_end_tolerance():
    validate(_demos())
    far = _demos(**_with("x", 0, lambda a: _set(a, -1, [0.2, 0.0])))
    with pytest.raises(DataError):
        validate(far)
    validate(far, end_tolerance=0.5)


def test_from_arrays_bad_t_is_a_data_error_not_a_gradient_crash():
    x, _, t = _arrays()
    with pytest.raises(DataError, match="demo 0: field 't'"):
        from_arrays(x, None, t[::-1], source=SRC)
    with pytest.raises(DataError, match="demo 0: field 't'"):
        from_arrays(x, None, t[:-1], source=SRC)


# --- npz ----------------------------------------------------------------------------------------

def test_npz_q_format(tmp_path):
    x, xd, t = _arrays(D=2, n=7)
    path = tmp_path / "task.npz"
    np.savez(path, q=x, dq=xd, t=t, q_target=np.zeros(7))
    d = load_demos(path)
    assert d.names == tuple(f"panda_joint{i}" for i in range(1, 8)) and d.source == str(path)
    np.testing.assert_array_equal(d.x_dot[1], xd[1])
    assert d.notes == ()


def test_npz_x_format_without_velocities(tmp_path):
    x, _, t = _arrays()
    path = tmp_path / "plain.npz"
    np.savez(path, x=x, t=t, target=np.zeros(2))
    d = load_npz(path)
    assert any("np.gradient" in s for s in d.notes)
    np.testing.assert_allclose(d.x_dot[2], np.gradient(x[2], t, axis=0))


@pytest.mark.parametrize("kind", ["text", "npy", "truncated", "object", "no q"])
def test_junk_npz_is_a_data_error(tmp_path, kind):
    path = tmp_path / "junk.npz"
    x, xd, t = _arrays()
    if kind == "text":
        path.write_text("not data\n")
    elif kind == "npy":
        with open(path, "wb") as f:
            np.save(f, x)
    elif kind == "truncated":
        np.savez(tmp_path / "good.npz", q=x, dq=xd, t=t)
        path.write_bytes((tmp_path / "good.npz").read_bytes()[:300])
    elif kind == "object":
        obj = np.empty(2, dtype=object)
        obj[:] = [x[0], "a"]
        np.savez(path, q=obj)
    else:
        np.savez(path, y=x)
    with pytest.raises(DataError, match=str(path)):
        load_demos(path)


def test_missing_file_and_unknown_suffix(tmp_path):
    with pytest.raises(DataError, match="nope.npz"):
        load_demos(tmp_path / "nope.npz")
    with pytest.raises(DataError, match="nope.csv"):
        load_franka_csv(tmp_path / "nope.csv")
    odd = tmp_path / "demos.txt"
    odd.write_text("1,2\n")
    with pytest.raises(DataError, match="demos.txt.*unknown"):
        load_demos(odd)


@pytest.mark.skipif(not PANDA.exists(), reason="shared Panda data not present")
def test_shared_panda_file():
    d = load_demos(PANDA)
    assert (d.n, d.n_demos, d.n_samples) == (7, 9, 9000) and d.names[0] == "panda_joint1"
    np.testing.assert_array_equal(d.x[4][-1], d.target)


# --- LASA .mat --------------------------------------------------------------------------------

def _write_lasa(path, offset=(0.0, 0.0)):
    x, xd, t = _arrays(D=2, T=50)
    cells = np.empty((1, 2), dtype=object)
    for k in range(2):
        pos = (x[k] + np.asarray(offset)).T
        cells[0, k] = {"pos": pos, "vel": xd[k].T, "acc": np.gradient(xd[k], t, axis=0).T,
                       "t": t[None, :], "dt": t[1] - t[0]}
    scipy.io.savemat(path, {"dt": t[1] - t[0], "demos": cells})
    return x, xd, t


def test_lasa_mat(tmp_path):
    path = tmp_path / "Angle.mat"
    x, xd, t = _write_lasa(path)
    d = load_demos(path)
    assert (d.n, d.n_demos, d.n_samples) == (2, 2, 100) and d.notes == ()
    np.testing.assert_array_equal(d.target, [0.0, 0.0])
    np.testing.assert_allclose(d.x[1], x[1])
    np.testing.assert_allclose(d.x_dot[0], xd[0])
    np.testing.assert_allclose(d.t[0], t)


def test_lasa_mat_off_origin_uses_mean_final_point(tmp_path):
    path = tmp_path / "Shifted.mat"
    _write_lasa(path, offset=(3.0, -2.0))
    d = load_lasa_mat(path)
    np.testing.assert_allclose(d.target, [3.0, -2.0])
    assert any("not at the origin" in s for s in d.notes)


def test_junk_mat(tmp_path):
    path = tmp_path / "junk.mat"
    path.write_text("not a mat file")
    with pytest.raises(DataError, match="junk.mat"):
        load_demos(path)
    scipy.io.savemat(path, {"something": np.ones(3)})
    with pytest.raises(DataError, match="junk.mat"):
        load_demos(path)


# --- libfranka CSV ----------------------------------------------------------------------------

OMEGA, AMP = 2 * np.pi * 0.5, 0.4  # [rad/s], [rad]


def _write_csv(path, t, scale=1.0, time_name="time", extra=True):
    """Joints q_i = AMP sin(OMEGA t + i) on times t [s], written with the time in 1/scale s."""
    q = AMP * np.sin(OMEGA * t[:, None] + np.arange(7))
    cols, header = [q], [f"q_{i}_" for i in range(7)]
    if time_name:
        cols, header = [t[:, None] * scale] + cols, [time_name] + header
    if extra:
        cols, header = cols + [np.ones((len(t), 1))], header + ["tau_J_0_"]
    np.savetxt(path, np.hstack(cols), delimiter=",", header=",".join(header), comments="",
               fmt="%.17g")


def test_csv_velocity_matches_analytic_sine(tmp_path):
    rng = np.random.default_rng(1)
    t = np.cumsum(1e-3 * (1 + rng.uniform(-0.1, 0.1, 2000)))  # 1 kHz, ±10 % jitter
    _write_csv(tmp_path / "rec.csv", t)
    d = load_demos(tmp_path / "rec.csv", end_tolerance=1.0, repair=False)  # the raw loader: a sine never stops
    tg = d.t[0]
    assert d.names == tuple(f"q_{i}_" for i in range(7))
    np.testing.assert_allclose(np.diff(tg), np.diff(tg)[0])  # uniform grid
    exact = AMP * OMEGA * np.cos(OMEGA * (tg[:, None] + t[0]) + np.arange(7))
    err = np.abs(d.x_dot[0] - exact).max()
    assert err < 1e-3 * AMP * OMEGA, err
    notes = " ".join(d.notes)
    assert "savgol_filter" in notes and "np.interp" in notes
    assert "mean final sample of 1 demo" in notes


@pytest.mark.parametrize("scale, unit", [(1e3, "ms"), (1e9, "ns")])
def test_csv_time_units_detected(tmp_path, scale, unit):
    t = 1.7e3 + np.arange(1000) * 1e-3
    _write_csv(tmp_path / "rec.csv", t, scale=scale, time_name="timestamp")
    d = load_franka_csv(tmp_path / "rec.csv", end_tolerance=1.0)
    assert any(f"as {unit}" in s for s in d.notes)
    np.testing.assert_allclose(d.t[0][-1], 0.999, atol=1e-6)


def test_csv_directory_and_1khz_default(tmp_path):
    for name, n in [("b.csv", 900), ("a.csv", 1200)]:
        _write_csv(tmp_path / name, np.arange(n) * 1e-3, time_name=None, extra=False)
    d = load_demos(tmp_path, end_tolerance=1.0, repair=False)
    assert d.n_demos == 2 and [len(x) for x in d.x] == [1200, 900]  # sorted by name
    assert any("1000 Hz assumed" in s for s in d.notes)
    np.testing.assert_allclose(d.target, (d.x[0][-1] + d.x[1][-1]) / 2)


def test_csv_without_joint_columns(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("a,b\n1,2\n3,4\n")
    with pytest.raises(DataError, match="bad.csv.*q_<i>_"):
        load_demos(path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"empty: no \*\.csv"):
        load_demos(tmp_path / "empty")


def test_csv_too_short_for_a_velocity_dropped_by_name(tmp_path):
    t = np.arange(1500) * 1e-3
    _write_csv(tmp_path / "a.csv", t)
    _write_csv(tmp_path / "b.csv", t[:1])          # an aborted recording: one sample
    d = load_demos(tmp_path, end_tolerance=1.0)
    notes = "\n".join(d.notes)
    assert d.n_demos == 1 and "demo 1 (b.csv): 1 sample(s): too few to estimate a velocity: dropped" in notes
    assert "kept 1 of 2 demos" in notes
    with pytest.raises(DataError, match="b.csv.*too few"):   # the raw loader refuses it instead
        load_demos(tmp_path, end_tolerance=1.0, repair=False)
    (tmp_path / "a.csv").unlink()
    with pytest.raises(DataError, match="no recording long enough") as e:
        load_demos(tmp_path)
    assert any("b.csv" in n for n in e.value.notes)    # the notes travel with the error
