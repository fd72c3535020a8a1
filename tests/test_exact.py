"""The certificate in exact rational arithmetic (lpvds.exact): a learned model proves; a model
1e-12 outside one LMI fails (while the float check, with its tolerance, may pass); 1e-12 inside
proves; the JSON key ``exact`` through the real CLI; old model files give ``exact`` null."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from flint import fmpq, fmpq_mat

from lpvds.certificate import check
from lpvds.composition import composition_matrix
from lpvds.examples import OPENBOX
from lpvds.exact import LDL_MAX, positive_definite, positive_semidefinite, prove, to_fmpq
from lpvds.model import Model
from lpvds.speed import SpeedFactor
from lpvds.subsystem import lmi_stack


def lpvds(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    """`lpvds learn` on the built-in example (per-joint: 7 subsystems, in this process: --workers 0): (path, JSON)."""
    path = tmp_path_factory.mktemp("exact") / "model.npz"
    r = lpvds("learn", OPENBOX, "--out", path, "--layout", "per-joint", "--workers", "0", "--json")
    assert r.returncode == 0, r.stderr
    return path, json.loads(r.stdout)


# -- definiteness, exactly ----------------------------------------------------------------------
def _sym_int(rng, n, scale=8):
    a = rng.integers(-scale, scale + 1, (n, n))
    return a + a.T


@pytest.mark.parametrize("n", [1, 3, 7, LDL_MAX + 4, 40])
def test_definiteness_agrees_with_eigenvalues_away_from_zero(n):
    rng = np.random.default_rng(n)
    verdicts = set()
    for trial in range(8):
        S = _sym_int(rng, n).astype(float)
        lam0 = np.linalg.eigvalsh(S)
        c = lam0[0] - 1 if trial == 0 else rng.uniform(lam0[0] - 1, lam0[-1] + 1)
        M = S - np.round(c * 4) / 4 * np.eye(n)            # quarters: the same matrix as floats and rationals
        lam = np.linalg.eigvalsh(M)
        if np.abs(lam).min() < 1e-6:
            continue
        holds, how, bad = positive_definite(to_fmpq(M), M)
        assert holds == (lam.min() > 0) and (bad is None) == holds
        if n > LDL_MAX and holds:
            assert how == "congruence"
        assert positive_definite(to_fmpq(M))[0] == holds        # the exact LDLᵀ alone agrees
        verdicts.add(holds)
    assert True in verdicts


def test_definiteness_at_zero_has_no_tolerance():
    v = to_fmpq(np.array([1.0, -2.0, 3.0, 0.5]))
    rank_one = v * v.transpose()                                  # ⪰ 0, singular
    assert not positive_definite(rank_one)[0]
    assert positive_semidefinite(rank_one) is None
    tiny = fmpq(1, 2 ** 200)
    eye = fmpq_mat(4, 4, [int(i == j) for i in range(4) for j in range(4)])
    assert positive_definite(rank_one + eye * tiny)[0]           # 2^-200 above singular: definite
    assert positive_semidefinite(rank_one - eye * tiny) is not None
    assert positive_semidefinite(fmpq_mat(2, 2, [0, 1, 1, 5])) == 0      # zero pivot, nonzero row
    assert positive_semidefinite(fmpq_mat(2, 2, [0, 0, 0, 5])) is None
    assert positive_semidefinite(fmpq_mat(2, 2, [1, 0, 0, -tiny])) == 1


def test_floats_convert_exactly():
    x = np.array([0.1, -1e-300, 2.0 ** 60 + 2.0 ** 8, 5e-324])
    q = to_fmpq(x)
    for i, v in enumerate(x):
        num, den = v.as_integer_ratio()
        assert q[i, 0] == fmpq(num, den)
    assert q[0, 0] != fmpq(1, 10)                                 # 0.1 is not 1/10


# -- nudged models ------------------------------------------------------------------------------
def _lmi_top(part, xi):
    w, V = np.linalg.eigh(lmi_stack(part.A, part.B, part.P, part.D, np.full(len(part.A), xi)))
    return w[:, -1], V[:, :, -1]


def nudge_lmi(model, i, k, target):
    """The model with A_k of subsystem i shifted by c I so that L_ik's largest eigenvalue is
    ``target``: λ_max grows with c (by 2 v_xᵀ P v_x per unit, ≥ 0), so c is bracketed and bisected
    (Newton on c overshoots when the top eigenvector lies almost wholly in the reads' block)."""
    part = model.parts[i]
    A0 = part.A.copy()

    def shifted(c):
        A = A0.copy()
        A[k] = A0[k] + c * np.eye(len(A0[k]))
        return A

    def top(c):
        return _lmi_top(dataclasses.replace(part, A=shifted(c)), model.xi)[0][k]

    lo, hi = -1e-6, 1e-6
    while top(lo) > target:
        lo *= 2
    while top(hi) < target:
        hi *= 2
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        lo, hi = (mid, hi) if top(mid) < target else (lo, mid)
    A = shifted(hi if target > 0 else lo)      # the bracket's end on the target's side of 0
    parts = list(model.parts)
    parts[i] = dataclasses.replace(part, A=A)
    return dataclasses.replace(model, parts=parts)


def nudge_mu_lmi(model, target):
    """The model with D_0 moved by a rank-one term along the μ-LMI's top eigenvector so that
    λ_max(Σ μ_i T_iᵀ D_i T_i) = ``target`` (per-joint: subsystem 0 sees every coordinate)."""
    T = model.layout.selection(0)
    assert T.shape[0] == model.n
    Ds = [p.D for p in model.parts]
    D0 = Ds[0].copy()
    for _ in range(6):
        C = composition_matrix(model.layout, [D0] + Ds[1:], model.mu)
        w, V = np.linalg.eigh((C + C.T) / 2)
        v = T @ V[:, -1]
        D0 = D0 + (target - w[-1]) / model.mu[0] * np.outer(v, v)
    parts = list(model.parts)
    parts[0] = dataclasses.replace(parts[0], D=D0)
    return dataclasses.replace(model, parts=parts)


def test_learned_model_proves_exactly_and_learn_records_it(learned):
    path, out = learned
    assert out["certified"] is True and out["exact"] is True and out["exact_failures"] == []
    assert out["exact_s"] >= 0
    model = Model.load(path)
    assert model.exact["proved"] is True and model.exact["method"] == "exact"
    r = prove(model)
    n_lmis = sum(len(p.A) for p in model.parts)
    assert r.proved and r.failures == () and r.matrices == n_lmis + len(model.parts) + 1


@pytest.mark.parametrize("i,k", [(0, 0), (3, 1)])
def test_lmi_nudged_1e12_outside_fails_and_inside_proves(learned, i, k):
    model = Model.load(learned[0])
    k = min(k, len(model.parts[i].A) - 1)
    out = nudge_lmi(model, i, k, 1e-12)
    lam = _lmi_top(out.parts[i], out.xi)[0]
    assert 0 < lam[k] < 2e-12 and np.delete(lam, k).max() < 0   # only L_ik moved, and by ~1e-12
    r = prove(out)
    assert not r.proved and len(r.failures) == 1
    assert r.failures[0].startswith(f"subsystem {i}, component {k}: Theorem-2 LMI")
    inside = nudge_lmi(model, i, k, -1e-12)
    assert -2e-12 < _lmi_top(inside.parts[i], inside.xi)[0][k] < 0
    assert prove(inside).proved


def test_mu_lmi_nudged_1e12_outside_fails_exactly_while_float_check_passes(learned):
    model = Model.load(learned[0])
    box = tuple(np.asarray(b) for b in model.provenance["box"])
    out = nudge_mu_lmi(model, 1e-12)
    cert = check(out, n_samples=2000, box=box)
    assert 0 < cert.composition_max < 2e-12
    assert cert.certified                       # within the float check's allowance (TOLERANCE × scale)
    r = prove(out)
    assert not r.proved and r.failures[0].startswith("composition: the μ-LMI")
    assert r.proofs["semidefinite"] == 1        # strict failed, and semidefinite failed too
    inside = nudge_mu_lmi(model, -1e-12)
    assert prove(inside).proved


def constructed_per_joint(n: int, K: int = 3, seed: int = 0) -> Model:
    """A per-joint model on n coordinates that satisfies every LMI by construction (random
    full-precision entries): A_k = −a_k, a_k ∈ [1, 2], P ∈ [1, 3], D = [[α I + εS, 0], [0, −1]]
    with α = 1/(2(n − 1)) (so Σ μ_i T_iᵀ D_i T_i ≈ −I/2), small B_k."""
    from lpvds.layout import per_joint
    from lpvds.mixture import Mixture
    from lpvds.model import SubsystemModel
    from lpvds.preprocessing import Scaling
    rng = np.random.default_rng(seed)
    p, parts = n - 1, []
    for _ in range(n):
        S = rng.standard_normal((p, p))
        D = np.zeros((n, n))
        D[:p, :p] = np.eye(p) / (2 * p) + 1e-3 * (S + S.T) / (2 * p * np.sqrt(p))
        D[p, p] = -1.0
        mx = Mixture(np.full(K, 1.0 / K), rng.uniform(-1, 1, (K, 1)), rng.uniform(1, 2, (K, 1, 1)))
        B = rng.standard_normal((K, 1, p)) * 0.005 / np.sqrt(p)
        parts.append(SubsystemModel(mx, -rng.uniform(1, 2, (K, 1, 1)), B, np.array([[rng.uniform(1, 3)]]), D))
    return Model(Scaling(np.zeros(n), np.ones(n)), per_joint(n), parts, np.ones(n), 0.05)


def test_large_lmis_prove_by_congruence_and_a_nudged_one_fails():
    """Above LDL_MAX rows (20 × 20 LMIs here) the exact congruence proves; 1e-12 outside one LMI
    fails (the congruence cannot prove it, and the exact LDLᵀ refuses it), 1e-12 inside proves."""
    model = constructed_per_joint(LDL_MAX + 4)
    assert check(model, n_samples=2000, box=(-np.ones(model.n), np.ones(model.n))).certified
    r = prove(model)
    assert r.proved and r.proofs["congruence"] == model.n * 3 + 1        # every LMI and the μ-LMI
    out = prove(nudge_lmi(model, 5, 1, 1e-12))
    assert not out.proved and len(out.failures) == 1
    assert out.failures[0].startswith("subsystem 5, component 1: Theorem-2 LMI")
    inside = prove(nudge_lmi(model, 5, 1, -1e-12))
    assert inside.proved


def test_speed_factor_pace_above_one_fails(learned):
    model = Model.load(learned[0])
    pace = np.full(6, 0.5)
    pace[2] = np.nextafter(1.0, 2.0)            # one ulp above 1: σ could dip below 1
    r = prove(dataclasses.replace(model, speed=SpeedFactor(0.0, 1.0, pace)))
    assert not r.proved and r.failures[0].startswith("speed factor: pace coefficient 2")
    pace[2] = 1.0
    assert prove(dataclasses.replace(model, speed=SpeedFactor(0.0, 1.0, pace))).proved
    from lpvds.mixture import Mixture                 # a gated factor: (K, m + 2) coefficients
    gate = Mixture(np.full(2, 0.5), np.zeros((2, model.n)), np.tile(np.eye(model.n), (2, 1, 1)))
    paces = np.full((2, 4), 0.25)
    assert prove(dataclasses.replace(model, speed=SpeedFactor(0.0, 1.0, paces, gate))).proved
    paces[1, 3] = 0.0                                 # σ unbounded there: not a proof either
    r = prove(dataclasses.replace(model, speed=SpeedFactor(0.0, 1.0, paces, gate)))
    assert not r.proved and r.failures[0].startswith("speed factor: pace coefficient")


def test_exact_uses_the_symmetric_part_of_p_and_d(learned):
    """V and the supply rate see only (P + Pᵀ)/2, (D + Dᵀ)/2: a skew part changes nothing."""
    model = Model.load(learned[0])
    part = model.parts[1]
    skew = np.triu(np.full(part.D.shape, 0.25), 1)
    skewed = dataclasses.replace(part, D=part.D + skew - skew.T)
    parts = list(model.parts)
    parts[1] = skewed
    assert prove(dataclasses.replace(model, parts=parts)).proved


# -- the CLI ------------------------------------------------------------------------------------
def test_check_exact_through_the_cli(learned, tmp_path):
    shutil.copy(learned[0], tmp_path / "model.npz")
    r = lpvds("check", "model.npz", "--exact", cwd=tmp_path)         # as the README types it
    assert r.returncode == 0, r.stderr
    assert "exact: proved in rational arithmetic" in r.stdout
    r = lpvds("check", "model.npz", "--json", "--samples", "2000", cwd=tmp_path)
    assert r.returncode == 0 and json.loads(r.stdout)["exact"] is True    # what learn recorded

    nudged = nudge_lmi(Model.load(learned[0]), 2, 0, 1e-12)
    nudged.exact = None
    nudged.save(tmp_path / "nudged.npz")
    r = lpvds("check", "nudged.npz", "--exact", "--samples", "2000", "--quiet", cwd=tmp_path)
    assert r.returncode == 3
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("exact:")]
    assert len(lines) == 1 and "subsystem 2, component 0: Theorem-2 LMI" in lines[0]


def test_old_model_file_without_the_field_gives_exact_null(learned, tmp_path):
    z = dict(np.load(learned[0], allow_pickle=False))
    meta = json.loads(str(z["meta"]))
    del meta["exact"]                                 # a file written before the exact proof existed
    z["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "old.npz", **z)
    assert Model.load(tmp_path / "old.npz").exact is None
    r = lpvds("check", tmp_path / "old.npz", "--json", "--samples", "2000")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["exact"] is None
    r = lpvds("check", tmp_path / "old.npz", "--json", "--samples", "2000", "--exact")   # proves it now
    out = json.loads(r.stdout)
    assert r.returncode == 0 and out["exact"] is True and out["exact_method"] == "exact" and out["exact_failures"] == []
