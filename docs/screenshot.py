"""Screenshot of the served Rerun web viewer showing a simulated run, in headless Chromium (loopback only).

    python docs/screenshot.py MODEL --out docs/rerun-viewer.png

Needs Debian's chromium (/usr/bin/chromium). The viewer is served by the rerun CLI on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lpvds import load_demos  # noqa: E402
from lpvds.examples import OPENBOX  # noqa: E402
from lpvds.model import Model  # noqa: E402
from runtime import viz  # noqa: E402
from runtime.robot import load_panda  # noqa: E402
from runtime.serve import WebViewer  # noqa: E402
from runtime.simulation import simulate  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("model", type=Path)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "rerun-viewer.png")
    ap.add_argument("--wait-ms", type=int, default=25000)
    args = ap.parse_args()
    model, demos, robot = Model.load(args.model), load_demos(OPENBOX), load_panda()
    result = simulate(robot, model.f, demos.x[0][0], model.target, seconds=20)
    viewer = WebViewer()
    try:
        rec = viz.open_recording(connect=viewer.grpc_url)
        viz.log_joint_series(rec, demos, result)
        viz.log_task_space(rec, robot, demos, result)
        rec.flush()
        with tempfile.TemporaryDirectory() as profile:
            cmd = ["/usr/bin/chromium", "--headless=new", "--no-sandbox", "--disable-quic", "--no-first-run",
                   "--disable-background-networking", "--disable-component-update", "--disable-sync",
                   "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                   f"--user-data-dir={profile}", "--window-size=1600,1000", "--hide-scrollbars",
                   f"--timeout={args.wait_ms}", f"--screenshot={args.out.resolve()}", viewer.web_url]
            subprocess.run(cmd, check=True, timeout=args.wait_ms / 1000 + 60, capture_output=True)
        viz.close_recording(rec)
    finally:
        viewer.stop()
    print(f"screenshot written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
