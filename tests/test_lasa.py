"""The 2-D benchmark (bench/bench_lasa.py) and `lpvds plot` in 2-D, on synthetic LASA-format files
(tests/lasa_synthetic.py; the LASA files themselves may not be redistributed).

The commands a user types (the README's) are run exactly as written, through bash, in a scratch
folder where ``bench`` and ``tests`` point at this repository and ``python``/``lpvds`` are this
environment's."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from lasa_synthetic import SHAPES, write_folder, write_shape

ROOT = Path(__file__).resolve().parents[1]

# the README's commands, as typed
MAKE_SYNTHETIC = "python tests/lasa_synthetic.py lasa-synthetic"
BENCH = "LPVDS_LASA_DIR=lasa-synthetic python bench/bench_lasa.py --json lasa.json"
LEARN = "lpvds learn lasa-synthetic/Ess.mat --out ess.npz"
PLOT = "lpvds plot ess.npz lasa-synthetic/Ess.mat --png ess.png"


def _bench_module():
    spec = importlib.util.spec_from_file_location("bench_lasa", ROOT / "bench" / "bench_lasa.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def sh(cmd: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
               TELEMETRY_ENABLED="false")
    env.pop("LPVDS_LASA_DIR", None)
    return subprocess.run(["bash", "-c", cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def assert_picture(path: Path, min_bytes: int = 20_000) -> np.ndarray:
    """The PNG exists, is not tiny, and is not blank: many non-white pixels, several distinct colours."""
    import matplotlib.image

    assert path.exists() and path.stat().st_size > min_bytes, path
    img = matplotlib.image.imread(path)[..., :3]
    assert img.shape[0] > 300 and img.shape[1] > 300
    ink = np.any(img < 0.9, axis=2).mean()
    assert 0.03 < ink < 0.9, f"{path}: {ink:.1%} of the pixels are not white"
    reds = ((img[..., 0] > 0.6) & (img[..., 1] < 0.4) & (img[..., 2] < 0.4)).mean()   # demonstrations
    blues = ((img[..., 2] > 0.5) & (img[..., 0] < 0.3)).mean()                        # rollouts
    assert reds > 1e-3 and blues > 1e-3, f"{path}: demos {reds:.2%} / rollouts {blues:.2%} of the pixels"
    return img


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A scratch folder with the synthetic shapes and `bench`, `tests` linked to this repository."""
    d = tmp_path_factory.mktemp("lasa")
    (d / "bench").symlink_to(ROOT / "bench")
    (d / "tests").symlink_to(ROOT / "tests")
    r = sh(MAKE_SYNTHETIC, d)
    assert r.returncode == 0, r.stderr
    return d


@pytest.fixture(scope="module")
def ess_model(work):
    r = sh(LEARN, work)
    assert r.returncode == 0, r.stdout + r.stderr
    return work / "ess.npz"


def test_synthetic_files_have_the_lasa_structure(work):
    for name in SHAPES:
        mat = scipy.io.loadmat(work / "lasa-synthetic" / f"{name}.mat", simplify_cells=True)
        assert float(mat["dt"]) > 0 and len(mat["demos"]) == 7
        for d in mat["demos"]:
            assert d["pos"].shape == d["vel"].shape == d["acc"].shape == (2, 1000) and d["t"].shape == (1000,)
            np.testing.assert_array_equal(d["pos"][:, -1], 0.0)
            np.testing.assert_array_equal(d["vel"][:, -1], 0.0)
            # the velocities are the derivative of the positions (finite differences agree)
            fd = np.gradient(d["pos"], d["t"], axis=1)
            assert np.abs(fd - d["vel"])[:, 1:-1].max() < 0.02 * np.abs(d["vel"]).max()
            assert abs(d["dt"] - (d["t"][1] - d["t"][0])) < 1e-12


def test_bench_lasa_table_and_plots(work):
    r = sh(BENCH, work, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    header = next(i for i, s in enumerate(lines) if s.startswith("shape"))
    for col in ("fit", "vel RMSE", "path RMSE", "DTW", "learn s", "cert"):
        assert col in lines[header]
    for name in SHAPES:
        for method in ("default", "monolithic"):
            row = [s for s in lines if s.split()[:2] == [name, method]]
            assert len(row) == 1, r.stdout
            assert " yes " in row[0], row[0]        # certified
            assert " 100% " in row[0], row[0]       # every rollout converged
        assert_picture(work / "lasa-bench" / f"{name}.png")
    assert sum(s.startswith("mean of 3") for s in lines) == 2
    rows = json.loads((work / "lasa.json").read_text())["rows"]
    assert len(rows) == 2 * len(SHAPES)
    for row in rows:
        assert row["certified"] and row["converged"] == 1.0
        assert 0 <= row["fit"] < 1 and row["vel_rmse"] > 0 and row["path_rmse"] > 0 and row["dtw"] > 0
        assert row["layout"] == ("monolithic" if row["method"] == "monolithic" else row["layout"])
    assert {r["layout"] for r in rows if r["method"] == "monolithic"} == {"monolithic"}


def test_bench_lasa_without_files_says_where_to_put_them(tmp_path):
    r = sh(f"{sys.executable} {ROOT / 'bench' / 'bench_lasa.py'} --lasa no-such-folder --out plots", tmp_path)
    assert r.returncode == 2
    assert "LPVDS_LASA_DIR" in r.stderr and "no-such-folder" in r.stderr
    assert not (tmp_path / "plots").exists()
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "Angle.mat").write_text("not a mat file")
    r = sh(f"{sys.executable} {ROOT / 'bench' / 'bench_lasa.py'} --lasa junk --out plots", tmp_path)
    assert r.returncode == 1 and "Traceback" not in r.stdout + r.stderr
    assert "Angle" in r.stdout and "not loaded" in r.stdout and "missing 29 of the 30" in r.stdout
    assert not (tmp_path / "plots").exists()


def test_lasa_folder_order_and_missing_shapes(tmp_path, monkeypatch):
    bench = _bench_module()
    assert len(bench.LASA_SHAPES) == len(set(bench.LASA_SHAPES)) == 30
    data = tmp_path / "LASAHandwritingDataset" / "DataSet"
    for name in ("Sine", "Angle"):   # LASA names (synthetic contents), and one other file
        write_shape(data / f"{name}.mat", "Arc")
    write_shape(data / "Mine.mat", "Ess")
    folder, _ = bench.lasa_dir(data.parent)          # the repository's root works too
    assert folder == data
    files, missing = bench.shape_files(folder, None)
    assert [p.stem for p in files] == ["Angle", "Sine", "Mine"]
    assert len(missing) == 28 and "Angle" not in missing and "Zshape" in missing
    monkeypatch.setenv("LPVDS_LASA_DIR", str(data))
    assert bench.lasa_dir(None)[0] == data
    monkeypatch.delenv("LPVDS_LASA_DIR")
    monkeypatch.setattr(bench, "DEFAULT_DIRS", (tmp_path / "nothing", data))
    assert bench.lasa_dir(None)[0] == data


def test_lpvds_plot_2d_draws_streamlines(work, ess_model):
    r = sh(PLOT, work)
    assert r.returncode == 0, r.stdout + r.stderr
    assert_picture(work / "ess.png")


def test_streamlines_follow_the_field(work, ess_model):
    from matplotlib.figure import Figure

    from lpvds.data import load_demos
    from lpvds.evaluation import score_rollouts
    from lpvds.model import Model
    from lpvds.plotting import draw_field_2d

    model = Model.load(ess_model)
    demos = load_demos(work / "lasa-synthetic" / "Ess.mat")
    ax = Figure().subplots()
    drawn = draw_field_2d(ax, model, demos, score_rollouts(model, demos))
    # the grid covers every demo and the target with a margin
    allx = np.concatenate(demos.x)
    assert drawn.xs[0] < allx[:, 0].min() < allx[:, 0].max() < drawn.xs[-1]
    assert drawn.ys[0] < allx[:, 1].min() < allx[:, 1].max() < drawn.ys[-1]
    assert drawn.xs[0] < 0 < drawn.xs[-1] and drawn.ys[0] < 0 < drawn.ys[-1]
    # every streamline segment points along f at its midpoint
    seg = np.array(drawn.streamlines.lines.get_segments())
    assert len(seg) > 200
    step = seg[:, 1] - seg[:, 0]
    keep = np.linalg.norm(step, axis=1) > 1e-9
    mid = seg[keep].mean(axis=1)
    f = model.f(mid)
    cos = np.sum(step[keep] * f, axis=1) / (np.linalg.norm(step[keep], axis=1) * np.linalg.norm(f, axis=1))
    # where the field all but vanishes (at the target) its direction turns within a grid cell
    moving = np.linalg.norm(f, axis=1) > 0.02 * np.linalg.norm(f, axis=1).max()
    assert moving.mean() > 0.8 and np.mean(cos[moving] > 0.9) > 0.97, np.quantile(cos, [0.01, 0.05, 0.5])
    # the drawn field is the model's
    gx, gy = np.meshgrid(drawn.xs, drawn.ys)
    np.testing.assert_allclose(np.column_stack([drawn.u.ravel(), drawn.v.ravel()]),
                               model.f(np.column_stack([gx.ravel(), gy.ravel()])))
    assert len(drawn.demo_lines) == len(drawn.rollout_lines) == demos.n_demos == 7
    np.testing.assert_allclose(drawn.demo_lines[3].get_xydata(), demos.x[3])
    np.testing.assert_allclose(np.ravel(drawn.target.get_xydata()), model.target)
    assert ax.get_xlabel() == "x [mm]" and ax.get_ylabel() == "y [mm]"
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["streamlines of the DS", "demonstrations", "DS rollouts", "target"]


def test_streamline_plot_needs_2d(small_demos):
    from matplotlib.figure import Figure

    from lpvds import LPVDS
    from lpvds.plotting import draw_field_2d

    est = LPVDS(n_components=1, check_samples=10, speed=False).fit_demos(small_demos)
    with pytest.raises(ValueError, match="2-D"):
        draw_field_2d(Figure().subplots(), est.model_, small_demos)


def test_generator_refuses_unknown_shape(tmp_path):
    with pytest.raises(ValueError, match="Nope"):
        write_folder(tmp_path, ["Nope"])
    assert not list(tmp_path.iterdir())
