"""Synthetic LASA-format handwriting files, for tests and for trying bench/bench_lasa.py without
the (non-redistributable) LASA data set.

    python tests/lasa_synthetic.py DIR [--shapes Arc,Ess,Hook]

Each file has the structure of a LASA ``.mat`` (``scipy.io.loadmat(path, simplify_cells=True)``
gives ``dt`` and ``demos``, 7 structs with ``pos`` (2, 1000) [mm], ``vel`` [mm/s], ``acc``
[mm/s²], ``t`` (1, 1000) [s] and ``dt`` [s]): 7 demos of one smooth curved motion ending at the
origin at rest. A demo follows p(s) = (1 − s)·p0 + a·sin(kπs)·m(s) along its path parameter s,
timed by the minimum-jerk profile s(τ) = 10τ³ − 15τ⁴ + 6τ⁵, τ = t / T; the demos differ in start
p0, bend a and duration T.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

T_SAMPLES = 1000
N_DEMOS = 7

# name: (start [mm], k half-waves, bend [mm], duration [s]); the bend is along the normal of the
# straight line from start to origin, growing towards the start ("Hook") or constant ("Arc", "Ess").
SHAPES = {
    "Arc": (np.array([-40.0, 5.0]), 1, 14.0, 4.0),
    "Ess": (np.array([-35.0, -30.0]), 2, 10.0, 4.5),
    "Hook": (np.array([5.0, 40.0]), 1, -12.0, 3.5),
}


def shape_demos(name: str, *, n_demos: int = N_DEMOS, samples: int = T_SAMPLES, seed: int = 0) -> list[dict]:
    """The demos of one synthetic shape as LASA structs (dicts of arrays, LASA's orientation)."""
    if name not in SHAPES:
        raise ValueError(f"unknown synthetic shape {name!r} (known: {', '.join(SHAPES)})")
    p0, k, bend, duration = SHAPES[name]
    rng = np.random.default_rng([seed, sum(map(ord, name))])
    out = []
    for _ in range(n_demos):
        start = p0 + rng.normal(scale=2.0, size=2)
        a = bend * (1.0 + rng.normal(scale=0.12))
        T = duration * (1.0 + rng.normal(scale=0.08))
        t = np.linspace(0.0, T, samples)
        tau = t / T
        s = 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5
        ds = (30 * tau ** 2 - 60 * tau ** 3 + 30 * tau ** 4) / T
        normal = np.array([-start[1], start[0]]) / np.linalg.norm(start)
        weight = (1.0 - s) if name == "Hook" else np.ones_like(s)
        dweight = -np.ones_like(s) if name == "Hook" else np.zeros_like(s)
        wave, dwave = np.sin(k * np.pi * s), k * np.pi * np.cos(k * np.pi * s)
        pos = (1 - s)[:, None] * start + (a * wave * weight)[:, None] * normal
        dpos_ds = -start + (a * (dwave * weight + wave * dweight))[:, None] * normal
        vel = dpos_ds * ds[:, None]
        pos[-1], vel[-1] = 0.0, 0.0  # LASA: every demo ends exactly at the origin, at rest
        acc = np.gradient(vel, t, axis=0)
        out.append({"pos": pos.T, "vel": vel.T, "acc": acc.T, "t": t[None, :], "dt": float(t[1] - t[0])})
    return out


def write_shape(path, name: str, **kw) -> Path:
    """Write one synthetic shape as a LASA ``.mat`` file; returns its path."""
    import scipy.io

    demos = shape_demos(name, **kw)
    cells = np.empty((1, len(demos)), dtype=object)
    for i, d in enumerate(demos):
        cells[0, i] = d
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    scipy.io.savemat(path, {"dt": float(np.mean([d["dt"] for d in demos])), "demos": cells})
    return path


def write_folder(folder, names=tuple(SHAPES)) -> list[Path]:
    """Write ``NAME.mat`` for every name into ``folder``."""
    return [write_shape(Path(folder) / f"{name}.mat", name) for name in names]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--shapes", default=",".join(SHAPES), help=f"comma-separated, from {', '.join(SHAPES)}")
    args = ap.parse_args(argv)
    for p in write_folder(args.folder, [s.strip() for s in args.shapes.split(",") if s.strip()]):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
