"""The default `lpvds learn` as a user types it, on one arm (7-D) and on four stacked arms (28-D):
wall time, learn time, rounds, fit, certificate (and the independent `lpvds check`), and the
longest silence between two output lines, as a terminal shows them.

    python bench/bench_scale.py [--dense] [--json FILE]

Each learn runs in a pseudo-terminal (stdout and stderr line-buffered, as at a prompt), from a
scratch folder laid out like the clone root, with the default flags:

    lpvds stack lpvds/examples/openbox.npz DATA/pouring.npz --arms 4 --out s28.npz
    lpvds learn s28.npz --out m28.npz
    lpvds learn lpvds/examples/openbox.npz --out m7.npz

(pouring.npz is /work/shared/data/panda_joint/pouring.npz; without it openbox is stacked alone).
"max gap" is the longest time between two lines of output, the start of the command included;
"in-round" counts the progress lines inside setups and rounds ("N/M subsystems done"), "still"
the "still working: STAGE" lines between them; "load" the 1-minute load average before and
after (the machine is shared). --dense adds the 28-D
learn with --layout per-joint (every joint reads the other 27; minutes: it shows the heartbeats
keeping busy workers in the job).

The coordinator's problems along the interconnection graph (lpvds.chordal):

    python bench/bench_scale.py --no-default --chain 28,56,112 [--independent 56,112,224] [--json FILE]

--chain N,...: chain-coupled stacks (`lpvds stack openbox.npz pouring.npz --arms N/7 --coupling 0.2`,
offset 2 s) learned in this process with auto's reads (lpvds.autolayout.propose_layout; two local
solver threads), the coordinator's LMIs in clique form (the default for a sparse graph). Per n:
the cliques; "auto s" (the layout proposal); certified (independent check and exact proof); the
coordinator's time per round in the learn (budget projection, prices, margin: RoundReport.coordinator_s,
median over rounds); the budget projection (one re-solve, median of 5) and the μ-LMI in the dense
n × n form and in clique form, on the learned supply rates (same inputs, same answers checked by
eigenvalues); the median worker solve; and the makespan = data + slowest mixture setup + Σ over
rounds (slowest solve + coordinator) + composition + check ("+auto": with the layout proposal). Exponents: least squares of log time
against log n over the n given (≥ 3 points). --raw-dense-up-to N also times the dense form with
Clarabel's own chordal decomposition off (what an n × n LMI costs without any decomposition).
--independent N,...: stacks with no coupling, per-arm layout: certified, makespan, exponent.
Any multiple of 7: with more arms than a task has demos (9 each), lpvds.stacking gives every
further group of 9 copies its own random orders and delays (224-D: 32 arms, 16 per task).
"""

from __future__ import annotations

import argparse
import json
import os
import pty
import re
import select
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LPVDS = Path(sys.executable).with_name("lpvds")
POURING = ROOT.parent / "shared" / "data" / "panda_joint" / "pouring.npz"
ENV = dict(os.environ, TELEMETRY_ENABLED="false")


def run_in_pty(argv, cwd, timeout=1800.0) -> tuple[int, list[tuple[float, str]], float]:
    """(exit status, [(seconds since start, line)], wall seconds) of argv run in a pseudo-terminal."""
    master, slave = pty.openpty()
    t0 = time.monotonic()
    proc = subprocess.Popen(argv, cwd=cwd, env=ENV, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave)
    os.close(slave)
    lines, buf = [], b""
    while True:
        ready, _, _ = select.select([master], [], [], 0.5)
        if ready:
            try:
                chunk = os.read(master, 65536)
            except OSError:   # the child closed the terminal
                chunk = b""
            if not chunk:
                break
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                lines.append((time.monotonic() - t0, line.decode(errors="replace").rstrip("\r")))
        if time.monotonic() - t0 > timeout:
            proc.kill()
            break
    rc = proc.wait()
    os.close(master)
    return rc, lines, time.monotonic() - t0


def measure(label: str, argv: list[str], cwd: Path, data: str, model: str) -> dict:
    load0 = os.getloadavg()[0]
    rc, lines, wall = run_in_pty(argv, cwd)
    load1 = os.getloadavg()[0]
    text = "\n".join(line for _, line in lines)
    times = [0.0] + [t for t, _ in lines] + [wall]
    gap_at = max(range(1, len(times)), key=lambda k: times[k] - times[k - 1])
    find = lambda pattern, cast=float: (cast(m.group(1)) if (m := re.search(pattern, text)) else None)  # noqa: E731
    progress = sum(1 for _, line in lines if "subsystems done after" in line)
    still = sum(1 for _, line in lines if line.startswith("  still working: "))
    check = subprocess.run([str(LPVDS), "check", model, data, "--json"], cwd=cwd, env=ENV, capture_output=True,
                           text=True, timeout=600) if rc in (0, 3) else None
    return {"run": label, "command": " ".join(["lpvds", *argv[1:]]), "exit": rc, "wall_s": wall,
            "learn_s": find(r"\(learn ([0-9.]+) s"), "rounds": find(r"(\d+) rounds\)", int),
            "layout": find(r"\(compositional, ([^,]+),", str), "fit": find(r"fit relative error ([0-9.]+)"),
            "certified": "\ncertified: margin" in "\n" + text,
            "check_certified": bool(check and check.returncode == 0 and json.loads(check.stdout)["certified"]),
            "max_gap_s": times[gap_at] - times[gap_at - 1],
            "max_gap_before": lines[gap_at - 1][1][:90] if gap_at - 1 < len(lines) else "(exit)",
            "progress_lines": progress, "still_working_lines": still, "lines": len(lines), "load_before": load0, "load_after": load1}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dense", action="store_true", help="also the 28-D learn with --layout per-joint (minutes)")
    ap.add_argument("--json", type=Path, help="write the rows here")
    ap.add_argument("--no-default", action="store_true", help="skip the default learns in a terminal")
    ap.add_argument("--chain", default="", help="chain-coupled stacks at these n, e.g. 28,56,112")
    ap.add_argument("--independent", default="", help="independent stacks at these n (per-arm), e.g. 28,56,112")
    ap.add_argument("--raw-dense-up-to", type=int, default=0, metavar="N",
                    help="also time the dense form without Clarabel's chordal decomposition up to this n")
    args = ap.parse_args()
    rows = [] if args.no_default else default_rows(args)
    sparse = sparse_rows(args)
    if args.json:
        args.json.write_text(json.dumps({"default": rows, "sparse": sparse} if sparse else rows, indent=1) + "\n")
    ok = all(r["exit"] == 0 and r["check_certified"] for r in rows)
    return 0 if ok and all(r["certified"] and r["exact"] for r in sparse) else 1


def default_rows(args) -> list[dict]:
    work = Path(tempfile.mkdtemp(prefix="bench-scale-"))
    try:
        (work / "lpvds" / "examples").mkdir(parents=True)
        shutil.copy(ROOT / "lpvds" / "examples" / "openbox.npz", work / "lpvds" / "examples" / "openbox.npz")
        tasks = ["lpvds/examples/openbox.npz"] + ([str(POURING)] if POURING.is_file() else [])
        subprocess.run([str(LPVDS), "stack", *tasks, "--arms", "4", "--out", "s28.npz"], cwd=work, env=ENV,
                       check=True, capture_output=True, timeout=300)
        runs = [("28-D default", [str(LPVDS), "learn", "s28.npz", "--out", "m28.npz"], "s28.npz", "m28.npz"),
                ("7-D default", [str(LPVDS), "learn", "lpvds/examples/openbox.npz", "--out", "m7.npz"],
                 "lpvds/examples/openbox.npz", "m7.npz")]
        if args.dense:
            runs.append(("28-D per-joint", [str(LPVDS), "learn", "s28.npz", "--layout", "per-joint", "--out", "pj.npz"],
                         "s28.npz", "pj.npz"))
        print(f"28-D set: {' + '.join(Path(t).name for t in tasks)} stacked, 4 arms; {os.cpu_count()} cores", flush=True)
        hdr = (f"{'run':<15} {'exit':>4} {'layout':<10} {'wall s':>7} {'learn s':>7} {'rounds':>6} {'fit':>7} "
               f"{'cert':>4} {'check':>5} {'max gap s':>9} {'in-round':>8} {'still':>5} {'load':>9}")
        print(hdr)
        print("-" * len(hdr), flush=True)
        rows = []
        for label, argv, data, model in runs:
            r = measure(label, argv, work, data, model)
            rows.append(r)
            fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
            print(f"{r['run']:<15} {r['exit']:>4} {r['layout'] or '-':<10} {r['wall_s']:>7.2f} {fmt(r['learn_s'], '>7.3f')} "
                  f"{fmt(r['rounds'], '>6')} {fmt(r['fit'], '>7.4f')} {'yes' if r['certified'] else 'no':>4} "
                  f"{'yes' if r['check_certified'] else 'no':>5} {r['max_gap_s']:>9.2f} {r['progress_lines']:>8} "
                  f"{r['still_working_lines']:>5} "
                  f"{r['load_before']:>4.1f}/{r['load_after']:<4.1f}", flush=True)
        for r in rows:
            print(f"  {r['run']}: `{r['command']}`; longest silence {r['max_gap_s']:.2f} s, after: {r['max_gap_before']!r}")
        return rows
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _median_time(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def coordinator_timings(layout, Ds, raw_dense: bool) -> dict:
    """The budget projection (one re-solve) and the μ-LMI, dense and in clique form, on supply rates Ds."""
    from lpvds import sdp
    from lpvds.composition import BudgetProjection, composition_matrix, solve_mu
    out = {}
    forms = [("dense", False, True), ("chordal", True, True)] + ([("raw_dense", False, False)] if raw_dense else [])
    for name, chordal, inner in forms:
        saved = sdp.solve.__defaults__
        sdp.solve.__defaults__ = ({**sdp.CLARABEL_OPTIONS, "chordal_decomposition_enable": inner},)
        try:
            t0 = time.perf_counter()
            project = BudgetProjection(layout, chordal=chordal)
            Z = project(Ds)                                    # the first solve compiles (DPP)
            out[f"{name}_proj_first_s"] = time.perf_counter() - t0
            out[f"{name}_proj_s"] = _median_time(lambda p=project: p([1.01 * D for D in Ds]), 1 if not inner else 5)
            out[f"{name}_proj_margin"] = -float(np.linalg.eigvalsh(composition_matrix(layout, Z, np.ones(len(Z)))).max())
            mu_res = []
            out[f"{name}_mu_s"] = _median_time(lambda r=mu_res, c=chordal: r.append(solve_mu(layout, Ds, chordal=c)),
                                               1 if not inner else 5)
            out[f"{name}_mu_margin"] = mu_res[-1][1]
        except BaseException as e:   # a Clarabel panic: lpvds.sdp's SolverError, or pyo3's PanicException raw
            if type(e).__name__ != "PanicException" and "panicked" not in str(e):
                raise
            out[f"{name}_error"] = f"Clarabel panicked: {e}"
            where = Path(tempfile.gettempdir()) / f"bench-scale-panic-{layout.n}-{name}.npz"
            np.savez(where, Ds=np.array(Ds, dtype=object), owns=np.array([s.owns for s in layout.subsystems], dtype=object),
                     reads=np.array([s.reads for s in layout.subsystems], dtype=object))
            print(f"  {layout.n}-D {name} form: Clarabel panicked ({e}); its inputs saved to {where}", flush=True)
        finally:
            sdp.solve.__defaults__ = saved
    return out


def sparse_rows(args) -> list[dict]:
    from lpvds.autolayout import propose_layout
    from lpvds.certificate import check
    from lpvds.chordal import decompose
    from lpvds.data import load_demos
    from lpvds.exact import prove
    from lpvds.examples import OPENBOX
    from lpvds.layout import per_arm
    from lpvds.learner import LPVDS
    from lpvds.stacking import stack_arms

    tasks = [load_demos(OPENBOX)] + ([load_demos(POURING)] if POURING.is_file() else [])
    plan = [("chain", int(v)) for v in args.chain.split(",") if v] + \
           [("independent", int(v)) for v in args.independent.split(",") if v]
    if not plan:
        return []
    print(f"\nsparse composition: {' + '.join(Path(t.source).name for t in tasks)} stacked; "
          f"{os.cpu_count()} cores; load {os.getloadavg()[0]:.1f}", flush=True)
    rows = []
    for kind, n in plan:
        demos = stack_arms(tasks, n // 7, offset_s=2.0, coupling=0.2 if kind == "chain" else 0.0)
        t0 = time.perf_counter()
        layout = propose_layout(demos).layout if kind == "chain" else per_arm(n)
        auto_s = time.perf_counter() - t0
        dec = decompose(layout)
        load0 = os.getloadavg()[0]
        est = LPVDS(layout).fit_demos(demos)
        tm, rounds = est.timings_, est.rounds_
        coord = [r.coordinator_s for r in rounds]
        solves = [s for r in rounds for s in r.solve_s]
        makespan = (tm.data_s + (max(est.setup_s_) if est.setup_s_ else tm.mixtures_s)
                    + sum(max(r.solve_s) + r.coordinator_s for r in rounds) + tm.composition_s + tm.check_s)
        q = np.concatenate(demos.x)
        cert = check(est.model_, q, n_samples=20_000, seed=1)
        exact = prove(est.model_)
        row = {"kind": kind, "n": n, "subsystems": len(layout.subsystems), "reads": sum(s.p for s in layout.subsystems),
               "cliques": len(dec.cliques), "largest_clique": dec.largest, "fill": dec.fill, "auto_s": auto_s,
               "learn_s": tm.total_s, "rounds": len(rounds), "fit": est.fit_rel_error_,
               "certified": bool(est.certificate_.certified and cert.certified), "exact": bool(exact.proved),
               "mu_lmi_max": cert.composition_max, "coordinator_round_s": float(np.median(coord)) if coord else 0.0,
               "worker_solve_s": float(np.median(solves)) if solves else 0.0, "makespan_s": makespan,
               "makespan_auto_s": makespan + (auto_s if kind == "chain" else 0.0),
               "load_before": load0, "load_after": os.getloadavg()[0]}
        if kind == "chain":
            row.update(coordinator_timings(layout, [p.D for p in est.model_.parts], n <= args.raw_dense_up_to))
        rows.append(row)
        print(f"  {kind} {n}-D: {row['subsystems']} subsystems, {row['reads']} reads, {dec.summary()}; "
              f"learn {row['learn_s']:.1f} s, certified {row['certified']}, exact {row['exact']}", flush=True)
    print_sparse(rows)
    return rows


def _exponent(rows, key) -> str:
    pts = [(r["n"], r[key]) for r in rows if r.get(key, 0) > 0]
    if len({n for n, _ in pts}) < 3:
        return "-"
    n, t = np.array(pts, dtype=float).T
    return f"{np.polyfit(np.log(n), np.log(t), 1)[0]:.2f}"


def _s(row, key) -> str:
    """A timing of the row, "panic" where Clarabel panicked on that form, "-" where not timed."""
    if key in row:
        return f"{row[key]:.3f}"
    return "panic" if f"{key.split('_')[0]}_error" in row else "-"


def print_sparse(rows) -> None:
    chain = [r for r in rows if r["kind"] == "chain"]
    if chain:
        hdr = (f"{'chain n':>7} {'subs':>4} {'reads':>5} {'cliques':>7} {'max':>3} {'auto s':>6} {'cert':>4} {'exact':>5} "
               f"{'coord/round s':>13} {'proj dense s':>12} {'proj chordal s':>14} {'μ dense s':>9} {'μ chordal s':>11} "
               f"{'raw dense s':>11} {'worker s':>8} {'makespan s':>10} {'+auto s':>7} {'fit':>6} {'load':>9}")
        print("\n" + hdr + "\n" + "-" * len(hdr))
        for r in chain:
            raw = f"{r['raw_dense_proj_s']:.3f}" if "raw_dense_proj_s" in r else "-"
            print(f"{r['n']:>7} {r['subsystems']:>4} {r['reads']:>5} {r['cliques']:>7} {r['largest_clique']:>3} "
                  f"{r['auto_s']:>6.1f} {'yes' if r['certified'] else 'NO':>4} {'yes' if r['exact'] else 'NO':>5} "
                  f"{r['coordinator_round_s']:>13.3f} {_s(r, 'dense_proj_s'):>12} {_s(r, 'chordal_proj_s'):>14} "
                  f"{_s(r, 'dense_mu_s'):>9} {_s(r, 'chordal_mu_s'):>11} {raw:>11} {r['worker_solve_s']:>8.3f} "
                  f"{r['makespan_s']:>10.2f} {r['makespan_auto_s']:>7.2f} {r['fit']:>6.3f} "
                  f"{r['load_before']:>4.1f}/{r['load_after']:<4.1f}")
        keys = [("coordinator per round", "coordinator_round_s"), ("projection dense", "dense_proj_s"),
                ("projection chordal", "chordal_proj_s"), ("μ-LMI dense", "dense_mu_s"), ("μ-LMI chordal", "chordal_mu_s"),
                ("makespan", "makespan_s"), ("makespan with the layout proposal", "makespan_auto_s")]
        print("time ∝ n^k (chain): " + ", ".join(f"{label} k = {_exponent(chain, key)}" for label, key in keys))
    indep = [r for r in rows if r["kind"] == "independent"]
    if indep:
        hdr = (f"{'indep n':>7} {'subs':>4} {'cliques':>7} {'cert':>4} {'exact':>5} {'coord/round s':>13} "
               f"{'worker s':>8} {'makespan s':>10} {'fit':>6} {'load':>9}")
        print("\n" + hdr + "\n" + "-" * len(hdr))
        for r in indep:
            print(f"{r['n']:>7} {r['subsystems']:>4} {r['cliques']:>7} {'yes' if r['certified'] else 'NO':>4} "
                  f"{'yes' if r['exact'] else 'NO':>5} {r['coordinator_round_s']:>13.3f} {r['worker_solve_s']:>8.3f} "
                  f"{r['makespan_s']:>10.2f} {r['fit']:>6.3f} {r['load_before']:>4.1f}/{r['load_after']:<4.1f}")
        print(f"time ∝ n^k (independent): makespan k = {_exponent(indep, 'makespan_s')}")


if __name__ == "__main__":
    sys.exit(main())
