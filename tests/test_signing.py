"""Signed model files (lpvds.signing): a coordinator's certificate vouches for every field; an edit, a
signature from another file, a worker's or a foreign CA's signature is refused, in Python and by
`lpvds check --trust` / `lpvds simulate --trust` (exit 3, one line, nothing run)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("cryptography")

from lpvds.transport.tls import make_certs  # noqa: E402
from lpvds.identity import file_identity  # noqa: E402
from lpvds.signing import SignatureError, Signer, verify, verify_file  # noqa: E402


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    root = tmp_path_factory.mktemp("pki")
    make_certs(root / "ours", ["coordinator", "worker-1", "alice"], roles={"alice": "coordinator"})
    make_certs(root / "theirs", ["coordinator"])
    return root


@pytest.fixture(scope="module")
def signed(learned, pki, tmp_path_factory):
    path = tmp_path_factory.mktemp("signed") / "m.npz"
    learned.model_.save(path, signer=Signer(pki / "ours/coordinator.pem", pki / "ours/coordinator-key.pem"))
    return path


def arrays(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def test_roles_are_written_into_the_certificates(pki):
    assert file_identity(pki / "ours/coordinator.pem") == ("coordinator", "coordinator")
    assert file_identity(pki / "ours/worker-1.pem") == ("worker-1", "worker")
    assert file_identity(pki / "ours/alice.pem") == ("alice", "coordinator")   # --role, not the prefix


def test_a_signed_model_verifies_and_loads(signed, pki, learned):
    from lpvds.model import Model
    assert verify_file(signed, pki / "ours/ca.pem").name == "coordinator"
    m = Model.load(signed)
    q = np.zeros((1, m.n)) + 0.1
    assert np.array_equal(m.f(q), learned.model_.f(q))


@pytest.mark.parametrize("edit", ["A", "P", "target", "scaling", "xi", "fit", "provenance removed", "added",
                                  "removed"])
def test_any_edit_is_refused(signed, pki, edit):
    a = arrays(signed)
    meta = json.loads(str(a["meta"]))
    if edit == "A":
        a["s0.A"] = a["s0.A"] - 5 * np.eye(a["s0.A"].shape[-1])
    elif edit == "P":
        a["s0.P"] = 2.0 * a["s0.P"]
    elif edit == "target":
        a["target"] = a["target"] + 0.1
    elif edit == "scaling":
        a["scale"] = 2.0 * a["scale"]
    elif edit in ("xi", "fit", "provenance removed"):
        if edit == "xi":
            meta["xi"] = -1.0
        elif edit == "fit":
            meta["provenance"]["fit_rel_error"] = 0.01
        else:
            del meta["provenance"]
        a["meta"] = np.array(json.dumps(meta))
    elif edit == "added":
        a["extra"] = np.zeros(1)
    else:
        del a["s0.D"]
    with pytest.raises(SignatureError, match="changed after 'coordinator' signed it"):
        verify(a, pki / "ours/ca.pem")


def test_a_signature_from_another_file_is_refused(signed, learned, pki, tmp_path):
    from dataclasses import replace
    other = tmp_path / "other.npz"
    replace(learned.model_, provenance={**learned.model_.provenance, "source": "elsewhere"}).save(other)
    a = arrays(other)
    a.update({k: arrays(signed)[k] for k in ("signature", "signer")})
    with pytest.raises(SignatureError, match="changed after"):
        verify(a, pki / "ours/ca.pem")
    with pytest.raises(SignatureError, match="is not signed"):
        verify_file(other, pki / "ours/ca.pem")


def test_a_foreign_ca_and_a_worker_key_are_refused(signed, learned, pki, tmp_path):
    with pytest.raises(SignatureError, match="did not issue"):
        verify_file(signed, pki / "theirs/ca.pem")
    with pytest.raises(SignatureError, match="has the role worker"):
        Signer(pki / "ours/worker-1.pem", pki / "ours/worker-1-key.pem")
    with pytest.raises(SignatureError, match="is not the key of"):
        Signer(pki / "ours/coordinator.pem", pki / "ours/alice-key.pem")


def test_check_and_simulate_trust_refuse_an_edited_file(signed, pki, tmp_path):
    lp = [sys.executable, "-m", "lpvds.cli"]
    a = arrays(signed)
    a["s0.A"] = a["s0.A"] * 0.5
    edited = tmp_path / "edited.npz"
    with open(edited, "wb") as fh:
        np.savez(fh, **a)
    ok = subprocess.run(lp + ["check", str(signed), "--trust", str(pki / "ours/ca.pem"), "--json"],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["signed_by"] == "coordinator"
    bad = subprocess.run(lp + ["check", str(edited), "--trust", str(pki / "ours/ca.pem")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 3 and "changed after 'coordinator' signed it" in bad.stdout + bad.stderr
    sim = subprocess.run(lp + ["simulate", str(edited), "--trust", str(pki / "ours/ca.pem"), "--rrd", str(tmp_path / "s.rrd")],
                         capture_output=True, text=True, timeout=120)
    assert sim.returncode == 3 and "not trusted" in sim.stderr and not (tmp_path / "s.rrd").exists()
