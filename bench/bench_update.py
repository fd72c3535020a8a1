"""Teaching again: an update that adds one demonstration against a full learn on the same data.

    python bench/bench_update.py [--sets openbox,28,56] [--repeat 1]

For each data set the parent model is learned (defaults) from all demos but the last; the update adds
that one (``LPVDS.update``: the subsystems it touches solved again, the μ-LMI, the speed factor and the
check redone); the full learn starts from scratch on the same demos. On the stacks (4 and 8 Panda arms
side by side, 28-D and 56-D) the added demo moves arm 0 alone, the other arms resting at their targets:
one demonstration added to one arm. Times are in process (time.perf_counter, solver imports done
before), median of --repeat runs; "exact" is the rational-arithmetic proof of the updated model.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from results import record  # noqa: E402

from lpvds import LPVDS, load_demos  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402
from lpvds.exact import prove  # noqa: E402
from lpvds.subsystem import import_solvers  # noqa: E402
from lpvds.stacking import stack_arms  # noqa: E402


def split_last(demos):
    """(all demos but the last, the last alone) as two Demos."""
    head = replace(demos, x=demos.x[:-1], x_dot=demos.x_dot[:-1], t=demos.t[:-1], kept=tuple(demos.kept[:-1]))
    last = replace(demos, x=demos.x[-1:], x_dot=demos.x_dot[-1:], t=demos.t[-1:], kept=("new",))
    return head, last


def one_arm(demo, arms: int):
    """``demo`` (one stacked demo) with every arm but arm 0 resting at its target."""
    x, v = demo.x[0].copy(), demo.x_dot[0].copy()
    x[:, 7:] = demo.target[7:]
    v[:, 7:] = 0.0
    return replace(demo, x=(x,), x_dot=(v,))


def datasets(names):
    shared = ROOT.parent / "shared" / "data" / "panda_joint"
    tasks = [load_demos(p) for p in sorted(shared.glob("*.npz"))] or [load_demos(OPENBOX)]
    for name in names:
        if name == "openbox":
            head, last = split_last(load_demos(OPENBOX))
            yield "openbox 7-D", head, last
        else:
            arms = int(name) // 7
            head, last = split_last(stack_arms(tasks, arms))
            yield f"{arms} arms {7 * arms}-D", head, one_arm(last, arms)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", default="openbox,28,56")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    import_solvers()
    head_row = (f"{'data':<14} {'resolved':>9} {'full s':>7} {'update s':>8} {'x full':>6} {'fit full':>9} "
                f"{'fit upd.':>9} {'x full':>6} {'certified':>9} {'exact':>5}")
    rows = [head_row]
    print(head_row, flush=True)
    for name, head, new in datasets(args.sets.split(",")):
        parent = LPVDS().fit_demos(head).model_
        both = replace(head, x=head.x + new.x, x_dot=head.x_dot + new.x_dot, t=head.t + new.t,
                       kept=tuple(head.kept) + ("new",))
        full_s, upd_s = [], []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            full = LPVDS().fit_demos(both)
            full_s.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            upd = LPVDS(**LPVDS.settings_of(parent)).update(parent, new)
            upd_s.append(time.perf_counter() - t0)
        tf, tu = statistics.median(full_s), statistics.median(upd_s)
        proved = prove(upd.model_).proved
        N = len(upd.layout_.subsystems)
        row = (f"{name:<14} {f'{len(upd.resolved_subsystems_)}/{N}':>9} {tf:>7.2f} {tu:>8.2f} {tu / tf:>6.2f} "
               f"{full.fit_rel_error_:>9.4f} {upd.fit_rel_error_:>9.4f} {upd.fit_rel_error_ / full.fit_rel_error_:>6.3f} "
               f"{str(upd.certificate_.certified):>9} {str(proved):>5}")
        rows.append(row)
        print(row, flush=True)
        print("   update timings: " + ", ".join(f"{k} {getattr(upd.timings_, k):.2f}" for k in
                                                  ("data_s", "mixtures_s", "solves_s", "composition_s", "speed_s", "check_s")),
              flush=True)
    record("update (bench/bench_update.py)", rows)
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
