"""``lpvds plot``: demonstrations against DS rollouts (2-D: streamlines), as a PNG."""

from __future__ import annotations

from pathlib import Path


from lpvds import extras
from lpvds.cli.common import EXIT_OK, model_demos


def cmd_plot(args) -> int:
    """``lpvds plot MODEL DATA``: a PNG of the demos against the model's rollouts (2-D: streamlines)."""
    extras.require("plot", "runtime", ("matplotlib",))
    from lpvds.evaluation import score_rollouts
    from lpvds.model import Model
    from lpvds.plotting import plot_rollouts

    model = Model.load(args.model)
    demos = model_demos(model, args.data)
    path = plot_rollouts(model, demos, score_rollouts(model, demos), args.png)
    print(f"plot written to {path}")
    return EXIT_OK


def register(sub) -> None:
    """Add ``plot`` and its flags to the subparsers ``sub``."""
    pp = sub.add_parser("plot", help="per-joint plot of demonstrations vs DS rollouts "
                                     "(2-D: the field's streamlines over the demonstrations)")
    pp.add_argument("model", type=Path)
    pp.add_argument("data", type=Path)
    pp.add_argument("--png", type=Path, required=True)
    pp.set_defaults(run=cmd_plot, json=False)
