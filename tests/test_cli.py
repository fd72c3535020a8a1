"""The `lpvds` command as a user runs it: real processes, real files, the issue's JSON keys."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from lpvds.examples import OPENBOX


def lpvds(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *map(str, args)], capture_output=True, text=True, cwd=cwd)


@pytest.fixture(scope="module")
def small_file(tmp_path_factory, small_demos):
    path = tmp_path_factory.mktemp("data") / "small.npz"
    np.savez(path, x=np.array(small_demos.x), x_dot=np.array(small_demos.x_dot), t=small_demos.t[0],
             q_target=small_demos.target)
    return path


def test_learn_json_then_check(tmp_path, small_file):
    model = tmp_path / "m.npz"
    r = lpvds("learn", small_file, "--out", model, "--json", "--components", "2")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in ("certified", "fit_rel_error", "mse", "margin", "wall_s", "rounds", "n", "subsystems"):
        assert key in out
    assert out["certified"] is True and out["n"] == 3
    assert sorted(c for s in out["subsystems"] for c in s["owns"]) == [0, 1, 2]   # every coordinate owned once
    assert "round" in r.stderr  # progress and the table go to stderr with --json
    checked = out["rollouts"]     # the rollouts from the demo starts against the demos' range; no robot, no limits
    D = len(np.load(small_file)["x"])
    assert checked["starts"] == D and len(checked["beyond_demos"]) == D
    assert checked["limits"] is None and checked["beyond_limits"] is None and checked["leave_limits"] == []
    assert f"rollouts from the {D} demo starts" in r.stderr
    c = lpvds("check", model, small_file, "--json", "--samples", "5000")
    assert c.returncode == 0, c.stderr
    res = json.loads(c.stdout)
    assert res["certified"] is True and res["converged"] is True and res["converged_fraction"] == 1.0
    assert res["dtw"] >= 0 and res["rmse"] >= 0
    png = tmp_path / "p.png"
    p = lpvds("plot", model, small_file, "--png", png)
    assert p.returncode == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("content", [b"not data", b""])
def test_learn_on_junk_fails_cleanly(tmp_path, content):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(content)
    r = lpvds("learn", junk, "--out", tmp_path / "m.npz")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr + r.stdout and "junk.npz" in r.stderr
    assert not (tmp_path / "m.npz").exists()


def test_bad_layout_and_missing_model(tmp_path, small_file):
    r = lpvds("learn", small_file, "--out", tmp_path / "m.npz", "--layout", "groups=[[0,1],[1,2]]")
    assert r.returncode == 2 and "owned" in r.stderr and not (tmp_path / "m.npz").exists()
    r = lpvds("check", tmp_path / "nothing.npz")
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_check_fails_on_a_planted_unstable_model(tmp_path, small_file):
    model = tmp_path / "m.npz"
    assert lpvds("learn", small_file, "--out", model, "--components", "2", "--quiet").returncode == 0
    arrays = dict(np.load(model))
    arrays["s0.A"] = np.abs(arrays["s0.A"]) + 1.0        # subsystem 0 now pushes away from the target
    np.savez(model, **arrays)
    r = lpvds("check", model, "--json", "--samples", "2000")
    assert r.returncode == 3
    out = json.loads(r.stdout)
    assert out["certified"] is False and any("subsystem 0" in f for f in out["failures"])


def test_panda_example_per_joint(tmp_path):
    """The built-in Panda example: certified, every rollout reaches the target (≤ 1e-3 rad), and with
    --robot panda learn checks them against the Panda's joint limits."""
    model = tmp_path / "m.npz"
    r = lpvds("learn", OPENBOX, "--out", model, "--json", "--robot", "panda")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["certified"] is True
    checked = out["rollouts"]
    assert checked["limits"] == "the Panda's" and checked["leave_limits"] == []
    assert len(checked["beyond_limits"]) == checked["starts"] and max(checked["beyond_limits"]) < 0
    assert "stays within the Panda's joint limits" in r.stderr and "WARNING" not in r.stderr
    c = lpvds("check", model, OPENBOX, "--json")
    assert c.returncode == 0, c.stderr
    assert json.loads(c.stdout)["converged"] is True and json.loads(c.stdout)["converged_fraction"] == 1.0


def test_bench_rows_and_compare(tmp_path):
    out, png = tmp_path / "b.json", tmp_path / "b.png"
    r = lpvds("bench", "--n", "7", "--methods", "compositional,lstsq", "--json", out, "--png", png)
    assert r.returncode == 0, r.stderr
    rows = json.loads(out.read_text())["rows"]
    assert [(row["method"], row["layout"]) for row in rows] == [("compositional", "per-joint"), ("compositional", "auto"),
                                                                ("lstsq", "monolithic")]
    for key in ("n", "layout", "method", "certified", "fit_rel_error", "fit_rel_error_f", "time_ratio", "wall_s",
                "makespan_s"):
        assert all(key in row for row in rows)
    assert rows[0]["certified"] and rows[1]["certified"] and rows[2]["fit_rel_error"] <= rows[0]["fit_rel_error"]
    # the speed factor re-times f: σ f and f alone both reported, and its timing (none without σ: lstsq)
    assert all(0 < row["fit_rel_error_f"] < 1 for row in rows)
    assert rows[0]["time_ratio"] <= 1.2 and rows[2]["time_ratio"] is None
    assert png.read_bytes()[:4] == b"\x89PNG"
    c = lpvds("bench", "--compare", out, out)
    assert c.returncode == 0 and c.stdout.count("1.00") >= 4


def test_bench_rows_for_each_data_file_at_its_own_n(tmp_path, small_demos, small_demos_4d):
    """`lpvds bench --data FILE ...` without --n: each file's rows at its own n (not stacked copies);
    with --n, a file that is not a 7-joint task is refused by name."""
    files = []
    for d, name in ((small_demos, "three.npz"), (small_demos_4d, "four.npz")):
        files.append(tmp_path / name)
        np.savez(files[-1], x=np.array(d.x), x_dot=np.array(d.x_dot), t=np.array(d.t[0]), x_target=d.target)
    out = tmp_path / "b.json"
    r = lpvds("bench", "--data", files[0], "--data", files[1], "--methods", "compositional,monolithic", "--json", out)
    assert r.returncode == 0, r.stderr
    rows = json.loads(out.read_text())["rows"]
    assert {(row["data"], row["n"], row["layout"]) for row in rows} == {
        ("three", 3, "per-joint"), ("three", 3, "auto"), ("three", 3, "monolithic"),
        ("four", 4, "per-joint"), ("four", 4, "auto"), ("four", 4, "monolithic")}
    assert all(row["certified"] for row in rows)
    bad = lpvds("bench", "--data", files[0], "--n", "7,14")
    assert bad.returncode == 2 and "three.npz (3-D) is not one" in bad.stderr and "Traceback" not in bad.stderr


def test_per_arm_layout():
    from lpvds.layout import LayoutError, parse_layout
    lay = parse_layout("per-arm", 14)
    assert [s.owns for s in lay.subsystems] == [tuple(range(7)), tuple(range(7, 14))]
    assert all(not s.reads for s in lay.subsystems)
    with pytest.raises(LayoutError, match="multiple of 7"):
        parse_layout("per-arm", 10)


def test_learn_piped_into_head_still_writes_its_model(tmp_path, small_file):
    """`lpvds learn ... | head -3`: the reader leaves after three lines; learn finishes, writes the
    model and exits 0 (its further output is dropped, not a "Broken pipe" error)."""
    import os
    out = tmp_path / "m.npz"
    env = dict(os.environ, PATH=f"{os.path.dirname(sys.executable)}{os.pathsep}{os.environ['PATH']}")
    r = subprocess.run(["bash", "-c", f"lpvds learn {small_file} --out {out} --workers 0 | head -3; "
                                      "echo \"learn exit ${PIPESTATUS[0]}\""],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.stdout.splitlines()[-1] == "learn exit 0", r.stdout + r.stderr
    assert len(r.stdout.splitlines()) == 4 and "Broken pipe" not in r.stderr
    assert out.is_file()
