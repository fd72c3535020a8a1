"""``lpvds demo``: learn, check, plot and simulate the built-in example."""

from __future__ import annotations

from pathlib import Path


from lpvds import extras
from lpvds.cli.common import (stoppable)
from lpvds.cli.check import cmd_check
from lpvds.cli.learn import cmd_learn
from lpvds.cli.plot import cmd_plot
from lpvds.cli.simulate import cmd_simulate


@stoppable
def cmd_demo(args) -> int:
    """Learn on the built-in example, check the certificate, plot the rollouts, simulate the Panda."""
    extras.require("demo", "runtime")
    from lpvds.examples import OPENBOX

    from lpvds.cli import build_parser   # each step as its command parses it: every default from one place

    out = Path(args.out)
    model_path, png = out / "openbox-model.npz", out / "openbox-rollouts.png"
    rrd = out / "openbox-sim.rrd"
    parse = build_parser().parse_args
    layout = ["--layout", args.layout] if args.layout else []
    rc = cmd_learn(parse(["learn", str(OPENBOX), "--out", str(model_path), "--xi-terminal", "2", *layout]))
    print()
    rc = max(rc, cmd_check(parse(["check", str(model_path), str(OPENBOX)])))
    cmd_plot(parse(["plot", str(model_path), str(OPENBOX), "--png", str(png)]))
    print()
    cmd_simulate(parse(["simulate", str(model_path), "--data", str(OPENBOX), "--rrd", str(rrd), "--meshes", "visual"]))
    print(f"\ndemo outputs in {out}/: {model_path.name} (model), {png.name} (demos in red, DS rollouts in blue), "
          f"{rrd.name} (the simulated Panda: rerun --bind 127.0.0.1 {rrd})")
    return rc


def register(sub) -> None:
    """Add ``demo`` and its flags to the subparsers ``sub``."""
    dp = sub.add_parser("demo", help="learn, check, plot and simulate the built-in openbox example")
    dp.add_argument("--out", type=Path, default=Path("lpvds-demo"), help="folder for the outputs")
    dp.add_argument("--layout", default=None, help="as learn's --layout (default: learn's default, auto)")
    dp.set_defaults(run=cmd_demo, json=False)
