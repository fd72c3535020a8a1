"""Reads never cost fit (issue 12): a layout that reads more coordinates contains the one that reads
fewer (B = 0 on the extra reads, their D_ww ≈ ε), so its certified fit must not be worse.

It was worse on Baxter carry (per-arm with cross reads 0.21 against 0.05 without, f alone): with
the reads in the least-squares fit that picks each subsystem's fixed P (``lyapunov_init``), the
reads explain the coupled motion, that fit's A is not Hurwitz, and P fell back to the identity,
a worse P than the one the same subsystem gets without reads. Now P falls back to the no-read fit's
Lyapunov P first. Real solver calls, real CLI commands as typed; fits are compared, not stored.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from lpvds.coupled import solve_coupled
from lpvds.data import from_arrays
from lpvds.layout import groups
from lpvds.learner import LocalSubsystems, subsystem_slices
from lpvds.negotiation import negotiate
from lpvds.preprocessing import training_set
from lpvds.subsystem import SolverSettings, SubsystemSolver, lyapunov_init

#: two 2-D "arms": arm 0 drifts apart on its own (A0 not Hurwitz) and is held by arm 1 (C), which
#: tracks it fast, so that x_1 ≈ x_0: the whole system is stable, arm 0 without reads is the stable
#: shear A0 + C, and the least-squares fit with the reads recovers the unstable A0
A0 = np.array([[0.2, 6.0], [0.0, 0.2]])
C = -1.2 * np.eye(2)
F = np.block([[A0, C], [20.0 * np.eye(2), -20.5 * np.eye(2)]])
ARMS = [[0, 1], [2, 3]]
CROSS = [[2, 3], [0, 1]]


def f(x):
    return x @ F.T + 0.1 * np.sin(2 * x)


@pytest.fixture(scope="module")
def held():
    """Four demos of ẋ = F x + 0.1 sin 2x starting with x_1 ≈ x_0, as a training set."""
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 12.0 + 0.01, 0.02)
    xs = []
    for _ in range(4):
        a = rng.uniform(-1.0, 1.0, 2)
        x0 = np.r_[a, a + 0.1 * rng.uniform(-1.0, 1.0, 2)]
        xs.append(solve_ivp(lambda _, x: f(x), (0.0, t[-1]), x0, t_eval=t, rtol=1e-9, atol=1e-11).y.T)
    return training_set(from_arrays(np.array(xs), np.array([f(x) for x in xs]), t=t, target=np.zeros(4)))


def test_the_premise_the_system_is_stable_and_the_fit_with_reads_is_not_hurwitz(held):
    assert np.linalg.eigvals(F).real.max() < 0 and np.linalg.eigvals(A0).real.max() > 0
    d = subsystem_slices(groups(4, ARMS, CROSS), held)[0]
    coef = np.linalg.lstsq(np.hstack([d.x, d.w]), d.x_dot, rcond=None)[0]
    assert np.linalg.eigvals(coef[:2].T).real.max() > 0


def test_a_subsystem_that_reads_starts_from_its_no_read_p_when_the_joint_fit_is_not_hurwitz(held):
    with_reads = subsystem_slices(groups(4, ARMS, CROSS), held)[0]
    alone = subsystem_slices(groups(4, ARMS, [[], []]), held)[0]
    kappa = SolverSettings().kappa
    P = lyapunov_init(with_reads.x, with_reads.w, with_reads.x_dot, kappa)
    np.testing.assert_allclose(P, lyapunov_init(alone.x, alone.w, alone.x_dot, kappa), rtol=1e-9, atol=1e-12)
    assert not np.allclose(P, np.eye(2), atol=0.1)                     # not the identity
    lam = np.linalg.eigvalsh(P)
    assert abs(lam.min() - 1) <= 1e-9 and lam.max() <= kappa * (1 + 1e-12)
    A = np.linalg.lstsq(alone.x, alone.x_dot, rcond=None)[0].T         # the no-read fit's A
    assert np.linalg.eigvalsh(A.T @ P + P @ A).max() < 0               # P is its Lyapunov matrix
    settings = SolverSettings(n_components=2)
    np.testing.assert_array_equal(SubsystemSolver(with_reads, settings).P_init, P)


def certified_fits(layout, ts):
    """(coupled optimum, negotiated) certified fits, relative to Σ‖ẋ‖², every LMI checked by numpy."""
    slices = subsystem_slices(layout, ts)
    norm = float(sum(np.sum(d.x_dot ** 2 * d.weight) for d in slices) / len(ts.x))
    backend = LocalSubsystems()
    backend.start(slices, SolverSettings(n_components=2), layout)
    try:
        coupled = solve_coupled(layout, backend.solvers)
        negotiated = negotiate(layout, backend, rate=float(np.sqrt(np.mean(ts.x_dot ** 2)))).solutions
    finally:
        backend.close()
    for sols in (coupled, negotiated):
        assert all(s.lmi_max < 0 for s in sols)
    return sum(s.fit for s in coupled) / norm, sum(s.fit for s in negotiated) / norm


def test_adding_reads_never_makes_the_certified_fit_worse(held):
    """The coupled optimum (one SDP) with reads is at most the one without (up to the ε the read
    blocks need), and so is the negotiated fit."""
    coupled_r, negotiated_r = certified_fits(groups(4, ARMS, CROSS), held)
    coupled_0, negotiated_0 = certified_fits(groups(4, ARMS, [[], []]), held)
    assert coupled_r <= coupled_0 * (1 + 1e-3) + 1e-6
    assert negotiated_r <= negotiated_0 * (1 + 1e-3) + 1e-6
    assert negotiated_r >= coupled_r * (1 - 1e-6)                      # no negotiation beats the optimum


#: the Baxter block of the note (/tmp/notes/reads-readme.md), as typed: per arm, with and without cross reads
ARM_A, ARM_B = "[0,1,2,3,4,5,6]", "[7,8,9,10,11,12,13]"
BAXTER = ["lpvds demos carry --robot baxter --demos 4 --out carry.npz",
          (f"lpvds learn carry.npz --layout 'groups=[{ARM_A},{ARM_B}];reads=[{ARM_B},{ARM_A}]' --workers 0 "
           "--json --out cross.npz"),
          f"lpvds learn carry.npz --layout 'groups=[{ARM_A},{ARM_B}];reads=[[],[]]' --workers 0 --json --out apart.npz"]


def typed(line: str, cwd, timeout=300):
    assert line.startswith("lpvds ")
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *shlex.split(line)[1:]], check=False,
                          capture_output=True, text=True, timeout=timeout, cwd=cwd)


def test_baxter_carry_per_arm_with_cross_reads_fits_no_worse_than_without(tmp_path):
    pytest.importorskip("pinocchio")
    r = typed(BAXTER[0], tmp_path)
    assert r.returncode == 0, r.stderr
    out = []
    for line in BAXTER[1:]:
        r = typed(line, tmp_path)
        assert r.returncode == 0, line + "\n" + r.stderr
        out.append(json.loads(r.stdout.strip().splitlines()[-1]))
    cross, apart = out
    assert cross["certified"] and apart["certified"] and cross["exact"] and apart["exact"]
    assert [len(s["reads"]) for s in cross["subsystems"]] == [7, 7]
    assert cross["fit_rel_error_lpv"] <= apart["fit_rel_error_lpv"] * 1.05


#: the coupled reference on the 6 default demos, the arms reading each other (the μ-LMI stalled there)
COUPLED = ["lpvds demos carry --robot baxter --out carry.npz",
           (f"lpvds learn carry.npz --layout 'groups=[{ARM_A},{ARM_B}];reads=[{ARM_B},{ARM_A}]' --method coupled "
            "--workers 0 --json --out coupled.npz")]


def test_coupled_with_cross_reads_composes_with_uniform_mu_when_the_mu_lmi_stalls(tmp_path):
    """The coupled SDP's D_i nearly cancel (entries of 10², their sum at −ε I): the μ-LMI stopped at
    "optimal_inaccurate" and the learn failed. μ ≡ 1 composes by construction; numpy's eigenvalues
    confirm it, the certificate check and the exact proof then certify the model."""
    pytest.importorskip("pinocchio")
    for line in COUPLED:
        r = typed(line, tmp_path)
        assert r.returncode == 0, line + "\n" + r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["certified"] and out["exact"] and out["margin"] > 0
    from lpvds.composition import composition_matrix
    from lpvds.model import Model
    m = Model.load(tmp_path / "coupled.npz")
    C = composition_matrix(m.layout, [p.D for p in m.parts], m.mu)
    assert np.linalg.eigvalsh((C + C.T) / 2).max() < 0
