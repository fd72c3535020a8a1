"""Mutual TLS and access control by identity, with certificates made by `lpvds certs` in the test.

Real `lpvds router | worker | learn` processes on tls/127.0.0.1; a certificate from another CA,
a self-signed one and none are refused; the shipped deploy/router-acl.json5 (paths and address
put in) refuses a queryable declared by a non-worker identity while the job goes on.
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from subprocs import wait_line

zenoh = pytest.importorskip("zenoh")
x509 = pytest.importorskip("cryptography.x509")

from lpvds.coordinator.local_workers import free_loopback_port  # noqa: E402
from lpvds.transport.tls import TlsFiles  # noqa: E402
from lpvds.transport.zenoh_config import open_session, zenoh_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
QUICK = ("--components", "2", "--rounds", "2", "--worker-timeout", "30")
NAMES = ("router", "coordinator", "worker-1", "worker-2")


def cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def lpvds(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "lpvds.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    """`lpvds certs` as the README runs it: one CA, the router (with its address), a coordinator
    and two workers, plus a second coordinator identity (for the ACL test)."""
    d = tmp_path_factory.mktemp("pki") / "tls"
    r = cli("certs", d, "--name", "router", "--host", "router=127.0.0.1", "--name", "coordinator",
            "--name", "worker-1", "--name", "worker-2", "--name", "coordinator-2")
    assert r.returncode == 0, r.stderr
    return d


@pytest.fixture(scope="module")
def data(tmp_path_factory, small_demos):
    path = tmp_path_factory.mktemp("data") / "small.npz"
    np.savez(path, x=np.array(small_demos.x), x_dot=np.array(small_demos.x_dot), t=small_demos.t[0],
             q_target=small_demos.target)
    return path


def test_certs_are_v3_signed_by_the_ca_with_san_and_private_keys(certs):
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name in NAMES:
        cert = x509.load_pem_x509_certificate((certs / f"{name}.pem").read_bytes())
        assert cert.version == x509.Version.v3
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert cert.issuer == ca.subject
        ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert name in san.get_values_for_type(x509.DNSName)
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        assert stat.S_IMODE((certs / f"{name}-key.pem").stat().st_mode) == 0o600
    router = x509.load_pem_x509_certificate((certs / "router.pem").read_bytes())
    ips = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value.get_values_for_type(x509.IPAddress)
    assert [str(ip) for ip in ips] == ["127.0.0.1"]
    assert stat.S_IMODE((certs / "ca-key.pem").stat().st_mode) == 0o600
    assert not list(certs.glob(".*.tmp*"))
    acl = zenoh.Config.from_file(str(certs / "acl.json5")).get_json("access_control")
    subjects = {s["id"]: s["cert_common_names"] for s in json.loads(acl)["subjects"]}
    assert subjects == {"worker.worker-1": ["worker-1"], "worker.worker-2": ["worker-2"],   # one subject per worker
                        "coordinator.coordinator": ["coordinator"], "coordinator.coordinator-2": ["coordinator-2"]}
    # again with a name it made: refused, nothing replaced
    before = (certs / "worker-1.pem").read_bytes()
    r = cli("certs", certs, "--name", "worker-1")
    assert r.returncode == 2 and "already exist" in r.stderr and (certs / "worker-1.pem").read_bytes() == before
    for bad in ("ca", "../x", "a b"):
        r = cli("certs", certs, "--name", bad)
        assert r.returncode == 2 and r.stderr.startswith("lpvds certs: error:") and "Traceback" not in r.stderr


def bad_identities(certs: Path, tmp: Path) -> dict[str, tuple[Path, str | None]]:
    """TLS folders that trust our CA but present another CA's certificate, a self-signed one, none."""
    other = tmp / "other"
    assert cli("certs", other, "--name", "worker-9").returncode == 0
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID
    from lpvds.transport.tls import _cert_pem, _key_pem, _new_key
    out = {}
    for label in ("other-ca", "self-signed", "none"):
        d = tmp / label
        d.mkdir()
        shutil.copy(certs / "ca.pem", d / "ca.pem")
        out[label] = (d, None if label == "none" else "worker-9")
    shutil.copy(other / "worker-9.pem", tmp / "other-ca" / "worker-9.pem")
    shutil.copy(other / "worker-9-key.pem", tmp / "other-ca" / "worker-9-key.pem")
    key, now = _new_key(), dt.datetime.now(dt.timezone.utc)
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "worker-9")])
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=1))
            .not_valid_after(now + dt.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("worker-9")]), critical=False)
            .sign(key, hashes.SHA256()))
    (tmp / "self-signed" / "worker-9.pem").write_bytes(_cert_pem(cert))
    (tmp / "self-signed" / "worker-9-key.pem").write_bytes(_key_pem(key))
    return out


def test_mutual_tls_end_to_end_and_other_identities_refused(procs, certs, data, tmp_path):
    ep = f"tls/127.0.0.1:{free_loopback_port()}"
    procs.append(router := lpvds("router", "--listen", ep, "--tls", certs, "--tls-name", "router",
                                 "--acl", certs / "acl.json5"))
    wait_line(router, "listening")
    procs.append(w1 := lpvds("worker", "--connect", ep, "--tls", certs, "--tls-name", "worker-1", "--id", "worker-1"))
    procs.append(w2 := lpvds("worker", "--mode", "client", "--connect", ep, "--tls", certs, "--tls-name", "worker-2",
                             "--id", "worker-2.1"))
    wait_line(w1, "ready"), wait_line(w2, "ready")
    bad = {label: subprocess.Popen([sys.executable, "-m", "lpvds.cli", "worker", "--connect", ep, "--tls", str(folder),
                                    ] + (["--tls-name", name] if name else ["--id", f"bad-{label}"]),
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
           for label, (folder, name) in bad_identities(certs, tmp_path).items()}
    procs.extend(bad.values())
    for label, p in bad.items():
        out, err = p.communicate(timeout=60)   # the router refuses the handshake: one error line, exit 2
        assert p.returncode == 2, (label, out, err)
        assert err.strip().startswith("lpvds worker: error:") and "TLS handshake refused" in err, (label, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    # plain TCP to the TLS port: never a worker (it keeps waiting)
    procs.append(plain := lpvds("worker", "--mode", "client", "--connect", "tcp/" + ep[4:], "--id", "bad-plain"))
    # a coordinator without a certificate cannot start a job; with its own, the job runs on the good workers
    r = cli("learn", data, "--out", tmp_path / "x.npz", "--connect", ep, "--tls", certs, "--worker-timeout", "2")
    assert r.returncode == 2 and "TLS handshake refused" in r.stderr and not (tmp_path / "x.npz").exists()
    r = cli("learn", data, "--out", tmp_path / "m.npz", "--json", "--connect", ep, "--tls", certs,
            "--tls-name", "coordinator", *QUICK, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["certified"] is True
    import re
    assert set(re.findall(r"ready on worker (\S+?):", r.stderr)) == {"worker-1", "worker-2.1"}
    assert plain.poll() is None  # still waiting, never admitted


def test_shipped_acl_refuses_a_non_worker_identity_queryable(procs, certs, data, tmp_path):
    """deploy/router-acl.json5 with its address and certificate folder put in: a session with a
    coordinator's certificate declares a worker's queryable and token, and a session with worker-2's
    declares worker-1's (an impostor with a valid worker certificate); no coordinator query reaches
    either, a worker identity cannot query a worker, and the job completes on the real worker."""
    port = free_loopback_port()
    text = ((ROOT / "deploy" / "router-acl.json5").read_text().replace("ROUTER_HOST", "127.0.0.1")
            .replace(":7447", f":{port}").replace("/etc/lpvds/tls", str(certs)))
    (tmp_path / "router-acl.json5").write_text(text)
    ep = f"tls/127.0.0.1:{port}"
    procs.append(router := lpvds("router", "--config", tmp_path / "router-acl.json5"))
    wait_line(router, "listening")
    procs.append(w1 := lpvds("worker", "--connect", ep, "--tls", certs, "--tls-name", "worker-1", "--id", "worker-1"))
    wait_line(w1, "ready")
    asked = []
    fake = open_session(zenoh_config(connect=[ep], role="worker", tls=TlsFiles(certs, "coordinator-2")))
    fake_token = fake.liveliness().declare_token("lpvds/worker/x")
    fakes = [fake.declare_queryable(k, lambda q: (asked.append(str(q.key_expr)), q.reply(q.key_expr, b"fake")))
             for k in ("lpvds/worker/x/rpc", "lpvds/worker/worker-1/rpc")]
    sneaky = open_session(zenoh_config(connect=[ep], role="worker", tls=TlsFiles(certs, "worker-2")))
    # an impostor: a valid worker identity (worker-2) declaring worker-1's token and queryable
    liar = open_session(zenoh_config(connect=[ep], role="worker", tls=TlsFiles(certs, "worker-2")))
    impostor_token = liar.liveliness().declare_token("lpvds/worker/worker-1")
    impostor = liar.declare_queryable("lpvds/worker/worker-1/rpc",
                                        lambda q: (asked.append("impostor"), q.reply(q.key_expr, b"fake")))
    coord = open_session(zenoh_config(connect=[ep], role="coordinator", tls=TlsFiles(certs, "coordinator")))
    # clients outside the coordinators' region (the router forwards to them): coordinator's and coordinator-2's
    mine = open_session(zenoh_config(connect=[ep], mode="client", tls=TlsFiles(certs, "coordinator")))
    other = open_session(zenoh_config(connect=[ep], mode="client", tls=TlsFiles(certs, "coordinator-2")))
    own_jobs, others_jobs = [], []   # a coordinator sees its own identity's jobs only
    job_subs = [mine.declare_subscriber("lpvds/job/coordinator/**", lambda s: own_jobs.append(str(s.key_expr)))] + [
        other.declare_subscriber(k, lambda s: others_jobs.append(str(s.key_expr)))   # refused by the router's ACL
        for k in ("lpvds/job/**", "lpvds/job/coordinator/**")]
    try:
        seen = threading.Event()   # the real worker's token has reached the coordinator
        watch = coord.liveliness().declare_subscriber("lpvds/worker/worker-1", lambda _: seen.set(), history=True)
        assert seen.wait(30), "worker-1's liveliness token never reached the coordinator"
        watch.undeclare()
        deadline = time.monotonic() + 30
        while True:   # a liveliness query through the router can come back empty while routes settle: ask again
            live = sorted(str(r.ok.key_expr) for r in coord.liveliness().get("lpvds/worker/*", timeout=2) if r.ok)
            if live or time.monotonic() > deadline:
                break
        assert live == ["lpvds/worker/worker-1"]   # the fake's token, declared before it, is not let through
        assert list(coord.get("lpvds/worker/x/rpc", payload=b"junk", timeout=2)) == []
        replies = list(coord.get("lpvds/worker/worker-1/rpc", payload=b"junk", target=zenoh.QueryTarget.ALL,
                                 timeout=5))
        assert replies and all(r.err is not None for r in replies)  # the real worker's "not msgpack" errors only
        assert list(sneaky.get("lpvds/worker/worker-1/rpc", payload=b"junk", timeout=2)) == []  # workers start no jobs
        r = cli("learn", data, "--out", tmp_path / "m.npz", "--json", "--connect", ep, "--tls", certs,
                "--tls-name", "coordinator", *QUICK, timeout=180)
        assert r.returncode == 0, r.stderr[-3000:]
        assert json.loads(r.stdout)["certified"] is True and "worker x" not in r.stderr
        assert asked == []  # no query ever reached the fake queryables
        deadline = time.monotonic() + 10
        while not own_jobs and time.monotonic() < deadline:
            time.sleep(0.05)
        assert own_jobs and all(k.startswith("lpvds/job/coordinator/") for k in own_jobs), own_jobs
        assert others_jobs == []   # coordinator-2 never sees coordinator's job
    finally:
        for q in fakes:
            q.undeclare()
        fake_token.undeclare()
        impostor.undeclare()
        impostor_token.undeclare()
        for sub_ in job_subs:
            sub_.undeclare()
        for s in (fake, sneaky, liar, coord, mine, other):
            s.close()


def test_a_certificate_of_another_role_is_refused_before_connecting(certs):
    """The role is in the certificate (OU): a worker with the coordinator's, a router with a worker's: exit 2."""
    for cmd, name, role in (("worker", "coordinator", "coordinator"), ("router", "worker-1", "worker")):
        r = cli(cmd, "--connect" if cmd == "worker" else "--listen", "tls/127.0.0.1:1", "--tls", certs,
                "--tls-name", name)
        assert r.returncode == 2 and f"its certificate is a {role}'s, and this is a {cmd}" in r.stderr, r.stderr


def test_the_shipped_acl_and_the_one_certs_writes_are_one_policy(certs):
    """deploy/router-acl.json5's access_control is acl_config of its own names, and DIR/acl.json5 that
    `lpvds certs` wrote is acl_config of the names it made: one policy, from one function."""
    import zenoh
    from lpvds.transport.tls import acl_config, acl_roles

    def section(path):
        strip = lambda v: ({k: strip(x) for k, x in v.items() if x is not None} if isinstance(v, dict)  # noqa: E731
                           else [strip(x) for x in v] if isinstance(v, list) else v)
        return strip(json.loads(zenoh.Config.from_file(str(path)).get_json("access_control")))

    shipped = ROOT / "deploy" / "router-acl.json5"
    names = {n for s in section(shipped)["subjects"] for n in s["cert_common_names"]}
    assert names == {"worker-1", "worker-2", "worker-3", "worker-4", "coordinator"}
    assert section(shipped) == acl_config({n: "coordinator" if n == "coordinator" else "worker" for n in names})
    made = acl_roles(certs / "acl.json5")
    assert made == {"coordinator": "coordinator", "coordinator-2": "coordinator", "worker-1": "worker",
                    "worker-2": "worker"}
    assert section(certs / "acl.json5") == acl_config(made)
