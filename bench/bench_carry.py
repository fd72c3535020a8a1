"""Baxter carry: does the learned DS keep the hands' grip? One row per coordinates × layout.

    python bench/bench_carry.py [--demos 6] [--seed 0] [--dir DIR] [--modes plan,reactive]
                                [--joints auto,per-arm,monolithic] [--grasp auto,monolithic]

For each coordinate system (``joints``: all 14; ``grasp``: the joints the grasp leaves free, the other
left joints following from it, see lpvds.chain) the data come from ``lpvds demos carry --robot baxter
[--coordinates grasp]`` and every model from ``lpvds learn DATA --layout L --json``; the drift is what
``lpvds simulate MODEL --data DATA --start k --json [--mode reactive]`` reports, from every demo start.

Columns: cert (certified and proved exactly), fit (relative velocity error of σf / of f alone, in the
model's coordinates), /mono (fit over the same coordinates' monolithic fit), DTW× (the DS rollout on all
14 joints, from each demo start, against its demo: mean DTW / the demos' median pairwise DTW),
rollout mm / ° (the DS rollout's drift of the hands' relative pose, worst start), MODE mm / ° (the
executed run's in that mode, worst start), conv (starts converged), layout (owns ← reads, joints
numbered from 1 in the model's coordinates). The default layout of the grasp's data is monolithic.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from results import record  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lpvds.data import load_demos  # noqa: E402
from lpvds.layout import coordinate_runs  # noqa: E402
from lpvds.metrics import dtw_distance  # noqa: E402
from lpvds.model import Model  # noqa: E402


def lpvds(*args, cwd) -> dict:
    """Run ``lpvds ARGS --json`` (this interpreter's package); its JSON line."""
    r = subprocess.run([sys.executable, "-m", "lpvds.cli", *map(str, args), "--json"], capture_output=True, text=True,
                       cwd=cwd, timeout=900)
    if r.returncode not in (0, 3):
        raise SystemExit(f"lpvds {' '.join(map(str, args))} failed ({r.returncode}):\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def field_on_joints(model):
    """(f on all 14 joints, start map z → q, the joints' target) for a model in either coordinates."""
    spec = (model.provenance or {}).get("chain")
    if spec is None:
        return model.f, (lambda z: np.asarray(z, float)), np.asarray(model.target)
    from lpvds.chain import ChainSpec
    from lpvds.runtime.chain import ClosedChain
    chain = ClosedChain(ChainSpec.from_dict(spec))
    return chain.field(model.f, chain.robot.v_max), chain.start_joints, chain.q_target


def dtw_ratio(model, demos, joints: list[np.ndarray]) -> float:
    """Mean DTW of the DS rollout on every joint from each demo start against that demo's joints, over the
    median pairwise DTW of the demos' joints."""
    from lpvds.runtime.simulation import plan_trajectory
    f, start, target = field_on_joints(model)
    dtws = [dtw_distance(plan_trajectory(f, start(x[0]), target, 60.0, 0.01), q) for x, q in zip(demos.x, joints)]
    pair = float(np.median([dtw_distance(joints[a], joints[b]) for a in range(len(joints))
                            for b in range(a + 1, len(joints))]))
    return float(np.mean(dtws)) / pair


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dir", type=Path, default=None, help="where the data and models go (default: a temporary folder)")
    ap.add_argument("--modes", default="plan,reactive")
    ap.add_argument("--joints", default="auto,per-arm,monolithic", help="layouts on all 14 joints ('' for none)")
    ap.add_argument("--grasp", default="auto,monolithic", help="layouts in the grasp's coordinates ('' for none)")
    args = ap.parse_args(argv)
    folder = args.dir or Path(tempfile.mkdtemp(prefix="bench-carry-"))
    folder.mkdir(parents=True, exist_ok=True)
    modes = [m for m in args.modes.split(",") if m]
    rows = []
    t0 = time.perf_counter()
    for coords, layouts in (("joints", args.joints), ("grasp", args.grasp)):
        layouts = [x for x in layouts.split(",") if x]
        if not layouts:
            continue
        data = folder / f"carry-{coords}.npz"
        lpvds("demos", "carry", "--robot", "baxter", "--coordinates", coords, "--demos", args.demos, "--seed", args.seed,
              "--out", data, cwd=folder)
        demos = load_demos(data)
        joints = list(demos.joints) if demos.chain is not None else list(demos.x)
        mono_fit = None
        for layout in sorted(layouts, key=lambda x: x != "monolithic"):   # monolithic first: the /mono column
            out = folder / f"m-{coords}-{layout}.npz"
            learned = lpvds("learn", data, "--layout", layout, "--out", out, cwd=folder)
            if layout == "monolithic":
                mono_fit = learned["fit_rel_error"]
            model = Model.load(out)
            row = {"coordinates": coords, "layout": layout, "n": learned["n"],
                   "certified": bool(learned["certified"] and learned["exact"]),
                   "fit": learned["fit_rel_error"], "fit_f": learned["fit_rel_error_lpv"],
                   "mono": learned["fit_rel_error"] / mono_fit if mono_fit else float("nan"),
                   "dtw_ratio": dtw_ratio(model, demos, joints),
                   "subsystems": [(s["owns"], s["reads"]) for s in learned["subsystems"]], "runs": {}}
            for mode in modes:
                sims = [lpvds("simulate", out, "--data", data, "--start", k, "--mode", mode, cwd=folder)
                        for k in range(demos.n_demos)]
                row["runs"][mode] = {"mm": max(s["relative_drift_mm"] for s in sims),
                                     "deg": max(s["relative_drift_deg"] for s in sims),
                                     "plan_mm": max(s["plan_relative_drift_mm"] for s in sims),
                                     "plan_deg": max(s["plan_relative_drift_deg"] for s in sims),
                                     "converged": sum(bool(s["converged"]) for s in sims), "starts": len(sims),
                                     "per_start_mm": [s["relative_drift_mm"] for s in sims]}
            rows.append(row)
            print(f"  {coords} {layout}: done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    head = f"{'coords':<7} {'layout':<11} {'n':>2} {'cert':>4} {'fit σf/f':>13} {'/mono':>5} {'DTW×':>5} {'rollout mm/°':>12}"
    head += "".join(f" {m + ' mm/°':>16} {'conv':>4}" for m in modes) + "  layout"
    print(head)
    print("-" * len(head))
    table = [head, "-" * len(head)]
    for r in rows:
        plan = r["runs"][modes[0]] if modes else None
        line = (f"{r['coordinates']:<7} {r['layout']:<11} {r['n']:>2} {'yes' if r['certified'] else 'NO':>4} "
                f"{r['fit']:>6.3f}/{r['fit_f']:<6.3f} {r['mono']:>5.2f} {r['dtw_ratio']:>5.2f} "
                + (f"{plan['plan_mm']:>6.2f}/{plan['plan_deg']:<5.2f}" if plan else f"{'':>12}"))
        for m in modes:
            run = r["runs"][m]
            line += f" {run['mm']:>8.2f}/{run['deg']:<7.2f} {run['converged']}/{run['starts']}"
        line += "  " + "; ".join(f"{coordinate_runs(o)}←{coordinate_runs(rd) if rd else '∅'}" for o, rd in r["subsystems"])
        print(line)
        table.append(line)
    record(f"Baxter carry ({args.demos} demos, seed {args.seed})", table)
    (folder / "bench_carry.json").write_text(json.dumps(rows, indent=1) + "\n")
    print(f"\n{args.demos} demos, seed {args.seed}; data, models and bench_carry.json in {folder} "
          f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
