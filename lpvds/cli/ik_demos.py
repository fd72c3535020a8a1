"""``lpvds ik-demos``: task-space pose recordings to Panda joint demonstrations."""

from __future__ import annotations

import sys
from pathlib import Path


from lpvds import extras
from lpvds.atomic import atomic_file
from lpvds.cli.common import numpy as np
from lpvds.cli.common import (EXIT_OK, say, to_json)


def cmd_ik_demos(args) -> int:
    """Task-space recordings (npz: ee_pos (D, T, 3) [m], ee_quat (D, T, 4) (w, x, y, z), t or dt)
    → Panda joint demonstrations (npz: q, dq, t, q_target, ee_pos, ee_quat), written atomically."""
    import warnings
    extras.require("ik-demos", "runtime", ("pinocchio",))
    from lpvds.runtime.ik import ik_demos
    from lpvds.runtime.robot import load_panda
    from lpvds.errors import DataError

    path = Path(args.poses)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            pos, quat = np.asarray(z["ee_pos"], float), np.asarray(z["ee_quat"], float)
            t = np.asarray(z["t"], float) if "t" in z.files else None
            dt = float(z["dt"]) if "dt" in z.files else None
    except KeyError as e:
        raise DataError(f"{path}: needs arrays ee_pos (D, T, 3) and ee_quat (D, T, 4); missing {e}") from None
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: not an npz of poses ({e})") from None
    if t is None:
        t = np.arange(pos.shape[1]) * (dt or 0.01)
    dt = float(np.median(np.diff(t)))
    robot = load_panda()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        q, reports = ik_demos(robot, pos, quat, dt=dt)
    for w in caught:
        print(f"ik-demos: {w.message}", file=sys.stderr)
    dq = np.gradient(q, dt, axis=1)
    dq[:, -1] = 0.0
    out = Path(args.out)
    with atomic_file(out) as fh:
        np.savez(fh, q=q, dq=dq, t=t, q_target=q[0, -1], ee_pos=pos, ee_quat=quat, dt=np.array(dt))
    rows = [{"demo": d, "fk_pos_err_max_m": r.fk_pos_err_max, "fk_rot_err_max_rad": r.fk_rot_err_max,
             "min_limit_margin_rad": r.min_limit_margin, "peak_speed_rad_s": r.peak_speed} for d, r in enumerate(reports)]
    say(args, f"{'demo':>4} {'FK pos err m':>12} {'FK rot err rad':>14} {'limit margin rad':>16} {'peak rad/s':>10}",
         *[f"{r['demo']:>4} {r['fk_pos_err_max_m']:>12.2e} {r['fk_rot_err_max_rad']:>14.2e} "
           f"{r['min_limit_margin_rad']:>16.3f} {r['peak_speed_rad_s']:>10.2f}" for r in rows],
         f"joint demonstrations written to {out}")
    if args.json:
        print(to_json({"demos": rows, "out": str(out), "q_target": q[0, -1]}))
    return EXIT_OK


def register(sub) -> None:
    """Add ``ik-demos`` and its flags to the subparsers ``sub``."""
    ip = sub.add_parser("ik-demos", help="task-space pose recordings -> Panda joint demonstrations (IK)")
    ip.add_argument("poses", type=Path, help="npz with ee_pos (D, T, 3) [m], ee_quat (D, T, 4) (w, x, y, z), t")
    ip.add_argument("--out", type=Path, required=True, help="joint demonstrations (.npz: q, dq, t, q_target)")
    ip.add_argument("--json", action="store_true")
    ip.add_argument("--quiet", action="store_true")
    ip.set_defaults(run=cmd_ik_demos)
