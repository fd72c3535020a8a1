"""``lpvds bench``: compositional vs monolithic vs least squares, by state dimension."""

from __future__ import annotations

import json
from pathlib import Path


from lpvds import extras
from lpvds.atomic import write_atomic
from lpvds.errors import LPVDSError
from lpvds.cli.common import (EXIT_OK, say)


def cmd_bench(args) -> int:
    """``lpvds bench``: benchmark rows by n (or by file), a table, optionally JSON and PNG; the exit code."""
    if args.png:
        extras.require("bench --png", "runtime", ("matplotlib",))
    from lpvds import benchmark
    if args.compare:
        print(benchmark.compare(*args.compare))
        return EXIT_OK
    from lpvds.data import load_demos
    from lpvds.examples import OPENBOX
    tasks = [load_demos(p) for p in (args.data or [OPENBOX])]
    if args.data and args.n is None:   # by file: each data set at its own n
        sets = [(Path(p).stem, d) for p, d in zip(args.data, tasks)]
    else:                              # by dimension: the 7-D tasks stacked into arms
        spec = args.n or "7,14,28"
        try:
            ns = [int(v) for v in spec.split(",")]
        except ValueError:
            raise LPVDSError(f"--n takes comma-separated dimensions, e.g. 7,14,28,56, not {spec!r}") from None
        odd = [f"{p} ({d.n}-D)" for p, d in zip(args.data or [OPENBOX], tasks) if d.n != 7]
        if odd:
            raise LPVDSError(f"--n stacks 7-joint tasks into arms; {', '.join(odd)} is not one "
                             f"(without --n, each --data file gives rows at its own n)")
        try:
            sets = [(Path(tasks[0].source).stem if n == 7 else f"{n // 7} arms", benchmark.dataset(tasks, n))
                    for n in ns]
        except ValueError as e:
            raise LPVDSError(f"--n {spec}: {e}") from None
    extra = tuple(v for v in args.layouts.split(",") if v and v != "per-arm")
    rows = []
    for name, demos in sets:
        n = demos.n
        for method in args.methods.split(","):
            if method == "monolithic" and n > args.max_monolithic_n:
                say(args, f"n = {n}: monolithic skipped (above --max-monolithic-n {args.max_monolithic_n}; "
                           f"it grows like n^3.7)")
                continue
            for layout in benchmark.layouts_for(n, extra) if method == "compositional" else ["monolithic"]:
                say(args, f"{name}, n = {n}: {method} {getattr(layout, 'name', layout)} ...")
                rows.append(benchmark.run_row(demos, name, layout, method))
                print(benchmark.table(rows[-1:]).splitlines()[-1] if len(rows) > 1 else benchmark.table(rows),
                      flush=True)
    exps = benchmark.fitted_exponents(rows)
    print("\n" + benchmark.table(rows))
    if exps:
        print("time ∝ n^k: " + ", ".join(f"{m} k = {k:.2f}" for m, k in exps.items()))
    if args.json:
        write_atomic(args.json, json.dumps({"rows": rows, "exponents": exps}, indent=1))
        print(f"rows written to {args.json}")
    if args.png:
        print(f"plot written to {benchmark.plot(rows, args.png)}")
    return EXIT_OK


def register(sub) -> None:
    """Add ``bench`` and its flags to the subparsers ``sub``."""
    bp = sub.add_parser("bench", help="compositional vs monolithic vs least squares, by state dimension")
    bp.add_argument("--n", help="dimensions, multiples of 7: the --data tasks (7-joint) stacked into arms, e.g. "
                                "7,14,28,56 (default 7,14,28; with --data and no --n, each file at its own n)")
    bp.add_argument("--data", type=Path, action="append",
                    help="demonstrations (repeatable): without --n, rows for each file at its own n (e.g. a "
                         "Baxter or G1 set of `lpvds demos`); with --n, the tasks the stacked arms perform "
                         "(default: the built-in example)")
    bp.add_argument("--methods", default="compositional,monolithic,lstsq")
    bp.add_argument("--layouts", default="per-arm,auto",
                    help="compositional layouts besides per-joint (up to 7 coordinates) and per-arm (a multiple "
                         "of 7 above), e.g. per-arm,auto,per-joint")
    bp.add_argument("--max-monolithic-n", type=int, default=28, help="skip the monolithic method above this n")
    bp.add_argument("--json", type=Path, help="save the rows ({\"rows\": [...]})")
    bp.add_argument("--png", type=Path, help="log-log plot of time vs n with fitted exponents")
    bp.add_argument("--compare", type=Path, nargs=2, metavar=("A", "B"), help="compare two saved runs")
    bp.add_argument("--quiet", action="store_true")
    bp.set_defaults(run=cmd_bench)
