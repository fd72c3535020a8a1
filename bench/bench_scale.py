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
    args = ap.parse_args()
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
        if args.json:
            args.json.write_text(json.dumps(rows, indent=1) + "\n")
        return 0 if all(r["exit"] == 0 and r["check_certified"] for r in rows) else 1
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
