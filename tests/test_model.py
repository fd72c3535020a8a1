"""Tests of lpvds.model: evaluation (f, V, ∇V), the file round trip, every unreadable file, atomic
saving, and loading without the solver stack."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lpvds.errors import ModelFileError
from lpvds.model import Model


@pytest.fixture(scope="module")
def model(learned):
    return learned.model_


@pytest.fixture(scope="module")
def states(small_demos):
    """Random states around the data (data units), the target excluded."""
    q = np.concatenate(small_demos.x)
    lo, hi = q.min(axis=0), q.max(axis=0)
    rng = np.random.default_rng(7)
    return lo - 0.2 * (hi - lo) + 1.4 * (hi - lo) * rng.random((200, len(lo)))


@pytest.fixture()
def saved(model, tmp_path):
    return model.save(tmp_path / "model.npz")


def _arrays(path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


# -- evaluation ---------------------------------------------------------------------------------


def test_shapes(model, states):
    n = model.n
    assert model.f(states).shape == (len(states), n) and model.f(states[0]).shape == (n,)
    assert model.V(states).shape == (len(states),) and np.ndim(model.V(states[0])) == 0
    assert model.dV(states).shape == (len(states), n) and model.dV(states[0]).shape == (n,)
    np.testing.assert_array_equal(model.predict(states), model.f(states))
    np.testing.assert_allclose(model.f(states[3]), model.f(states)[3], rtol=1e-12)


def _random_model(layout, rng) -> Model:
    """Random subsystems (K from 1 to 4, full covariances) on ``layout``: no solver involved."""
    from lpvds.mixture import Mixture
    from lpvds.model import SubsystemModel
    from lpvds.preprocessing import Scaling
    parts = []
    for s in layout.subsystems:
        K = int(rng.integers(1, 5))
        U = np.tril(rng.normal(size=(K, s.n, s.n))) + 2 * np.eye(s.n)
        mix = Mixture(rng.dirichlet(np.ones(K)), rng.normal(size=(K, s.n)), U)
        parts.append(SubsystemModel(mix, rng.normal(size=(K, s.n, s.n)), rng.normal(size=(K, s.n, s.p)),
                                    np.eye(s.n), np.zeros((s.n + s.p,) * 2)))
    scaling = Scaling(rng.normal(size=layout.n), rng.uniform(0.5, 2.0, layout.n))
    return Model(scaling, layout, parts, np.ones(len(parts)), 0.05)


@pytest.mark.parametrize("spec", ["per-joint", "monolithic", "groups=[[0,3],[1],[2,4,5]];reads=[[1],[],[0,1,3]]",
                                  "groups=[[5,0,2],[4,1,3]]"])
def test_padded_field_equals_subsystem_by_subsystem(spec):
    """The padded all-subsystems-at-once path (few states) agrees with the per-subsystem path."""
    from lpvds.field import PaddedField
    from lpvds.layout import parse_layout
    rng = np.random.default_rng(3)
    model = _random_model(parse_layout(spec, 6), rng)
    x = rng.normal(size=(300, 6))
    np.testing.assert_allclose(PaddedField(model.layout, model.parts)(x), model.f_scaled(x), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(model.f(model.scaling.from_scaled(x[:1]))[0], model.f(model.scaling.from_scaled(x))[0],
                               rtol=1e-12, atol=1e-12)


def test_target_is_an_equilibrium(model):
    assert np.all(model.f(model.target) == 0)
    assert model.V(model.target) == 0
    assert np.all(model.dV(model.target) == 0)


def test_v_positive_away_from_target(model, states):
    assert (model.V(states) > 0).all()
    rng = np.random.default_rng(8)
    tiny = model.target + 1e-6 * rng.standard_normal((50, model.n))
    assert (model.V(tiny) > 0).all()


def test_v_is_the_weighted_sum(model, states):
    x = model.scaling.to_scaled(states)
    expected = sum(m * np.einsum("mi,ij,mj->m", x[:, s.owns], p.P, x[:, s.owns])
                   for s, p, m in zip(model.layout.subsystems, model.parts, model.mu))
    np.testing.assert_allclose(model.V(states), expected, rtol=1e-12)


def test_dv_matches_central_differences(model, states):
    q = states[:20]
    h = 1e-6 * model.scaling.scale
    fd = np.stack([(model.V(q + h[j] * e) - model.V(q - h[j] * e)) / (2 * h[j])
                   for j, e in enumerate(np.eye(model.n))], axis=1)
    np.testing.assert_allclose(model.dV(q), fd, rtol=1e-6, atol=1e-8 * np.abs(fd).max())


def test_f_matches_features(model, states):
    """f assembled per subsystem equals Σ_k γ_k (A_k x_i + B_k w_i), scaled back."""
    x = model.scaling.to_scaled(states)
    f = np.zeros_like(x)
    for s, p in zip(model.layout.subsystems, model.parts):
        g = p.mixture.gamma(x[:, s.owns])
        for k in range(len(p.A)):
            f[:, s.owns] += g[:, [k]] * (x[:, s.owns] @ p.A[k].T + x[:, s.reads] @ p.B[k].T)
    np.testing.assert_allclose(model.f(states), f * model.scaling.scale, rtol=1e-10, atol=1e-14)


# -- file ---------------------------------------------------------------------------------------


def test_round_trip(model, saved, states):
    back = Model.load(saved)
    for fn in ("f", "V", "dV"):
        np.testing.assert_array_equal(getattr(back, fn)(states), getattr(model, fn)(states))
    assert back.layout == model.layout and back.xi == model.xi and back.names == model.names
    np.testing.assert_array_equal(back.mu, model.mu)
    assert back.certified == model.certified
    assert back.certificate["margin"] == model.certificate["margin"]
    assert back.provenance["method"] == model.provenance["method"]
    for a, b in zip(back.parts, model.parts):
        for k in ("A", "B", "P", "D"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))


def test_save_leaves_no_temporary_files(model, tmp_path):
    folder = tmp_path / "sub" / "dir"  # created on demand
    path = model.save(folder / "m.npz")
    model.save(path)  # overwrite
    assert sorted(os.listdir(folder)) == ["m.npz"]


def test_failed_save_keeps_the_old_file(model, saved, monkeypatch, states):
    before = saved.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError, match="disk full"):
        model.save(saved)
    monkeypatch.undo()
    assert saved.read_bytes() == before
    assert os.listdir(saved.parent) == [saved.name]
    np.testing.assert_array_equal(Model.load(saved).f(states), model.f(states))


def test_missing_file(tmp_path):
    with pytest.raises(ModelFileError, match="no such"):
        Model.load(tmp_path / "absent.npz")
    with pytest.raises(ModelFileError):
        Model.load(tmp_path)  # a folder


@pytest.mark.parametrize("content", [b"", b"not a model at all", b"\x93NUMPY garbage", b"PK\x03\x04junk"],
                         ids=["empty", "text", "npy-magic", "zip-magic"])
def test_junk_file(tmp_path, content):
    path = tmp_path / "junk.npz"
    path.write_bytes(content)
    with pytest.raises(ModelFileError):
        Model.load(path)


def test_npy_file(tmp_path):
    path = tmp_path / "array.npz"
    with open(path, "wb") as fh:
        np.save(fh, np.arange(3.0))
    with pytest.raises(ModelFileError):
        Model.load(path)


def test_truncated_file(saved):
    data = saved.read_bytes()
    saved.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError):
        Model.load(saved)


def _resave(saved, arrays, meta=None):
    if meta is not None:
        arrays = dict(arrays, meta=np.array(json.dumps(meta)))
    np.savez(saved, **arrays)
    assert Path(saved).is_file()
    return saved


def test_unknown_version(saved):
    a = _arrays(saved)
    meta = json.loads(str(a["meta"]))
    assert meta["version"] == 1
    with pytest.raises(ModelFileError, match="version 99"):
        Model.load(_resave(saved, a, dict(meta, version=99)))


def test_wrong_format(saved):
    a = _arrays(saved)
    meta = json.loads(str(a["meta"]))
    with pytest.raises(ModelFileError, match="format"):
        Model.load(_resave(saved, a, dict(meta, format="something-else")))


@pytest.mark.parametrize("change", ["drop-meta", "drop-A", "short-A", "meta-not-json", "owns-out-of-range"])
def test_inconsistent_file(saved, change):
    a = _arrays(saved)
    if change == "drop-meta":
        del a["meta"]
    elif change == "drop-A":
        del a["s0.A"]
    elif change == "short-A":
        a["s0.A"] = a["s0.A"][:1]
    elif change == "meta-not-json":
        a["meta"] = np.array("{")
    else:
        a["s1.owns"] = np.array([17])
    with pytest.raises(ModelFileError):
        Model.load(_resave(saved, a))


def test_meta_not_an_object(saved):
    a = _arrays(saved)
    a["meta"] = np.array("[1]")
    with pytest.raises(ModelFileError):
        Model.load(_resave(saved, a))


@pytest.mark.parametrize("field", ["mu", "scale"])
def test_short_global_array(saved, field):
    a = _arrays(saved)
    a[field] = a[field][:1]
    with pytest.raises(ModelFileError):
        Model.load(_resave(saved, a))


BLOCKER = r"""
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('cvxpy', 'sklearn', 'clarabel'):
            raise ImportError('blocked: ' + name)
        return None
sys.meta_path.insert(0, Block())
try:
    import cvxpy
    raise SystemExit('the blocker does not block')
except ImportError:
    pass
import json
from lpvds.model import Model
m = Model.load(sys.argv[1])
q = m.target + 0.1
print(json.dumps({"f": m.f(q).tolist(), "V": float(m.V(q))}))
assert 'cvxpy' not in sys.modules and 'sklearn' not in sys.modules
"""


def test_load_without_cvxpy_or_sklearn(model, saved):
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root))
    out = subprocess.run([sys.executable, "-c", BLOCKER, str(saved)], capture_output=True, text=True,
                         env=env, cwd=root, timeout=60)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    q = model.target + 0.1
    np.testing.assert_array_equal(got["f"], model.f(q))
    assert got["V"] == float(model.V(q))
