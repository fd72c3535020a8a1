"""The everyday CLI as a new user meets it, through real `lpvds` processes: --version, defaults in
every --help, JSON booleans, uncertified models never used by accident (learn says so, simulate
refuses them unless --allow-uncertified, check always samples a box), and `lpvds examples DIR`
(from a checkout and from the built wheel)."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import zipfile
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from lpvds.examples import OPENBOX

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, TELEMETRY_ENABLED="false",
           PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
HAS_RUNTIME = all(importlib.util.find_spec(m) is not None for m in ("pinocchio", "rerun"))
#: keys whose value is a yes/no in some command's JSON output: always a JSON boolean
BOOL_KEYS = {"certified", "converged", "learned_from_data", "data_matches", "scaling_matches", "limited_by_fit",
             "exact"}


#: commands proposed for the README (/tmp/notes/hygiene-readme.md), run below exactly as typed
EXAMPLES = "lpvds examples ."
VERSION = "lpvds --version"
UNCERTIFIED = ["lpvds learn openbox.npz --method lstsq --out lstsq.npz",
               "lpvds simulate lstsq.npz --seconds 1 --rrd lstsq.rrd",
               "lpvds simulate lstsq.npz --seconds 1 --rrd lstsq.rrd --allow-uncertified"]
README_COMMANDS = [EXAMPLES, VERSION, *UNCERTIFIED]


def sh(cmd: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """A command line as a user types it (bash, lpvds on PATH)."""
    return subprocess.run(["bash", "-c", cmd], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=timeout)


def lpvds(*args, cwd=None, env=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env or ENV, timeout=timeout)


def assert_json_booleans(obj, where=""):
    """Every BOOL_KEYS value in obj (nested) is a JSON boolean (or null where nothing is known)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k in BOOL_KEYS and not isinstance(v, (dict, list)):
                assert v is None or isinstance(v, bool), f"{where}.{k} = {v!r} is not a JSON boolean"
            assert_json_booleans(v, f"{where}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            assert_json_booleans(v, f"{where}[{i}]")


# -- --version and --help -----------------------------------------------------------------------
def test_version(tmp_path):
    r = sh(VERSION, tmp_path)
    assert r.returncode == 0 and r.stdout == f"lpvds {metadata.version('lpvds-compose')}\n", r.stdout + r.stderr


def test_every_subcommand_help_shows_its_defaults():
    from lpvds.cli import build_parser
    parser = build_parser()
    subs = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices
    assert {"learn", "check", "simulate", "bench", "worker", "router", "examples"} <= set(subs)
    missing = []
    for name, sp in subs.items():
        text = " ".join(sp.format_help().split())
        for action in sp._actions:
            if action.default in (None, False, argparse_suppress()) or not action.option_strings or action.dest == "help":
                continue
            own = " ".join((action.help or "").split())
            shown = f"(default: {action.default})" in text or "default" in own.lower()
            if not shown:
                missing.append(f"{name} {action.option_strings[-1]}")
    assert not missing, f"--help shows no default for: {missing}"
    # as a user sees it, through the real command
    r = lpvds("learn", "--help")
    flat = " ".join(r.stdout.split())
    assert r.returncode == 0 and "--xi XI decay rate ξ in V̇ ≤ −ξV [1/s] (default: 0.05)" in flat
    assert "--max-points MAX_POINTS most training samples (evenly thinned) (default: 4000)" in flat
    sim = " ".join(subs["simulate"].format_help().split())
    assert "(default: 20.0)" in sim and "--allow-uncertified" in sim


def argparse_suppress():
    import argparse
    return argparse.SUPPRESS


# -- models: certified, lstsq, tampered, saved from Python ----------------------------------------
@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A folder where `lpvds examples .` put the built-in example (openbox.npz, NOTICE.md)."""
    path = tmp_path_factory.mktemp("hygiene")
    r = sh(EXAMPLES, path)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in path.iterdir()) == ["NOTICE.md", "openbox.npz"]
    assert (path / "openbox.npz").read_bytes() == OPENBOX.read_bytes()
    return path


@pytest.fixture(scope="module")
def certified_model(work):
    path = work / "m.npz"
    r = lpvds("learn", OPENBOX, "--out", path, "--workers", "0", "--components", "2", "--max-points", "1500", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["certified"] is True
    assert_json_booleans(out, "learn")
    return path


@pytest.fixture(scope="module")
def lstsq_model(work):
    r = sh(UNCERTIFIED[0], work)
    return work / "lstsq.npz", r


def test_learn_lstsq_writes_the_model_and_says_it_is_uncertified(lstsq_model):
    path, r = lstsq_model
    assert r.returncode == 3, r.stderr
    assert path.is_file()
    last = r.stdout.strip().splitlines()[-1]
    assert last.startswith("lstsq.npz is NOT CERTIFIED (--method lstsq") and "lpvds simulate` refuses it" in last
    assert "--allow-uncertified" in last


def test_learn_quiet_still_says_uncertified(tmp_path, capsys):
    from lpvds.cli import main
    rc = main(["learn", str(OPENBOX), "--out", str(tmp_path / "q.npz"), "--method", "lstsq", "--workers", "0",
               "--components", "2", "--max-points", "1500", "--quiet"])
    out = capsys.readouterr()
    assert rc == 3 and out.out == "" and "NOT CERTIFIED" in out.err and (tmp_path / "q.npz").is_file()


def test_check_json_booleans_and_box_sources(certified_model):
    with_data = lpvds("check", certified_model, OPENBOX, "--json", "--samples", "2000")
    assert with_data.returncode == 0, with_data.stderr
    out = json.loads(with_data.stdout)
    assert out["converged"] is True and out["converged_fraction"] == 1.0
    assert out["box_source"] == "data" and out["n_samples"] == 2000
    assert_json_booleans(out, "check")
    alone = lpvds("check", certified_model, "--json", "--samples", "2000")
    out = json.loads(alone.stdout)
    assert alone.returncode == 0 and out["box_source"] == "recorded" and out["n_samples"] == 2000
    assert "sampled in the bounding box of the training data (recorded in the model file)" in alone.stderr


def test_check_refuses_zero_samples(certified_model, capsys):
    from lpvds.cli import main
    assert main(["check", str(certified_model), "--samples", "0"]) == 2
    assert "--samples 0: at least 1" in capsys.readouterr().err


def test_check_of_a_model_without_a_recorded_box_samples_its_mixture_box(work, small_demos):
    """The learner records the sampling box (the training data's bounding box), from Python too; a
    model file without one (an older lpvds) gets the box of its own mixtures (and says so) instead
    of a certificate on 0 sampled states."""
    from lpvds.certificate import check, mixture_box
    from lpvds.learner import LPVDS
    est = LPVDS(n_components=2, check_samples=500, speed=False).fit(np.concatenate(small_demos.x),
                                                                     np.concatenate(small_demos.x_dot))
    path = work / "py.npz"
    est.model_.save(path)
    r = lpvds("check", path, "--samples", "3000", "--json")
    X = np.concatenate(small_demos.x)
    j = json.loads(r.stdout)
    assert r.returncode == 0 and j["box_source"] == "recorded", r.stdout + r.stderr
    np.testing.assert_allclose(np.array(j["box"]), np.array([X.min(0), X.max(0)]), rtol=1e-12)
    est.model_.provenance.pop("box")
    est.model_.save(path)
    r = lpvds("check", path, "--samples", "3000", "--json")   # the text on stderr, the JSON on stdout
    assert r.returncode == 0, r.stdout + r.stderr
    assert "3000 samples" in r.stderr and "sampled in the box of the model's own mixtures" in r.stderr
    j = json.loads(r.stdout)
    assert j["n_samples"] == 3000 and j["box_source"] == "mixtures" and j["vdot_sample_max"] is not None
    lo, hi = (np.array(b) for b in j["box"])
    # the box holds every component's mean ± 3σ and the target, and is the one the check samples in
    assert (lo <= est.model_.target).all() and (est.model_.target <= hi).all()
    X = np.concatenate(small_demos.x)
    assert (hi - lo > 0.5 * (X.max(0) - X.min(0))).all()   # a box of the data's size, not a point
    np.testing.assert_allclose(np.array(mixture_box(est.model_)), np.array([lo, hi]), rtol=1e-12)
    # and the sampled check is real: a field that pushes outwards off the data fails there
    arrays = dict(np.load(path))
    arrays["s0.A"] = arrays["s0.A"] + 3.0 * np.eye(arrays["s0.A"].shape[-1])
    np.savez(path, **arrays)
    bad = lpvds("check", path, "--samples", "3000", "--json")
    out = json.loads(bad.stdout)
    assert bad.returncode == 3 and out["certified"] is False and out["box_source"] == "mixtures"
    assert any("sampled states" in f for f in out["failures"]), out["failures"]
    assert not check(est.model_.__class__.load(path), None, n_samples=3000, box=mixture_box(est.model_)).certified


@pytest.mark.skipif(not HAS_RUNTIME, reason="simulate needs the runtime extra")
def test_simulate_refuses_an_uncertified_model_unless_allowed(work, lstsq_model, certified_model, capsys):
    ls, _ = lstsq_model
    rrd = work / "lstsq.rrd"
    r = sh(UNCERTIFIED[1], work)
    assert r.returncode == 3 and r.stdout == "" and not rrd.exists()
    assert r.stderr.startswith("lpvds simulate: refused: lstsq.npz is NOT certified (learned with --method lstsq)")
    assert "--allow-uncertified" in r.stderr and "Traceback" not in r.stderr
    ok = sh(UNCERTIFIED[2], work)
    assert ok.returncode == 0, ok.stderr
    assert ok.stderr.startswith("lpvds simulate: warning: lstsq.npz is NOT certified") and rrd.is_file()
    from lpvds.cli import main
    capsys.readouterr()
    assert main(["simulate", str(ls), "--seconds", "0.2", "--rrd", str(work / "ls2.rrd"), "--json",
                 "--allow-uncertified"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["certified"] is False and isinstance(out["converged"], bool)
    assert_json_booleans(out, "simulate")
    # a model that was certified once and then edited fails its re-check: refused as well
    tampered = work / "tampered.npz"
    arrays = dict(np.load(certified_model))
    arrays["s0.A"] = np.abs(arrays["s0.A"]) + 1.0
    np.savez(tampered, **arrays)
    assert main(["simulate", str(tampered), "--seconds", "0.2", "--rrd", str(work / "t.rrd")]) == 3
    assert not (work / "t.rrd").exists()
    good = lpvds("simulate", certified_model, "--seconds", "0.2", "--rrd", work / "m.rrd", "--json")
    assert good.returncode == 0, good.stderr
    out = json.loads(good.stdout)
    assert out["certified"] is True and out["converged"] is False and "warning" not in good.stderr


# -- lpvds examples -------------------------------------------------------------------------------
def _shipped() -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in OPENBOX.parent.iterdir()
            if p.is_file() and p.suffix not in (".py", ".pyc") and not p.name.startswith(".")}


def test_examples_listed_and_copied(tmp_path, work, capsys):
    """`lpvds examples .` ran as a process (the fixture `work`); listing, refusing to overwrite and
    --force in this process."""
    assert {n: (work / n).read_bytes() for n in _shipped()} == _shipped()
    from lpvds.cli import main
    assert main(["examples"]) == 0 and sorted(capsys.readouterr().out.split()) == sorted(_shipped())
    dest = tmp_path / "ex" / "deeper"
    assert main(["examples", str(dest)]) == 0
    assert f"lpvds learn {dest / 'openbox.npz'} --out model.npz" in capsys.readouterr().out
    assert {p.name: p.read_bytes() for p in dest.iterdir()} == _shipped()
    assert main(["examples", str(dest)]) == 2
    err = capsys.readouterr().err
    assert "--force" in err and "NOTICE.md" in err
    assert main(["examples", str(dest), "--force"]) == 0
    (tmp_path / "file").write_text("x")
    assert main(["examples", str(tmp_path / "file")]) == 2


@pytest.mark.slow

def test_examples_from_the_built_wheel(tmp_path):
    """An installed wheel reaches the example files: the wheel's own lpvds (unpacked, nothing of
    the checkout on the path) copies them out."""
    src = tmp_path / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "*.rrd")
    for name in ("lpvds", "coordinator", "subsystem_worker", "runtime", "transport", "deploy"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    pip = [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-w", str(tmp_path / "dist"), "-q"]
    b = subprocess.run(pip, capture_output=True, text=True, timeout=300)
    if b.returncode != 0:   # no index reachable for an isolated build
        b = subprocess.run([*pip, "--no-build-isolation"], capture_output=True, text=True, timeout=300)
    assert b.returncode == 0, b.stdout + b.stderr
    (whl,) = (tmp_path / "dist").glob("*.whl")
    site = tmp_path / "site"
    zipfile.ZipFile(whl).extractall(site)
    env = dict(ENV, PYTHONPATH=str(site))
    code = "import sys, lpvds; from lpvds.cli import main; print(lpvds.__file__); sys.exit(main(sys.argv[1:]))"
    r = subprocess.run([sys.executable, "-c", code, "examples", "copied"], capture_output=True, text=True,
                       env=env, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[0].startswith(str(site)), r.stdout   # the wheel's lpvds, not the checkout's
    assert {p.name: p.read_bytes() for p in (tmp_path / "copied").iterdir()} == _shipped()
