"""The "principal" layout: subsystems of the demos' principal directions, a basis in the model's
scaling, and everything that reads a model (file, wire, check) holding it to orthonormal."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from lpvds.certificate import check
from lpvds.data import from_arrays
from lpvds.errors import LayoutError, ModelFileError, WireError
from lpvds.layout import per_arm
from lpvds.model import Model
from lpvds.negotiation import negotiate
from lpvds.preprocessing import Scaling, basis_problem, training_set
from lpvds.principal import leading_modes, principal_directions, principal_layout, requested_modes


def synergy_demos(n: int = 8, rank: int = 3, seed: int = 0, starts: int = 5, leak: float = 1e-4):
    """Demos of n joints driven by a stable rank-D system z' = A z through q = W z (W orthonormal
    columns), plus a `leak` of a second, fast-decaying system in the other directions: a motion of
    few synergies, as a whole body's reach is."""
    rng = np.random.default_rng(seed)
    W, _ = np.linalg.qr(rng.standard_normal((n, n)))
    Q = rng.standard_normal((rank, rank))
    A = -np.eye(rank) + 0.4 * (Q - Q.T)
    t = np.linspace(0.0, 6.0, 301)
    xs, vs = [], []
    for _ in range(starts):
        z0 = rng.uniform(-1, 1, rank)
        e0 = leak * rng.uniform(-1, 1, n - rank)
        z = solve_ivp(lambda _, y: A @ y, (0, t[-1]), z0, t_eval=t, rtol=1e-10, atol=1e-12).y.T
        e = np.exp(-3.0 * t)[:, None] * e0
        xs.append(z @ W[:, :rank].T + e @ W[:, rank:].T)
        vs.append((z @ A.T) @ W[:, :rank].T - 3.0 * e @ W[:, rank:].T)
    return from_arrays(np.array(xs), np.array(vs), t=t, target=np.zeros(n)), W


def test_scaling_with_a_basis_maps_states_velocities_and_gradients_back():
    rng = np.random.default_rng(1)
    n = 5
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    sc = Scaling(rng.standard_normal(n), rng.uniform(0.1, 2.0, n), U)
    q, v = rng.standard_normal((4, n)), rng.standard_normal((4, n))
    assert np.abs(sc.from_scaled(sc.to_scaled(q)) - q).max() < 1e-12
    assert np.abs(sc.velocity_from_scaled(sc.velocity_to_scaled(v)) - v).max() < 1e-12
    # the chain rule: d/dε V(x(q + ε v)) = ∇_q V · v, for V(x) = |x|²
    P = np.diag(rng.uniform(0.5, 2.0, n))
    Vq = lambda q: np.einsum("mi,ij,mj->m", sc.to_scaled(q), P, sc.to_scaled(q))
    grad = sc.gradient_from_scaled(2 * sc.to_scaled(q) @ P)
    h = 1e-6
    numeric = (Vq(q + h * v) - Vq(q - h * v)) / (2 * h)
    assert np.abs(numeric - np.einsum("mi,mi->m", grad, v)).max() < 1e-6 * np.abs(numeric).max()
    # the data-unit box holds every corner of the scaled box
    lo, hi = -rng.uniform(0.5, 1, n), rng.uniform(0.5, 1, n)
    qlo, qhi = sc.box_from_scaled(lo, hi)
    corners = np.array([[(hi if b else lo)[j] for j, b in enumerate(bits)]
                        for bits in np.ndindex(*(2,) * n)])
    qc = sc.from_scaled(corners)
    assert (qc >= qlo - 1e-12).all() and (qc <= qhi + 1e-12).all()
    assert np.abs(qc.min(0) - qlo).max() < 1e-12 and np.abs(qc.max(0) - qhi).max() < 1e-12


def test_basis_problem_names_what_is_wrong():
    U, _ = np.linalg.qr(np.random.default_rng(2).standard_normal((3, 3)))
    assert basis_problem(U, 3) is None
    assert "shape" in basis_problem(U, 4)
    assert "orthonormal" in basis_problem(U * 1.001, 3)
    bad = U.copy()
    bad[0, 0] = np.nan
    assert "non-finite" in basis_problem(bad, 3)


def test_principal_directions_are_orthonormal_and_find_the_synergies():
    demos, W = synergy_demos()
    U, share = principal_directions(demos)
    assert np.abs(U.T @ U - np.eye(8)).max() < 1e-12
    assert abs(share.sum() - 1.0) < 1e-12 and (share >= 0).all()
    # the leading 3 directions span the synergies' subspace: its projector is W's
    P_u, P_w = U[:, :3] @ U[:, :3].T, W[:, :3] @ W[:, :3].T
    assert np.abs(P_u - P_w).max() < 5e-4    # the leak of 1e-4 tilts it by about that
    assert share[3:].sum() < 1e-4
    assert leading_modes(share, tol=1e-4) == 3
    assert leading_modes(share, tol=0.0) == 8
    assert leading_modes(np.r_[1.0, np.zeros(4)], tol=0.0) == 1


def test_principal_layout_owns_every_mode_once_and_reads_nothing():
    demos, _ = synergy_demos(n=20, rank=3)
    pl = principal_layout(demos, tol=1e-4)
    subs = pl.layout.subsystems
    assert [s.n for s in subs] == [3, 7, 7, 3]
    assert sorted(c for s in subs for c in s.owns) == list(range(20))
    assert all(not s.reads for s in subs)
    assert principal_layout(demos, modes=5).layout.subsystems[0].n == 5
    with pytest.raises(LayoutError, match="1 to 20"):
        principal_layout(demos, modes=21)
    assert requested_modes("principal") is None and requested_modes("principal=12") == 12
    with pytest.raises(LayoutError, match="integer"):
        requested_modes("principal=x")


def test_a_layout_without_reads_negotiates_in_one_certified_round():
    """Nothing couples the subsystems: one round under D_i = −eps I (Theorem 1 holds with them)."""
    layout = per_arm(14)
    seen = []

    def solve(requests):
        from lpvds.subsystem import SubsystemSolution
        assert all(r.certify for r in requests)
        out = []
        for r in requests:
            seen.append(r)
            n = layout.subsystems[r.subsystem].n
            assert np.abs(r.cap + 1e-3 * np.eye(n)).max() == 0
            out.append(SubsystemSolution(-np.eye(n)[None], np.zeros((1, n, 0)), np.eye(n), r.cap, 1.0, -1.0))
        return out

    result = negotiate(layout, solve)
    assert len(result.rounds) == 1 and result.rounds[0].certified_fit is not None and len(seen) == 2
    assert result.rounds[0].margin > 0


@pytest.fixture(scope="module")
def principal_fit():
    from lpvds.learner import LPVDS
    demos, _ = synergy_demos()
    est = LPVDS("principal", n_components=2, check_samples=5000).fit_demos(demos)
    return demos, est


def test_learn_principal_certifies_in_data_units(principal_fit):
    """Certified, with V̇ < 0 checked on the joint-space field q̇ = f(q) itself (not the scaled one),
    and a fit of the synergies close to the floor of an unconstrained fit."""
    demos, est = principal_fit
    model = est.model_
    assert est.certificate_.certified and est.principal_ is not None
    assert model.layout.subsystems[0].n == 3 and len(est.rounds_) == 1
    assert basis_problem(model.scaling.basis, 8) is None
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, (20000, 8))
    vdot = np.einsum("mi,mi->m", model.dV(q), model.f(q))
    assert (vdot < 0).all()
    # the field in data units is the scaled one turned back: U (s ⊙ f(x))
    x = model.scaling.to_scaled(q[:10])
    assert np.abs(model.f(q[:10]) - (model.f_scaled(x) * model.scaling.scale) @ model.scaling.basis.T).max() < 1e-12
    assert est.fit_rel_error_lpv_ < 0.05


def test_a_principal_model_file_and_message_keep_the_basis_and_refuse_a_bent_one(principal_fit, tmp_path):
    from lpvds.wire import decode_model, encode_model
    demos, est = principal_fit
    path = est.model_.save(tmp_path / "m.npz")
    back = Model.load(path)
    q = np.concatenate(demos.x)[::7]
    assert np.abs(back.f(q) - est.model_.f(q)).max() == 0 and np.abs(back.V(q) - est.model_.V(q)).max() == 0
    assert check(back, q, n_samples=2000).certified
    box = np.array(back.provenance["box"])
    _, _, wired, _, _, _ = decode_model(encode_model("m", 1, back, box=box, starts=q[:2]))
    assert np.abs(wired.f(q) - back.f(q)).max() == 0
    # a basis 1 % off orthonormal: the file, the message and the check each refuse it
    arrays = dict(np.load(path))
    arrays["basis"] = arrays["basis"] * 1.01
    bent = tmp_path / "bent.npz"
    np.savez(bent, **arrays)
    with pytest.raises(ModelFileError, match="basis is not orthonormal"):
        Model.load(bent)
    from dataclasses import replace
    bad = Model(replace(back.scaling, basis=back.scaling.basis * 1.01), back.layout, back.parts, back.mu, back.xi)
    assert not check(bad, q, n_samples=100).certified
    with pytest.raises(WireError, match="basis is not orthonormal"):
        decode_model(encode_model("m", 1, bad, box=box, starts=q[:2]))


def test_a_direction_the_demos_never_leave_gets_a_floor_not_a_division_by_zero():
    demos, _ = synergy_demos(leak=0.0)
    U, _ = principal_directions(demos)
    ts = training_set(demos, basis=U)
    assert np.isfinite(ts.x).all() and (ts.scaling.scale > 0).all()


def lpvds(*args):
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *map(str, args)], capture_output=True, text=True)


def test_cli_learn_principal_and_its_errors(tmp_path):
    demos, _ = synergy_demos()
    data = tmp_path / "syn.npz"
    np.savez(data, x=np.array(demos.x), x_dot=np.array(demos.x_dot), t=demos.t[0], q_target=demos.target)
    r = lpvds("learn", data, "--layout", "principal", "--components", "2", "--out", tmp_path / "m.npz", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["certified"] is True and out["layout"] == "principal" and out["rounds"] == 1
    assert [len(s["owns"]) for s in out["subsystems"]] == [3, 5]
    assert "principal layout: the demos' 8 principal directions" in r.stderr and "owns modes" in r.stderr
    r = lpvds("check", tmp_path / "m.npz", data, "--exact")
    assert r.returncode == 0, r.stdout + r.stderr
    for bad, said in ((["--layout", "principal=x"], "integer"), (["--layout", "principal=9"], "1 to 8"),
                      (["--layout", "principal", "--save-layout", tmp_path / "l.json"], "own modes")):
        r = lpvds("learn", data, *bad, "--out", tmp_path / "bad.npz")
        assert r.returncode == 2 and said in r.stderr and not (tmp_path / "bad.npz").exists(), r.stderr

