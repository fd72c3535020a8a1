"""Every documented topology with the real `lpvds router | worker | learn` processes on loopback.

Behind a router: peer and client workers, peer and client coordinators; peer to peer (a worker
listening, or the coordinator listening); a worker and a coordinator started before their router;
the deploy/ files; errors as one line; Zenoh's own log never on stdout.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from subprocs import wait_line

pytest.importorskip("zenoh")

from lpvds.coordinator.local_workers import free_loopback_port  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
QUICK = ("--layout", "per-joint", "--components", "2", "--rounds", "2", "--worker-timeout", "30")  # 7 subsystems to spread


def lpvds(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "lpvds.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kw)


@pytest.fixture(scope="module")
def data(tmp_path_factory, small_demos):
    path = tmp_path_factory.mktemp("data") / "small.npz"
    np.savez(path, x=np.array(small_demos.x), x_dot=np.array(small_demos.x_dot), t=small_demos.t[0],
             q_target=small_demos.target)
    return path


@pytest.fixture(scope="module")
def reference_fit(data):
    from lpvds import LPVDS, load_demos
    return LPVDS("per-joint", n_components=2, max_rounds=2).fit_demos(load_demos(data)).fit_rel_error_


def learn(data, out, *args, timeout=180):
    r = subprocess.run([sys.executable, "-m", "lpvds.cli", "learn", str(data), "--out", str(out), "--json", *QUICK,
                        *map(str, args)], capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    return json.loads(r.stdout), r.stderr


def workers_used(stderr: str) -> set[str]:
    return set(re.findall(r"ready on worker (\S+?):", stderr))


def test_router_with_peer_and_client_workers_and_coordinators(procs, data, tmp_path, reference_fit):
    """The issue's first case: default (peer) workers behind a router are seen by a default (peer)
    coordinator; client workers and a client coordinator on the same router too."""
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    procs.append(router := lpvds("router", "--listen", ep))
    wait_line(router, "listening")
    procs.append(wp := lpvds("worker", "--connect", ep, "--id", "wp"))                     # default mode: peer
    procs.append(wc := lpvds("worker", "--mode", "client", "--connect", ep, "--id", "wc"))
    wait_line(wp, "ready"), wait_line(wc, "ready")
    for mode in ("peer", "client"):
        doc, err = learn(data, tmp_path / f"{mode}.npz", "--connect", ep, "--mode", mode)
        assert doc["certified"] and workers_used(err) == {"wp", "wc"}, err
        assert doc["fit_rel_error"] == pytest.approx(reference_fit, rel=1e-6)


def test_worker_and_coordinator_started_before_their_router(procs, data, tmp_path, reference_fit):
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    procs.append(worker := lpvds("worker", "--connect", ep, "--id", "early"))
    first = wait_line(worker, "waiting for router")
    assert first[-1] == (f"lpvds worker early: waiting for router {ep}: not reachable yet (Connection refused); "
                         f"retrying every 0.5 s")
    procs.append(client := lpvds("worker", "--mode", "client", "--connect", ep, "--id", "early-client"))
    assert "waiting for router" in wait_line(client, "waiting for router")[-1]
    procs.append(coord := subprocess.Popen([sys.executable, "-m", "lpvds.cli", "learn", str(data), "--out",
                                            str(tmp_path / "m.npz"), "--json", "--connect", ep, *QUICK],
                                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    seen = []
    while not any("waiting for router" in line for line in seen):
        seen.append(coord.stderr.readline())
        assert seen[-1], seen
    time.sleep(1.0)  # both keep waiting, quietly
    procs.append(router := lpvds("router", "--listen", ep))
    wait_line(router, "listening")
    rest = wait_line(worker, "ready")
    client_rest = wait_line(client, "ready")
    out, err = coord.communicate(timeout=120)
    assert coord.returncode == 0, err
    doc = json.loads(out)
    assert doc["certified"] and doc["fit_rel_error"] == pytest.approx(reference_fit, rel=1e-6)
    assert workers_used(err) <= {"early", "early-client"} and workers_used(err)
    assert sum("waiting for router" in line for line in first + rest) == 1  # said once, in one line
    assert not any("waiting for router" in line for line in client_rest)
    assert sum("waiting for router" in line for line in seen + err.splitlines()) == 1
    assert "Traceback" not in "".join(first + rest) + err


def test_peer_to_peer_without_a_router(procs, data, tmp_path, reference_fit):
    # a worker listening, the coordinator connecting to it (the README's first example)
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    procs.append(w := lpvds("worker", "--listen", ep, "--id", "listener"))
    wait_line(w, "ready")
    doc, err = learn(data, tmp_path / "a.npz", "--connect", ep)
    assert doc["certified"] and workers_used(err) == {"listener"}
    # the coordinator listening, workers connecting to it (started first: they wait for it)
    ep2 = f"tcp/127.0.0.1:{free_loopback_port()}"
    ws = [lpvds("worker", "--connect", ep2, "--id", f"c{k}") for k in range(2)]
    procs.extend(ws)
    for p in ws:
        wait_line(p, "waiting for router")
    doc2, err2 = learn(data, tmp_path / "b.npz", "--listen", ep2)
    assert doc2["certified"] and workers_used(err2) <= {"c0", "c1"} and workers_used(err2)
    assert doc["fit_rel_error"] == pytest.approx(reference_fit, rel=1e-6)
    assert doc2["fit_rel_error"] == pytest.approx(reference_fit, rel=1e-6)


def test_deploy_files_as_the_readme_uses_them(procs, data, tmp_path):
    """router.json5, a peer worker (peer-to-router.json5) and a client worker (client-to-router.json5)
    with the address and port put in, as a user edits them."""
    port = free_loopback_port()

    def edited(name):
        text = (DEPLOY / name).read_text().replace("ROUTER_HOST", "127.0.0.1").replace(":7447", f":{port}")
        (tmp_path / name).write_text(text)
        return tmp_path / name

    procs.append(router := lpvds("router", "--config", edited("router.json5")))
    assert f"tcp/127.0.0.1:{port}" in wait_line(router, "listening")[-1]
    procs.append(wp := lpvds("worker", "--config", edited("peer-to-router.json5"), "--id", "dp"))
    procs.append(wc := lpvds("worker", "--config", edited("client-to-router.json5"), "--id", "dc"))
    wait_line(wp, "ready"), wait_line(wc, "ready")
    doc, err = learn(data, tmp_path / "m.npz", "--zenoh-config", edited("peer-to-router.json5"))
    assert doc["certified"] and workers_used(err) == {"dp", "dc"}


def run_cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=60, env=env)


def test_router_and_worker_errors_are_one_line_with_exit_2(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        cases = [
            (("router", "--listen", busy), "Address already in use"),
            (("router", "--listen", "nonsense"), "nonsense"),
            (("router", "--config", tmp_path / "missing.json5"), "missing.json5 does not exist"),
            (("router", "--listen", "tls/127.0.0.1:1", "--tls", tmp_path / "no-certs", "--tls-name", "router"),
             "no-certs/ca.pem does not exist"),
            (("router", "--acl", tmp_path / "acl.json5"), "acl.json5: no such file"),
            (("worker", "--connect", "tls/127.0.0.1:1"), "needs --tls DIR --tls-name NAME"),
            (("worker", "--connect", "tcp/127.0.0.1:1", "--tls-name", "w"), "--tls-name NAME needs --tls DIR"),
            (("worker", "--config", tmp_path / "missing.json5"), "missing.json5 does not exist"),
        ]
        (tmp_path / "bad.json5").write_text("{ mode: 'bogus' }")
        cases.append((("worker", "--config", tmp_path / "bad.json5"), "bad.json5"))
        runs = [(args, needle, subprocess.Popen([sys.executable, "-m", "lpvds.cli", *map(str, args)],
                                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
                for args, needle in cases]  # all at once: each is a second of imports
        for args, needle, p in runs:
            out, err = p.communicate(timeout=60)
            lines = err.strip().splitlines()
            assert p.returncode == 2, (args, err)
            assert len(lines) == 1 and lines[0].startswith(f"lpvds {args[0]}: error: ") and needle in lines[0], (args, lines)
            assert out == ""


def test_zenoh_log_never_on_stdout(data, tmp_path):
    """With RUST_LOG set (Zenoh's own log on), stdout still carries only the --json document."""
    r = run_cli("learn", data, "--out", tmp_path / "m.npz", "--json", "--workers", "1", *QUICK,
                env=dict(os.environ, RUST_LOG="info"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["certified"] is True
    assert "zenoh" in r.stderr  # the log went to stderr


def test_systemd_units_use_flags_that_exist():
    from lpvds.cli import build_parser
    for unit in sorted((DEPLOY / "systemd").glob("*.service")):
        line = next(l for l in unit.read_text().splitlines() if l.startswith("ExecStart="))
        argv = line.split("=", 1)[1].split()
        assert argv[0].endswith("/lpvds")
        args = [re.sub(r"\$\{(\w+)\}", lambda m: {"ROUTER_IP": "10.0.0.5", "TLS_NAME": "worker-1"}[m.group(1)], a)
                .replace("%H", "host").replace("%i", "1") for a in argv[1:]]
        ns = build_parser().parse_args(args)
        assert ns.tls is not None and ns.tls_name and any(e.startswith("tls/10.0.0.5:") for e in
                                                            (ns.listen or []) + (ns.connect or [])), unit.name


def test_configurations_built_for_lpvds():
    """What every built configuration carries: no multicast, gossip that connects to nothing, the
    1 s lease; regions by role; the router's gateway; tls/ endpoints only with certificates."""
    from lpvds.transport.zenoh_config import GATEWAY, LEASE_MS, ZenohConfigError, clean_zenoh_error, config_dict
    w = config_dict(connect=["tcp/10.0.0.5:7447"], role="worker")
    assert w["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": True, "autoconnect": []}}
    assert w["transport"]["link"]["tx"] == {"lease": LEASE_MS, "keep_alive": 4} and LEASE_MS <= 1000
    assert w["region_name"] == "lpvds-worker" and "gateway" not in w
    assert config_dict(mode="client", role="coordinator")["region_name"] == "lpvds-coordinator"
    r = config_dict(mode="router", listen=["tcp/10.0.0.5:7447"])
    assert r["gateway"] == GATEWAY and "region_name" not in r
    with pytest.raises(ZenohConfigError, match="needs --tls"):
        config_dict(connect=["tls/10.0.0.5:7447"])
    with pytest.raises(ZenohConfigError, match="PROTOCOL/HOST:PORT"):
        config_dict(listen=["10.0.0.5:7447"])
    assert clean_zenoh_error(Exception("Unable to connect!  at /root/x/orchestrator.rs:447.")) == "Unable to connect!"
