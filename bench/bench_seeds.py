"""Multi-limb demos on other seeds: does every start of a user's motion run? One row per seed and mode.

    python bench/bench_seeds.py [--task reach|carry] [--coordinates joints|grasp] [--seeds 1,2,3]
                                [--demos 6] [--layout auto] [--k-max K] [--modes plan,reactive] [--dir DIR]
                                [--json FILE]

For each seed, as a user types them: ``lpvds demos TASK --robot R --seed S --out DATA`` (R: g1 for reach,
baxter for carry), ``lpvds learn DATA --out MODEL --layout L --json`` and, from every demo start k,
``lpvds simulate MODEL --data DATA --start k --mode M --json``.

Columns: cert (certified and proved exactly), fit (relative velocity error of σf / of f alone), past demos
(the rollouts' largest excursion past the demonstrated range, data units, learn's ``rollouts``), warned (the
starts learn says leave the joint limits or, in a grasp's coordinates, fail the grasp), then per mode: conv (starts converged / starts), refused (simulate
exit 2: the plan leaves the joint limits), t s (simulated time to converge, fastest-slowest start), drift
(the worst change of the hands' relative pose, two-arm robots, or of the feet's, legged ones: mm / °).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from results import record  # noqa: E402
ROBOT = {"reach": "g1", "carry": "baxter"}


def lpvds(*args, cwd) -> subprocess.CompletedProcess:
    """``lpvds ARGS`` with this interpreter's package, run in cwd."""
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=1200)


def last_json(r: subprocess.CompletedProcess) -> dict:
    return json.loads(r.stdout.strip().splitlines()[-1])


def drift(out: dict) -> tuple[float, float] | None:
    """(mm, °) of the hands' relative pose, else of the feet, from simulate's JSON; None without either."""
    for key in ("relative_drift", "feet_drift"):
        if f"{key}_mm" in out:
            return out[f"{key}_mm"], out[f"{key}_deg"]
    return None


def run_seed(task: str, seed: int, args, folder: Path) -> dict:
    """One seed: demos, learn, simulate from every start in every mode; the row's figures."""
    data, model = f"{task}-{seed}.npz", f"{task}-{seed}-model.npz"
    extra = ["--coordinates", args.coordinates] if args.coordinates != "joints" else []
    r = lpvds("demos", task, "--robot", ROBOT[task], "--seed", seed, "--demos", args.demos, "--out", data, *extra,
              cwd=folder)
    if r.returncode:
        raise SystemExit(f"lpvds demos failed ({r.returncode}):\n{r.stderr[-2000:]}")
    k_max = ["--k-max", args.k_max] if args.k_max is not None else []
    r = lpvds("learn", data, "--out", model, "--layout", args.layout, *k_max, "--json", cwd=folder)
    if r.returncode not in (0, 3):
        raise SystemExit(f"lpvds learn failed ({r.returncode}):\n{r.stderr[-2000:]}")
    learned = last_json(r)
    checked = learned.get("rollouts") or {}
    row = {"seed": seed, "certified": bool(learned["certified"] and learned["exact"]),
           "fit": learned["fit_rel_error"], "fit_f": learned["fit_rel_error_lpv"],
           "past_demos": max(checked.get("beyond_demos") or [float("nan")]),
           "warned": sorted(set(checked.get("leave_limits", [])) | set(checked.get("grasp_fails", []))),
           "modes": {}}
    for mode in args.modes:
        runs = []
        for k in range(args.demos):
            s = lpvds("simulate", model, "--data", data, "--start", k, "--mode", mode, "--json", cwd=folder)
            if s.returncode == 2:
                runs.append({"start": k, "refused": True, "why": s.stderr.strip().splitlines()[-1][-300:]})
                continue
            if s.returncode:
                raise SystemExit(f"lpvds simulate --start {k} --mode {mode} failed ({s.returncode}):\n{s.stderr[-2000:]}")
            out = last_json(s)
            runs.append({"start": k, "refused": False, "converged": bool(out["converged"]),
                         "sim_seconds": out["sim_seconds"], "drift": drift(out)})
        row["modes"][mode] = runs
    return row


def mode_cells(runs: list[dict]) -> str:
    ran = [r for r in runs if not r["refused"]]
    conv = [r for r in ran if r["converged"]]
    t = f"{min(r['sim_seconds'] for r in conv):.2f}-{max(r['sim_seconds'] for r in conv):.2f}" if conv else "-"
    drifts = [r["drift"] for r in ran if r["drift"] is not None]
    d = f"{max(x[0] for x in drifts):.1f} / {max(x[1] for x in drifts):.2f}" if drifts else "-"
    return f"{len(conv)}/{len(runs)} | {len(runs) - len(ran)} | {t} | {d}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", choices=sorted(ROBOT), default="reach")
    ap.add_argument("--coordinates", choices=("joints", "grasp"), default="joints")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--demos", type=int, default=6)
    ap.add_argument("--layout", default="auto")
    ap.add_argument("--k-max", type=int, default=None, help="learn's --k-max (default: learn's own)")
    ap.add_argument("--modes", default="plan,reactive")
    ap.add_argument("--dir", type=Path, default=None, help="where the data and models go (default: a temporary folder)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows, every start's figures, here")
    args = ap.parse_args(argv)
    args.modes = [m for m in args.modes.split(",") if m]
    seeds = [int(s) for s in args.seeds.split(",") if s]
    folder = args.dir or Path(tempfile.mkdtemp(prefix="bench-seeds-"))
    folder.mkdir(parents=True, exist_ok=True)
    head = " | ".join(f"{m}: conv | refused | t s | drift mm / °" for m in args.modes)
    print(f"{args.task} on {ROBOT[args.task]} ({args.coordinates}), --layout {args.layout}, {args.demos} demos; "
          f"data and models in {folder}")
    table = [f"| seed | cert | fit σf / f | past demos | warned | {head} |", "|" + "---|" * (5 + 4 * len(args.modes))]
    print("\n".join(table))
    rows = []
    for seed in seeds:
        row = run_seed(args.task, seed, args, folder)
        rows.append(row)
        cells = " | ".join(mode_cells(row["modes"][m]) for m in args.modes)
        table.append(f"| {seed} | {'yes' if row['certified'] else 'NO'} | {row['fit']:.4f} / {row['fit_f']:.4f} | "
                     f"{row['past_demos']:.3f} | {','.join(map(str, row['warned'])) or '-'} | {cells} |")
        print(table[-1], flush=True)
    record(f"{args.task} on {ROBOT[args.task]}, other seeds ({args.coordinates}, --layout {args.layout})", table)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
