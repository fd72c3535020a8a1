"""`lpvds check MODEL --exact` on the benchmark models: proved, method, seconds.

    python bench/bench_exact.py [--dir DIR] [--large default,per-joint] [--constructed] [--json FILE]

Learns (``lpvds learn ... --workers 0``, skipped when DIR already holds the model) the 7-D
built-in example per-joint, groups, auto and monolithic, stacks it to 28-D and 56-D
(``lpvds stack lpvds/examples/openbox.npz --arms 4|8``) and learns those with each layout of
``--large`` ("default": learn's own choice). ``--constructed`` adds a 56-D per-joint model built
to be certified (K = 6, random full-precision entries, not learned): the largest Theorem-2 LMIs
(56 × 56, 336 of them) without waiting for a 56-D per-joint learn.

Then runs ``lpvds check MODEL --exact --json --samples 1000`` on each and prints a table:
"exact s" is the exact proof's own time (``exact_s``, measured with time.perf_counter inside
the command), "check s" the whole command (interpreter start-up and the float check included),
"proofs" how many matrices the exact LDLᵀ / the exact congruence / the semidefinite LDLᵀ decided.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lpvds.examples import OPENBOX  # noqa: E402

SMALL = ["per-joint", "groups=[[0,1,2],[3,4],[5,6]]", "auto", "monolithic"]


def lpvds(*args, timeout=7200):
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout)


def _tag(layout: str) -> str:
    return layout.split("=")[0]


def learned(data: Path, layout: str, out: Path) -> Path:
    if not out.exists():
        args = ["learn", data, "--out", out, "--workers", "0", "--json"] + ([] if layout == "default" else
                                                                            ["--layout", layout])
        r = lpvds(*args)
        if r.returncode not in (0, 3):
            raise SystemExit(f"lpvds {' '.join(map(str, args))} failed:\n{r.stderr[-2000:]}")
    return out


def constructed_per_joint(n: int, path: Path, K: int = 6, seed: int = 0) -> Path:
    """A per-joint model on n coordinates that satisfies every LMI by construction: A_k = −a_k
    (a_k ∈ [1, 2]), P ∈ [1, 3], D = [[α I + εS, 0], [0, −1]] with α = 1/(2(n−1)), small B_k."""
    from lpvds.layout import per_joint
    from lpvds.mixture import Mixture
    from lpvds.model import Model, SubsystemModel
    from lpvds.preprocessing import Scaling
    rng = np.random.default_rng(seed)
    layout = per_joint(n)
    p = n - 1
    alpha = 1.0 / (2 * p)
    parts = []
    for _ in range(n):
        S = rng.standard_normal((p, p))
        D = np.zeros((n, n))
        D[:p, :p] = alpha * np.eye(p) + 1e-3 * alpha * (S + S.T) / np.sqrt(p)
        D[p, p] = -1.0
        P = np.array([[rng.uniform(1.0, 3.0)]])
        A = -rng.uniform(1.0, 2.0, (K, 1, 1))
        B = rng.standard_normal((K, 1, p)) * (0.005 / np.sqrt(p))
        mx = Mixture(np.full(K, 1.0 / K), rng.uniform(-1, 1, (K, 1)), np.abs(rng.uniform(1, 2, (K, 1, 1))))
        parts.append(SubsystemModel(mx, A, B, P, D))
    model = Model(Scaling(np.zeros(n), np.ones(n)), layout, parts, np.ones(n), 0.05,
                  provenance={"box": [[-1.0] * n, [1.0] * n]})
    model.save(path)
    return path


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", type=Path, default=Path("/tmp/lpvds-bench-exact"))
    ap.add_argument("--large", default="default", help="layouts for 28-D and 56-D, comma-separated")
    ap.add_argument("--sizes", default="28,56", help="stacked sizes (multiples of 7)")
    ap.add_argument("--constructed", action="store_true")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    args.dir.mkdir(parents=True, exist_ok=True)

    models = [(f"7-D {_tag(lay)}", learned(OPENBOX, lay, args.dir / f"m7-{_tag(lay)}.npz")) for lay in SMALL]
    for n in [int(s) for s in args.sizes.split(",") if s]:
        data = args.dir / f"d{n}.npz"
        if not data.exists():
            r = lpvds("stack", OPENBOX, "--arms", n // 7, "--out", data)
            assert r.returncode == 0, r.stderr
        for lay in args.large.split(","):
            models.append((f"{n}-D {lay}", learned(data, lay, args.dir / f"m{n}-{_tag(lay)}.npz")))
    if args.constructed:
        models.append(("56-D per-joint (constructed)", constructed_per_joint(56, args.dir / "m56-constructed.npz")))

    from lpvds.exact import prove
    from lpvds.model import Model
    rows = []
    for name, path in models:
        t0 = time.perf_counter()
        r = lpvds("check", path, "--exact", "--json", "--samples", "1000")
        wall = time.perf_counter() - t0
        out = json.loads(r.stdout)
        m = Model.load(path)
        res = prove(m)           # again in this process, for the matrix counts
        rows.append({"model": name, "layout": m.layout.name, "subsystems": len(m.parts),
                     "largest": max(s.n + s.p for s in m.layout.subsystems), "matrices": res.matrices,
                     "exit": r.returncode, "certified": out["certified"], "proved": out["exact"],
                     "method": out.get("exact_method"), "exact_s": out.get("exact_s"), "check_s": wall,
                     "proofs": res.proofs})
    table = [f"{'model':<30} {'N':>3} {'max':>4} {'LMIs+':>6} {'float':>6} {'proved':>6} {'method':>7} {'exact s':>8} "
             f"{'check s':>8}  proofs (ldl/congruence/semidefinite)"]
    for r in rows:
        pr = r["proofs"]
        table.append(f"{r['model']:<30} {r['subsystems']:>3} {r['largest']:>4} {r['matrices']:>6} {str(r['certified']):>6} "
              f"{str(r['proved']):>6} {r['method']:>7} {r['exact_s']:>8.3f} {r['check_s']:>8.2f}  "
              f"{pr['ldl']}/{pr['congruence']}/{pr['semidefinite']}")
    print("\n".join(table))
    sys.path.insert(0, str(ROOT / "bench"))
    from results import record
    record("exact proofs (bench_exact.py)", table)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows}, indent=1) + "\n")
    return 0 if all(r["proved"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
