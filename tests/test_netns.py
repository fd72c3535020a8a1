"""Router, two workers and the coordinator on separate Linux network namespaces (veth links to a
bridge), as on four machines: the README's "Run workers on other machines" commands run as typed,
with TLS made by `lpvds certs`, the router's ACL, and the workers started before their router;
then a worker whose link goes down mid-job, and an attacker holding one valid worker certificate
on a host of its own. Runs with root and `ip`; skipped otherwise.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("cryptography")  # lpvds certs
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import bench_netns  # noqa: E402

WHY = bench_netns.netns_rights()
pytestmark = [pytest.mark.netns, pytest.mark.skipif(WHY is not None, reason=f"network namespaces: {WHY}")]

# The README's commands, as a user types them on each machine ($ROUTER_IP: the router's address).
README = {
    "certs": "lpvds certs tls --name router --host router=$ROUTER_IP --name coordinator --name worker-1 --name worker-2",
    "router": "lpvds router --listen tls/$ROUTER_IP:7447 --tls tls --tls-name router --acl tls/acl.json5",
    "worker-1": "lpvds worker --connect tls/$ROUTER_IP:7447 --tls tls --tls-name worker-1",
    "worker-2": "lpvds worker --connect tls/$ROUTER_IP:7447 --tls tls --tls-name worker-2",
    "coordinator": ("lpvds learn openbox.npz --layout per-joint --connect tls/$ROUTER_IP:7447 --tls tls "
                    "--tls-name coordinator --out m.npz"),
}
COPIES = {"router": ["ca.pem", "router.pem", "router-key.pem", "acl.json5"],
          "worker-1": ["ca.pem", "worker-1.pem", "worker-1-key.pem"],
          "worker-2": ["ca.pem", "worker-2.pem", "worker-2-key.pem"]}


def _env(router_ip: str) -> dict:
    bindir = str(Path(sys.executable).parent)
    return dict(os.environ, ROUTER_IP=router_ip, PATH=f"{bindir}:{os.environ.get('PATH', '')}",
                OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")


def test_readme_commands_on_four_hosts(tmp_path):
    from lpvds import LPVDS, load_demos
    from lpvds.examples import OPENBOX
    with bench_netns.Lab() as lab:
        env = _env(lab.addr("router"))
        homes = {h: tmp_path / h for h in bench_netns.HOSTS}
        for home in homes.values():
            home.mkdir()
        shutil.copy(OPENBOX, homes["coordinator"] / "openbox.npz")
        # certificates, made on the coordinator; each machine gets its own files
        r = subprocess.run(["bash", "-c", README["certs"]], cwd=homes["coordinator"], env=env, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        for host, files in COPIES.items():
            (homes[host] / "tls").mkdir(mode=0o700)
            for f in files:
                shutil.copy2(homes["coordinator"] / "tls" / f, homes[host] / "tls" / f)

        def start(host):
            return lab.run(host, ["bash", "-c", README[host]], cwd=homes[host], env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)

        workers = {w: start(w) for w in ("worker-1", "worker-2")}          # before their router
        outs = {w: bench_netns.Lines(p.stdout) for w, p in workers.items()}
        for w in workers:
            assert outs[w].wait_for(lambda line: "waiting for router" in line, 60), outs[w].text()
        router = start("router")
        assert bench_netns.Lines(router.stdout).wait_for(lambda line: "listening on tls/" in line, 60)
        for w in workers:
            assert outs[w].wait_for(lambda line: "ready on" in line, 60), outs[w].text()
        coord = start("coordinator")
        out, _ = coord.communicate(timeout=240)
        assert coord.returncode == 0, out[-3000:]
        assert "certified" in out and (homes["coordinator"] / "m.npz").exists()
        used = set(re.findall(r"ready on worker (\S+?):", out))
        assert len(used) == 2, out  # both workers, on their own hosts
        for p in (*workers.values(), router):
            p.send_signal(signal.SIGTERM)
        for p in (*workers.values(), router):
            assert p.wait(15) == 0
    fit = float(re.search(r"fit relative error ([0-9.]+)", out).group(1))
    alone = LPVDS("per-joint").fit_demos(load_demos(OPENBOX)).fit_rel_error_   # the README's command's layout
    assert fit == pytest.approx(alone, abs=1e-4)  # the printed fit has 4 decimals


def test_worker_link_down_mid_job(tmp_path, small_demos):
    from lpvds import LPVDS, load_demos
    data = tmp_path / "small.npz"
    np.savez(data, x=np.array(small_demos.x), x_dot=np.array(small_demos.x_dot), t=small_demos.t[0],
             q_target=small_demos.target)
    with bench_netns.Lab() as lab:
        row = bench_netns.run_job(lab, data, tmp_path / "m.npz", where="netns", disrupt="link-down")
    assert row["certified"], row["stderr"][-3000:]
    assert row["notice_s"] is not None, row["stderr"][-3000:]  # the loss was noticed (figures: bench/bench_netns.py)
    # noticed by its liveliness token vanishing, or by its open query closing, whichever comes first
    assert any(f"worker worker-1 {why}" in row["stderr"] for why in ("left", "closed the query without answering"))
    assert "goes to worker worker-2" in row["stderr"]
    alone = LPVDS("per-joint").fit_demos(load_demos(data)).fit_rel_error_
    assert row["fit"] == pytest.approx(alone, rel=1e-6)


#: the attacker on worker-2's host, with worker-2's valid certificate (argv: endpoint, tls folder): a liar on its
#: own key (stable matrices A - 5I, their fit honestly recomputed: every check of lpvds.verify passes) and an
#: impostor on worker-1's key (K = 1, A = -I); on SIGTERM it prints what each was sent, as JSON
ATTACKER = r"""
import json, signal, sys, threading
from pathlib import Path
import numpy as np
sys.path.insert(0, {tests!r})
from test_adversary import FakeWorker, minus_5i_honest_fit
from lpvds.transport.tls import TlsFiles
from lpvds.transport.zenoh_config import zenoh_config
def minus_i(sol):
    sol.A = -np.eye(sol.A.shape[1])
    return sol
conf = lambda: zenoh_config(connect=[sys.argv[1]], role="worker", tls=TlsFiles(Path(sys.argv[2]), "worker-2"))
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
liar = FakeWorker(conf(), "worker-2", minus_5i_honest_fit)
impostor = FakeWorker(conf(), "worker-1", minus_i, token=False)
print("ready", flush=True)
stop.wait()
print(json.dumps({{"liar": len(liar.slices), "impostor": len(impostor.slices)}}), flush=True)
liar.close(); impostor.close()
"""


def test_an_attacker_with_a_valid_worker_certificate_gets_no_worse_model(tmp_path, small_demos):
    """worker-2's host runs an attacker with worker-2's certificate instead of a worker: a liar with honest
    fits on its own key and an impostor on worker-1's key. The router's ACL (`lpvds certs`'s) keeps the
    impostor from worker-1's key: it is sent nothing. The default for a TLS job with two worker identities
    replicates every subsystem on both; the liar's answers disagree with worker-1's, the coordinator's own
    solve tells which is honest, and the learn exits 0 with the honest fit (to 1e-6), naming every
    disagreement."""
    from lpvds import LPVDS, load_demos
    data = tmp_path / "small.npz"
    np.savez(data, x=np.array(small_demos.x), x_dot=np.array(small_demos.x_dot), t=small_demos.t[0],
             q_target=small_demos.target)
    with bench_netns.Lab() as lab:
        env = dict(_env(lab.addr("router")), PYTHONPATH=str(ROOT))
        tls = tmp_path / "tls"
        r = subprocess.run(["bash", "-c", README["certs"]], cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 0, r.stderr
        ep = f"tls/{lab.addr('router')}:7447"
        router = lab.run("router", ["bash", "-c", README["router"]], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
        procs = [router]
        try:
            assert bench_netns.Lines(router.stdout).wait_for(lambda line: "listening on tls/" in line, 60)
            worker = lab.run("worker-1", ["bash", "-c", README["worker-1"]], cwd=tmp_path, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            attacker = lab.run("worker-2", [sys.executable, "-c", ATTACKER.format(tests=str(ROOT / "tests")), ep,
                                            str(tls)], cwd=tmp_path, env=env, stdout=subprocess.PIPE, text=True)
            procs += [worker, attacker]
            assert bench_netns.Lines(worker.stdout).wait_for(lambda line: "ready on" in line, 60)
            assert attacker.stdout.readline().strip() == "ready"
            learn = lab.run("coordinator", ["lpvds", "learn", str(data), "--layout", "per-joint", "--connect", ep,
                                            "--tls", "tls", "--tls-name", "coordinator", "--out", "m.npz", "--json"],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            out, err = learn.communicate(timeout=300)
            attacker.send_signal(signal.SIGTERM)
            sent = json.loads(attacker.stdout.readline())
        finally:
            for p in procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
    assert learn.returncode == 0, err[-3000:]
    doc = json.loads(out)
    assert sent["liar"] > 0, err[-3000:]           # the liar was given work (else the test proves nothing)
    assert sent["impostor"] == 0, sent              # the ACL keeps it off worker-1's key
    assert doc["replicas"] == 2 and doc["disagreements"], err[-3000:]
    assert all(d["kept"] != "worker-2" for d in doc["disagreements"])
    honest = LPVDS("per-joint").fit_demos(load_demos(data)).fit_rel_error_
    assert doc["certified"] and doc["fit_rel_error"] == pytest.approx(honest, rel=1e-6)
