"""What the defaults choose on multi-limb joint demos, and whether it is as good as the special recipes.

    python bench/bench_defaults.py [--tasks reach,carry] [--seeds 0,1,2] [--modes plan,reactive] [--dir DIR]

For each task and seed, as a user types them: ``lpvds demos TASK --robot R --seed S --out DATA`` (reach on
the G1, carry on Baxter: joint demos, every joint), ``lpvds learn DATA --out MODEL --json`` (the defaults)
and ``lpvds learn DATA --layout monolithic --out MONO --json`` (one subsystem on every joint, the
reference); for two hands holding one object also ``lpvds simulate MODEL --data DATA --start k --mode M
--json`` from every demo start k.

Columns: the coordinates and layout the default chose, certified (and proved exactly), the fit (relative
velocity error of σf, in the coordinates learned) of the default and of monolithic and their ratio, for a
model in the grasp's coordinates also its fit on every joint (the free joints' velocities mapped onto the
followers' through the grasp, against the demos' joint velocities) and that ratio, learn seconds
(``learn_s``) of each; for carry, per mode the starts converged and the worst drift of the hands'
relative pose (mm / °).
The table is printed and written to bench/RESULTS.md ("defaults on multi-limb robots").
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from results import record  # noqa: E402

ROBOT = {"reach": "g1", "carry": "baxter"}


def lpvds(*args, cwd) -> dict:
    """``lpvds ARGS --json`` with this interpreter's package, run in cwd: its JSON (SystemExit on a failure)."""
    r = subprocess.run([sys.executable, "-m", "lpvds.cli", *map(str, args), "--json"], capture_output=True,
                       text=True, cwd=cwd, timeout=1800)
    if r.returncode:
        raise SystemExit(f"lpvds {' '.join(map(str, args))} failed ({r.returncode}):\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def fit_on_every_joint(model_path: Path, data_path: Path) -> float | None:
    """A grasp model's relative velocity error on every joint of its demos: Σ‖q̇ − q̇(q)‖² / Σ‖q̇‖², q̇(q) the
    joints' velocity that the model's ż at the free joints asks (the grasp held: ``ClosedChain.velocity``);
    None for a model learned on the joints."""
    import numpy as np

    from lpvds.chain import ChainSpec
    from lpvds.data import load_demos
    from lpvds.model import Model
    from lpvds.runtime.chain import ClosedChain
    model = Model.load(model_path)
    if not model.provenance.get("chain"):
        return None
    chain = ClosedChain(ChainSpec.from_dict(model.provenance["chain"]))
    demos = load_demos(data_path)
    Q, V = np.concatenate(demos.x), np.concatenate(demos.x_dot)
    Z_dot = model.f(Q[:, chain.free])
    P = np.array([chain.velocity(q, z, rate=0.0) for q, z in zip(Q, Z_dot)])
    return float(np.sum((V - P) ** 2) / np.sum(V ** 2))


def run(task: str, seed: int, modes: list[str], folder: Path) -> dict:
    """One task and seed: the default's and monolithic's learn, then (two hands) simulate from every start."""
    data = f"{task}-{seed}.npz"
    made = lpvds("demos", task, "--robot", ROBOT[task], "--seed", seed, "--out", data, cwd=folder)
    default = lpvds("learn", data, "--out", f"{task}-{seed}-default.npz", cwd=folder)
    mono = lpvds("learn", data, "--layout", "monolithic", "--out", f"{task}-{seed}-mono.npz", cwd=folder)
    row = {"task": task, "seed": seed, "coordinates": default["coordinates"], "layout": default["layout"],
           "certified": bool(default["certified"] and default["exact"]), "fit": default["fit_rel_error"],
           "fit_mono": mono["fit_rel_error"], "learn_s": default["learn_s"], "learn_s_mono": mono["learn_s"],
           "fit_joints": fit_on_every_joint(folder / f"{task}-{seed}-default.npz", folder / data), "modes": {}}
    if task == "carry":
        for mode in modes:
            runs = [lpvds("simulate", f"{task}-{seed}-default.npz", "--data", data, "--start", k, "--mode", mode,
                          cwd=folder) for k in range(made["demos"])]
            row["modes"][mode] = {"converged": sum(bool(r["converged"]) for r in runs), "starts": len(runs),
                                  "drift_mm": max(r["relative_drift_mm"] for r in runs),
                                  "drift_deg": max(r["relative_drift_deg"] for r in runs)}
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default="reach,carry")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--modes", default="plan,reactive")
    ap.add_argument("--dir", type=Path, default=None, help="where the data and models go (default: a temporary folder)")
    args = ap.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    modes = [m for m in args.modes.split(",") if m]
    folder = args.dir or Path(tempfile.mkdtemp(prefix="bench-defaults-"))
    folder.mkdir(parents=True, exist_ok=True)
    head = " | ".join(f"{m}: converged | drift mm / °" for m in modes)
    lines = [f"| data | seed | coordinates | layout | cert | fit default | fit monolithic | ratio | on every joint "
             f"(ratio) | learn s default / mono | {head} |", "|" + "---|" * (10 + 2 * len(modes))]
    print("\n".join(lines), flush=True)
    for task in tasks:
        for seed in (int(s) for s in args.seeds.split(",") if s):
            row = run(task, seed, modes, folder)
            sims = " | ".join(f"{r['converged']}/{r['starts']} | {r['drift_mm']:.2f} / {r['drift_deg']:.3f}"
                              for r in (row["modes"].get(m) for m in modes) if r) or " | ".join(["-"] * 2 * len(modes))
            joints = "-" if row["fit_joints"] is None else f"{row['fit_joints']:.4f} ({row['fit_joints'] / row['fit_mono']:.2f})"
            lines.append(f"| {ROBOT[task]} {task} | {seed} | {row['coordinates']} | {row['layout']} | "
                         f"{'yes' if row['certified'] else 'NO'} | {row['fit']:.4f} | {row['fit_mono']:.4f} | "
                         f"{row['fit'] / row['fit_mono']:.2f} | {joints} | "
                         f"{row['learn_s']:.1f} / {row['learn_s_mono']:.1f} | {sims} |")
            print(lines[-1], flush=True)
    record("defaults on multi-limb robots", lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
