"""Gating γ_k on everything a subsystem sees, z_i = (x_i, w_i) ("inputs"), or on x_i alone ("own"):
the fit, the model file, the fast field, the wire and the certificate under both."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np
import pytest

from lpvds import LPVDS, load_demos
from lpvds.errors import ModelFileError
from lpvds.examples import OPENBOX
from lpvds.field import PaddedField
from lpvds.layout import parse_layout
from lpvds.learner import subsystem_slices
from lpvds.mixture import Mixture, fit_mixture, gate_input, permuted
from lpvds.model import Model, SubsystemModel
from lpvds.preprocessing import Scaling, training_set
from lpvds.subsystem import SolverSettings, SubsystemSolver, fit_gating, lmi_max_eig

GROUPS = "groups=[[0,1,2],[3,4],[5,6]]"


@pytest.fixture(scope="module")
def openbox():
    return load_demos(OPENBOX)


@pytest.fixture(scope="module")
def learned(openbox):
    """Per-joint and groups models of the built-in example under both gatings (K = 2: quick)."""
    return {(lay, g): LPVDS(lay, n_components=2, check_samples=2000, gating=g).fit_demos(openbox)
            for lay in ("per-joint", GROUPS) for g in ("inputs", "own")}


def _random_model(spec: str, n: int, rng, gating: str) -> Model:
    layout = parse_layout(spec, n)
    parts = []
    for s in layout.subsystems:
        K = int(rng.integers(1, 5))
        d = s.n + s.p if gating == "inputs" else s.n
        U = np.triu(rng.normal(size=(K, d, d))) + 2 * np.eye(d)
        Q = rng.normal(size=(s.n, s.n))
        parts.append(SubsystemModel(Mixture(rng.dirichlet(np.ones(K)), rng.normal(size=(K, d)), U),
                                    rng.normal(size=(K, s.n, s.n)), rng.normal(size=(K, s.n, s.p)),
                                    Q @ Q.T + np.eye(s.n), np.zeros((s.n + s.p,) * 2)))
    return Model(Scaling(rng.normal(size=n), rng.uniform(0.5, 2.0, n)), layout, parts, np.ones(len(parts)), 0.05)


@pytest.mark.parametrize("gating", ["inputs", "own"])
@pytest.mark.parametrize("spec", ["per-joint", "monolithic", "groups=[[0,3],[1],[2,4,5]];reads=[[1],[],[0,1,3]]",
                                  "groups=[[5,0,2],[4,1,3]]"])
def test_padded_field_equals_subsystem_path(spec, gating):
    """The all-subsystems-at-once field (a control loop's few states) equals Σ_k γ_k(z)(A_k x + B_k w)
    subsystem by subsystem, with γ of the gating coordinates written out here by hand."""
    rng = np.random.default_rng(5)
    model = _random_model(spec, 6, rng, gating)
    x = rng.normal(size=(200, 6))
    by_hand = np.empty_like(x)
    for sub, part in zip(model.layout.subsystems, model.parts):
        xo, w = x[:, sub.owns], x[:, sub.reads]
        z = np.hstack([xo, w]) if gating == "inputs" else xo
        mx = part.mixture
        log_p = np.stack([np.log(mx.weights[k]) + np.log(np.abs(np.diag(mx.precisions_cholesky[k]))).sum()
                          - 0.5 * np.sum(((z - mx.means[k]) @ mx.precisions_cholesky[k]) ** 2, axis=1)
                          for k in range(len(mx.weights))], axis=1)
        g = np.exp(log_p - log_p.max(axis=1, keepdims=True))
        g /= g.sum(axis=1, keepdims=True)
        by_hand[:, sub.owns] = np.einsum("mk,mki->mi", g, np.einsum("kij,mj->mki", part.A, xo)
                                         + np.einsum("kij,mj->mki", part.B, w))
        assert part.gating == (gating if sub.p else "own")
    np.testing.assert_allclose(model.f_lpv_scaled(x), by_hand, rtol=1e-12, atol=1e-12)     # per subsystem
    np.testing.assert_allclose(PaddedField(model.layout, model.parts)(x), by_hand, rtol=1e-12, atol=1e-12)
    for k in range(0, 200, 41):                                                          # one state at a time
        np.testing.assert_allclose(model.f_lpv_scaled(x[k:k + 1])[0], by_hand[k], rtol=1e-12, atol=1e-12)


def test_learned_padded_field_equals_subsystem_path(learned):
    rng = np.random.default_rng(0)
    for est in learned.values():
        m = est.model_
        x = rng.normal(size=(50, 7))
        by_sub = np.empty_like(x)
        for sub, part in zip(m.layout.subsystems, m.parts):
            by_sub[:, sub.owns] = part.f_scaled(x[:, sub.owns], x[:, sub.reads])
        np.testing.assert_allclose(PaddedField(m.layout, m.parts)(x), by_sub, rtol=1e-12, atol=1e-12)
        if m.speed is not None:
            np.testing.assert_allclose(m.f_scaled(x), by_sub * m.speed_factor(m.scaling.from_scaled(x))[:, None], rtol=1e-12, atol=1e-12)


def test_mixture_dimension_follows_the_gating(learned):
    for (lay, g), est in learned.items():
        for sub, part in zip(est.layout_.subsystems, est.model_.parts):
            assert part.mixture.means.shape == (2, sub.n + sub.p if g == "inputs" else sub.n)
            assert part.mixture.precisions_cholesky.shape[1:] == (part.mixture.means.shape[1],) * 2
            assert part.gating == g
        assert est.model_.provenance["gating"] == g


def test_certificate_holds_and_sampled_decay(learned, openbox):
    """Every model certified by the independent check; V̇ + ξV ≤ 0 on data and sampled states through
    the model's own field, and every LMI L_k ≺ 0 by its eigenvalues."""
    q = np.concatenate(openbox.x)
    rng = np.random.default_rng(1)
    lo, hi = q.min(axis=0), q.max(axis=0)
    S = np.vstack([q, lo - 0.3 * (hi - lo) + 1.6 * (hi - lo) * rng.random((20_000, q.shape[1]))])
    for (lay, g), est in learned.items():
        m = est.model_
        assert est.certificate_.certified, (lay, g)
        assert max(lmi_max_eig(p.A, p.B, p.P, p.D, m.xi) for p in m.parts) < 0
        V = m.V(S)
        vdot = np.einsum("mi,mi->m", m.dV(S), m.f(S))
        keep = V > 1e-12
        assert np.max((vdot + m.xi * V)[keep] / V[keep]) <= 0, (lay, g)


def test_gating_inputs_follows_the_motion(learned):
    """What the lever is for: rollouts from the demo starts keep closer to their demos (per-joint)."""
    from lpvds.evaluation import score_rollouts
    demos = load_demos(OPENBOX)
    own = score_rollouts(learned[("per-joint", "own")].model_, demos)
    inputs = score_rollouts(learned[("per-joint", "inputs")].model_, demos)
    assert own.converged == 1.0 and inputs.converged == 1.0
    assert inputs.dtw < own.dtw


def test_shared_mixture_is_the_one_a_worker_fits(openbox):
    """Per-joint under "inputs": every subsystem sees the full state in another order; the learner fits
    one mixture for all of them (a cache), and a worker fitting its own slice alone gets the same
    arrays exactly; γ equals that of one mixture fitted on the state in natural order (round-off)."""
    ts = training_set(openbox, max_points=4000)
    lay = parse_layout("per-joint", 7)
    slices = subsystem_slices(lay, ts)
    settings = SolverSettings(n_components=3, gating="inputs")
    cache: dict = {}
    shared = [fit_gating(d, settings, cache) for d in slices]
    assert len(cache) == 1
    for d, mx in zip(slices, shared):
        alone = fit_gating(d, settings)
        for a, b in zip((mx.weights, mx.means, mx.precisions_cholesky),
                        (alone.weights, alone.means, alone.precisions_cholesky)):
            assert np.array_equal(a, b)
        assert np.allclose(np.tril(mx.precisions_cholesky, -1), 0)       # still upper triangular
    natural = fit_mixture(ts.x, 3)
    for sub, mx in zip(lay.subsystems, shared):
        order = list(sub.owns + sub.reads)
        z = ts.x[:, order]
        np.testing.assert_allclose(mx.gamma(z), permuted(natural, order).gamma(z), atol=1e-9)


def test_permuted_mixture_has_the_same_densities():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(400, 4)) @ rng.normal(size=(4, 4))
    mx = fit_mixture(x, 3)
    order = [3, 0, 2, 1]
    pm = permuted(mx, order)
    np.testing.assert_allclose(pm.gamma(x[:, order]), mx.gamma(x), atol=1e-12)
    np.testing.assert_allclose(pm._log_p(x[:, order]), mx._log_p(x), atol=1e-9)
    Lam = np.einsum("kij,klj->kil", mx.precisions_cholesky, mx.precisions_cholesky)
    Lam_p = np.einsum("kij,klj->kil", pm.precisions_cholesky, pm.precisions_cholesky)
    np.testing.assert_allclose(Lam_p, Lam[:, order][:, :, order], rtol=1e-10, atol=1e-12)


def test_gate_input_refuses_a_mixture_of_another_dimension():
    mx = Mixture(np.ones(1), np.zeros((1, 4)), np.eye(4)[None])
    with pytest.raises(ValueError, match="4 coordinates"):
        gate_input(mx, np.zeros((3, 2)), np.zeros((3, 1)))


def test_bad_gating_setting():
    with pytest.raises(ValueError, match="gating"):
        SolverSettings(gating="both")
    with pytest.raises(ValueError, match="gating"):
        LPVDS(gating="x").fit_demos(load_demos(OPENBOX))


@pytest.mark.parametrize("gating", ["inputs", "own"])
def test_model_file_round_trip(learned, tmp_path, gating):
    est = learned[(GROUPS, gating)]
    path = est.model_.save(tmp_path / "m.npz")
    back = Model.load(path)
    for a, b in zip(est.model_.parts, back.parts):
        assert b.gating == gating
        np.testing.assert_array_equal(a.mixture.means, b.mixture.means)
    q = np.concatenate(load_demos(OPENBOX).x)[::40]
    np.testing.assert_array_equal(back.f(q), est.model_.f(q))


def test_old_format_file_loads_as_own(learned, tmp_path):
    """A file written before gating existed: means (K, n_i), no "gating" anywhere in its metadata."""
    est = learned[("per-joint", "own")]
    path = est.model_.save(tmp_path / "old.npz")
    with np.load(path) as z:
        a = {k: z[k] for k in z.files}
    meta = json.loads(str(a["meta"]))
    meta["provenance"].pop("gating")
    a["meta"] = np.array(json.dumps(meta))
    old = tmp_path / "old-format.npz"
    np.savez(old, **a)
    back = Model.load(old)
    assert all(p.gating == "own" and p.mixture.means.shape[1] == s.n
               for p, s in zip(back.parts, back.layout.subsystems))
    q = np.concatenate(load_demos(OPENBOX).x)[::40]
    np.testing.assert_array_equal(back.f(q), est.model_.f(q))
    back.save(tmp_path / "again.npz")
    np.testing.assert_array_equal(Model.load(tmp_path / "again.npz").f(q), est.model_.f(q))


def test_model_file_with_a_mixture_of_another_dimension_is_refused(learned, tmp_path):
    path = learned[(GROUPS, "inputs")].model_.save(tmp_path / "m.npz")
    with np.load(path) as z:
        a = {k: z[k] for k in z.files}
    a["s1.means"] = a["s1.means"][:, :4]          # subsystem 1 owns 2, reads 5: neither 2 nor 7
    bad = tmp_path / "bad.npz"
    np.savez(bad, **a)
    with pytest.raises(ModelFileError, match="subsystem 1 field means"):
        Model.load(bad)


def test_wire_carries_the_gating_and_checks_the_mixture(openbox):
    from lpvds import wire
    from lpvds.errors import WireError
    from lpvds.negotiation import SolveRequest
    from lpvds.verify import ReplyRejected, verify_solution
    ts = training_set(openbox, max_points=600)
    data = subsystem_slices(parse_layout(GROUPS, 7), ts)[1]
    settings = SolverSettings(n_components=2, gating="inputs")
    assert wire.decode_setup(wire.encode_setup("j", 1, data, settings))[3].gating == "inputs"
    msg = wire.decode(wire.encode_setup("j", 1, data, settings), "setup")
    msg["settings"]["gating"] = "everything"
    with pytest.raises(WireError, match="gating"):
        wire.setup_fields(msg)
    sv = SubsystemSolver(data, settings)
    request = SolveRequest(1, 0, np.zeros((7, 7)), None, None, False)
    sol = sv.solve(request.center)
    _, _, _, _, back = wire.decode_solution(wire.encode_solution("j", 0, 1, 0, sol))
    assert back.mixture.means.shape == (2, 7)
    assert verify_solution(back, data, settings, request) < 0
    with pytest.raises(ReplyRejected, match="means has shape"):
        verify_solution(back, data, SolverSettings(n_components=2, gating="own"), request)


def test_distributed_learn_equals_in_process(openbox):
    """Per-joint, gating "inputs", over three real worker processes on loopback Zenoh: each worker
    fits its subsystem's 7-D mixture itself; the model equals the in-process one (shared fit)."""
    zenoh = pytest.importorskip("zenoh")
    from lpvds.coordinator.backend import ZenohSubsystems
    from lpvds.coordinator.local_workers import free_loopback_port
    from lpvds.transport.zenoh_config import zenoh_config_json
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    with zenoh.open(zenoh.Config.from_json5(zenoh_config_json(listen=[endpoint]))) as session:
        procs = [subprocess.Popen([sys.executable, "-m", "lpvds.cli", "worker", "--connect", endpoint, "--id", f"g{k}"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for k in range(3)]
        try:
            backend = ZenohSubsystems(session, wait_for_workers=60)
            assert len(backend.wait_until(lambda live: len(live) >= 3, timeout=60)) >= 3, "workers did not come up"
            dist = LPVDS("per-joint", n_components=3, check_samples=2000, gating="inputs",
                         backend=backend).fit_demos(openbox)
            backend.close()
        finally:
            for p in procs:
                p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
    local = LPVDS("per-joint", n_components=3, check_samples=2000, gating="inputs").fit_demos(openbox)
    assert dist.certificate_.certified and local.certificate_.certified
    for a, b in zip(dist.model_.parts, local.model_.parts):     # each worker's own fit = the shared one
        assert a.mixture.means.shape == (3, 7)
        for u, v in zip((a.mixture.weights, a.mixture.means, a.mixture.precisions_cholesky),
                        (b.mixture.weights, b.mixture.means, b.mixture.precisions_cholesky)):
            assert np.array_equal(u, v)
    # the LPV field's fit agrees to 1e-9; the solves themselves differ by ~1e-8 in A (as under
    # gating "own"), which the speed factor's fit amplifies to ~1e-8 in the fit of σ f
    assert dist.fit_rel_error_lpv_ == pytest.approx(local.fit_rel_error_lpv_, rel=1e-9)
    # σ's QP is solved to Clarabel's tolerance: f equal to 1e-9 leaves σf equal to a few 1e-6
    assert dist.fit_rel_error_ == pytest.approx(local.fit_rel_error_, rel=1e-5)
    q = np.concatenate(openbox.x)[::50]

    def f_alone(m):
        """The certified LPV field f without σ: σ's fit is not continuous in f (a 1e-8 change of A may
        move its penalty's bisection a step), so σ f agrees to a few per cent only."""
        return m.f_lpv_scaled(m.scaling.to_scaled(q)) * m.scaling.scale
    np.testing.assert_allclose(f_alone(dist.model_), f_alone(local.model_), atol=1e-6)
    np.testing.assert_allclose(dist.predict(q), local.predict(q), rtol=0.05, atol=1e-3)


def test_cli_learn_gating_refuses_a_bad_value(tmp_path):
    r = subprocess.run([sys.executable, "-m", "lpvds.cli", "learn", str(OPENBOX), "--out", str(tmp_path / "x.npz"),
                        "--gating", "both"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--gating" in r.stderr and not (tmp_path / "x.npz").exists()


def test_shared_gamma_is_evaluated_once_and_equals_each_subsystems_own(learned):
    """Per-joint under "inputs": every γ is one function of the state, evaluated once (for the check's
    10⁵ states and the 1 kHz loop alike); it equals each subsystem's own mixture to round-off."""
    m = learned[("per-joint", "inputs")].model_
    assert m._same_gamma == [None] + [0] * 6
    assert learned[("per-joint", "own")].model_._same_gamma == [None] * 7
    x = np.random.default_rng(4).normal(size=(300, 7))
    own_each = np.empty_like(x)
    for sub, part in zip(m.layout.subsystems, m.parts):
        own_each[:, sub.owns] = part.f_scaled(x[:, sub.owns], x[:, sub.reads])
    np.testing.assert_allclose(m.f_lpv_scaled(x), own_each, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(m._padded(x[:40]), own_each[:40], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(PaddedField(m.layout, m.parts)(x[:40]), own_each[:40], rtol=1e-12, atol=1e-12)


def test_mixtures_alike_but_for_a_precision_are_not_shared(learned):
    m = learned[("per-joint", "inputs")].model_
    parts = list(m.parts)
    mx = parts[3].mixture
    U = mx.precisions_cholesky.copy()
    U[0, 0, 0] *= 1.5                                   # same weights and means, another precision
    parts[3] = SubsystemModel(Mixture(mx.weights, mx.means, U), parts[3].A, parts[3].B, parts[3].P, parts[3].D)
    other = Model(m.scaling, m.layout, parts, m.mu, m.xi)
    assert other._same_gamma[3] is None and other._same_gamma[4] == 0
    x = np.random.default_rng(5).normal(size=(100, 7))
    sub = m.layout.subsystems[3]
    np.testing.assert_allclose(other.f_lpv_scaled(x)[:, sub.owns], parts[3].f_scaled(x[:, sub.owns], x[:, sub.reads]),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(other._padded(x[:20]), other.f_lpv_scaled(x[:20]), rtol=1e-12, atol=1e-12)


README_COMMANDS = ["lpvds learn openbox.npz --layout per-joint --out model-inputs.npz --gating inputs",
                   "lpvds learn openbox.npz --layout per-joint --out model-own.npz --gating own"]


def test_readme_commands_gating(tmp_path):
    """The proposed README commands, exactly as typed, in a folder holding a copy of the example."""
    import shutil
    shutil.copy(OPENBOX, tmp_path / "openbox.npz")
    for cmd in README_COMMANDS:
        r = subprocess.run([sys.executable, "-m", "lpvds.cli", *cmd.split()[1:]], capture_output=True, text=True,
                           cwd=tmp_path, timeout=180)
        assert r.returncode == 0, (cmd, r.stderr)
    inputs, own = Model.load(tmp_path / "model-inputs.npz"), Model.load(tmp_path / "model-own.npz")
    assert inputs.certified and own.certified
    assert {p.gating for p in inputs.parts} == {"inputs"} and {p.gating for p in own.parts} == {"own"}
    assert inputs.provenance["gating"] == "inputs" and own.provenance["gating"] == "own"
