"""Corrections from the moving robot, with real processes on loopback: the runtime drives a model, a push
over Zenoh is recorded as a demonstration, ``lpvds learn DIR --update MODEL --publish NAME`` learns and
publishes the update, and the runtime swaps it in mid-motion (the torque step at the swap reported).
The updated model's rollout from the correction's start follows the correction more closely than the
model before it did."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("pinocchio")

from test_live_runtime import ENV, LPVDS, README_PORT, _port_free, start  # noqa: E402

from lpvds import wire  # noqa: E402
from lpvds.data import load_demos  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402
from lpvds.metrics import dtw_distance  # noqa: E402
from lpvds.model import Model  # noqa: E402
from lpvds.rollout import rollout  # noqa: E402

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="loopback processes on Linux")

#: docs/teaching-again.md's commands, run as typed (another free port when 7447 is taken)
DOCS = ["lpvds router --listen tcp/127.0.0.1:7447", "lpvds worker --connect tcp/127.0.0.1:7447",
        "lpvds runtime --connect tcp/127.0.0.1:7447 --model box --record-corrections corrections",
        "lpvds learn lpvds/examples/openbox.npz --out box.npz --connect tcp/127.0.0.1:7447 --publish box",
        "lpvds learn corrections --update box.npz --out box-2.npz --connect tcp/127.0.0.1:7447 --publish box --json"]


def test_a_push_is_recorded_learned_published_and_swapped_in_mid_motion(tmp_path, procs):
    from lpvds.coordinator.local_workers import free_loopback_port
    from lpvds.transport.zenoh_config import open_session, zenoh_config
    ep = f"tcp/127.0.0.1:{README_PORT if _port_free(README_PORT) else free_loopback_port()}"
    router_cmd, worker_cmd, runtime_cmd, learn_cmd, update_cmd = (c.replace("tcp/127.0.0.1:7447", ep) for c in DOCS)
    (tmp_path / "lpvds" / "examples").mkdir(parents=True)
    (tmp_path / "lpvds" / "examples" / "openbox.npz").write_bytes(OPENBOX.read_bytes())   # as from the clone root
    router = start(procs, router_cmd, tmp_path)
    router.wait("listening on")
    start(procs, worker_cmd, tmp_path)
    runtime = start(procs, runtime_cmd, tmp_path)
    runtime.wait(r"waiting for certified models on lpvds/model/box")
    learn = subprocess.run([LPVDS, *learn_cmd.split()[1:]], capture_output=True, text=True, cwd=tmp_path, env=ENV,
                           timeout=300)
    assert learn.returncode == 0, learn.stderr
    runtime.wait(r"recording every push as a correction in corrections")
    runtime.wait(r"driving the panda with model #\d+")
    first = Model.load(tmp_path / "box.npz")
    with open_session(zenoh_config(mode="client", connect=[ep]), timeout=20) as session:
        session.put("lpvds/runtime/box/push", wire.encode_push("box", [0, 15, 0, 15, 0, 0, 0], 0.8))   # [N·m], [s]
        runtime.wait(r"push of 15 N·m for 0.8 s")
        runtime.wait(r"correction correction_000.csv written \(\d+ samples", timeout=90)
        meta = json.loads((tmp_path / "corrections" / "recording.json").read_text())
        (ctx,) = meta["corrections"]
        assert meta["robot"] == "panda" and ctx["push_nm"][1] == 15 and ctx["ended"] == "back at rest at the target"
        # moving again (toward a demo start, as a new target) while the update is learned and published
        session.put("lpvds/runtime/box/target", wire.encode_target("box", np.array(first.provenance["starts"][3])))
        runtime.wait(r"new target \[")
        upd = subprocess.run([LPVDS, *update_cmd.split()[1:]], capture_output=True, text=True,
                             cwd=tmp_path, env=ENV, timeout=300)
        assert upd.returncode == 0, upd.stderr[-2000:]
        rep = json.loads(upd.stdout)
        assert rep["certified"] and rep["exact"] and rep["update"]["added"] and rep["published"]["sent"]
        seq = rep["published"]["seq"]
        runtime.wait(rf"model #{seq} from box-2.npz accepted: certificate re-checked here: certified")
        m = runtime.wait(rf"model #{seq} in use after a (\d+) ms blend: torque step at the swap ≤ (\S+) N·m \(before it "
                         rf"≤ (\S+); .*?‖q̇‖ (\S+) rad/s", timeout=30)
        jump, before, speed = float(m.group(2)), float(m.group(3)), float(m.group(4))
        print(f"swap: torque step ≤ {jump} N·m (before it ≤ {before}) at ‖q̇‖ {speed} rad/s")
        assert speed > 0.01, m.group(0)                          # mid-motion
        assert jump <= 0.5 + before, m.group(0)                  # the blend's half of libfranka's 1 N·m a step
    runtime.proc.terminate()
    assert runtime.proc.wait(30) == 0
    # the corrected path is followed afterwards: from the correction's start, closer to it than before
    correction = load_demos(tmp_path / "corrections", target=first.target).x[0]
    updated = Model.load(tmp_path / "box-2.npz")
    d = {name: dtw_distance(rollout(model.f, correction[:1], model.target)[0].q, correction)
         for name, model in (("before", first), ("after", updated))}
    print(f"rollout DTW to the correction: before {d['before']:.4g}, after {d['after']:.4g}")
    assert d["after"] < d["before"], d
    assert re.search(r"correction_000", updated.provenance["source"]) or updated.provenance["lineage"]["added"]
