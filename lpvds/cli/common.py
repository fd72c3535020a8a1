"""What every command shares: exit codes, printing (text or --json), the "still working" ticker, stop signals, and the Zenoh and TLS flags."""

from __future__ import annotations

import functools
import json
import sys
import time
from pathlib import Path


from lpvds.errors import LPVDSError


class _Lazy:
    """A module imported on first use of one of its names: ``from lpvds.cli.common import numpy as np``
    lets a command module name numpy at its top while ``lpvds --help`` imports none of it."""

    def __init__(self, name: str):
        self._name = name

    def __getattr__(self, attr):
        import importlib
        return getattr(importlib.import_module(self._name), attr)


numpy = _Lazy("numpy")
from lpvds.procs import stop_on_signals

EXIT_OK, EXIT_ERROR, EXIT_NOT_CERTIFIED = 0, 2, 3
EXIT_TIMEOUT = 4   # learn: workers went silent past --worker-timeout and none was left (coordinator.backend.WorkerTimeout)
EXIT_SOLVER = 5    # learn: an SDP stalled after every retry and the fallback to one subsystem (lpvds.errors.SolverError)


def model_demos(model, path, **load):
    """The demos at ``path`` (lpvds.data.load_demos with ``load``) in ``model``'s coordinates: joint demos of
    a model learned in a grasp's coordinates go onto the joints the grasp leaves free (lpvds.data.on_chain);
    LPVDSError when their coordinates are not the model's."""
    from lpvds.data import load_demos, on_chain
    demos = load_demos(path, **load)
    chain = (model.provenance or {}).get("chain")
    if chain is not None and demos.chain is None and demos.n != model.n:
        from lpvds.chain import ChainSpec
        demos = on_chain(demos, ChainSpec.from_dict(chain, str(path)))
    if demos.n != model.n:
        raise LPVDSError(f"{path} has {demos.n} coordinates, the model {model.n}")
    return demos


def stoppable(cmd):
    """SIGTERM/SIGHUP/SIGINT during ``cmd`` raise lpvds.procs.Stopped: workers and viewers stop in the
    ``finally`` blocks, nothing partial is written, and main exits 128 + the signal number."""
    @functools.wraps(cmd)
    def run(args):
        with stop_on_signals():
            return cmd(args)
    return run


def to_json(obj) -> str:
    """obj as strict JSON (numpy scalars and arrays as numbers and lists; NaN or inf is an error)."""
    def default(o):
        if hasattr(o, "tolist"):   # numpy scalars and arrays (numpy itself is not imported for --help)
            return o.tolist()
        raise TypeError(type(o).__name__)
    return json.dumps(obj, default=default, allow_nan=False)


def finite_or_none(x):
    """x as a float, or None when it is None or not finite (JSON has no inf or NaN)."""
    import math
    return None if x is None or not math.isfinite(float(x)) else float(x)


def say(args, *lines):
    """Print lines for a person (stdout, or stderr with --json; nothing with --quiet)."""
    if not getattr(args, "quiet", False):
        print(*lines, sep="\n", file=sys.stderr if args.json else sys.stdout)
    ticker = getattr(args, "ticker", None)
    if ticker is not None:   # learn: something was said, the "still working" clock starts again
        ticker.said()


class Ticker:
    """While a learn runs: when nothing has been said for ``every`` seconds (a long stage between
    rounds: the layout proposal, the budget projection, the composition, the checks), one line
    "still working: STAGE" (on stderr with --json), so that a terminal hears from it at least
    every ``every`` seconds. ``stage`` is set by cmd_learn as it goes."""

    def __init__(self, args, every: float = 3.0):
        import threading
        self.args, self.every, self.stage = args, every, "loading the data"
        self.t0 = self.last = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lpvds-ticker", daemon=True)

    def said(self) -> None:
        """Something was printed: the ``every`` [s] clock starts again."""
        self.last = time.monotonic()

    def at(self, stage: str) -> None:
        """The stage the next "still working" line names."""
        self.stage = stage

    def _run(self) -> None:
        while not self._stop.wait(0.25):
            if time.monotonic() - self.last >= self.every:
                say(self.args, f"  still working: {self.stage} ({time.monotonic() - self.t0:.0f} s since the start)")
                (sys.stderr if self.args.json else sys.stdout).flush()

    def stop(self) -> None:
        """No more "still working" lines (the work is done: what follows only serves its result)."""
        self._stop.set()

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(1.0)


def ticking(cmd):
    """Run ``cmd`` with a Ticker on args.ticker (stopped when it returns or raises)."""
    @functools.wraps(cmd)
    def run(args):
        with Ticker(args) as args.ticker:
            try:
                return cmd(args)
            finally:
                args.ticker = None
    return run


def add_tls_flags(parser) -> None:
    """Add --tls DIR and --tls-name NAME (mutual TLS) to ``parser``."""
    parser.add_argument("--tls", type=Path, metavar="DIR",
                        help="mutual TLS for tls/HOST:PORT endpoints with the certificates in DIR (from `lpvds certs`)")
    parser.add_argument("--tls-name", metavar="NAME",
                        help="this machine's identity: DIR/NAME.pem and DIR/NAME-key.pem (with --tls)")


def zenoh_conf(mode: str, listen: list[str], connect: list[str], config: Path | None = None, *,
                role: str | None = None, args=None):
    """A zenoh.Config (transport.zenoh_config): from a JSON5 file (see deploy/), else from the
    flags; with args' --tls DIR --tls-name NAME (mutual TLS) and, for a router, --acl FILE."""
    from lpvds.transport.tls import TlsFiles
    from lpvds.transport.zenoh_config import ZenohConfigError, config_from_file, init_zenoh_logging, zenoh_config
    init_zenoh_logging()
    tls_dir, tls_name = getattr(args, "tls", None), getattr(args, "tls_name", None)
    if tls_name and not tls_dir:
        raise LPVDSError("--tls-name NAME needs --tls DIR (the folder written by `lpvds certs DIR --name NAME`)")
    tls = TlsFiles(Path(tls_dir), tls_name) if tls_dir else None
    if tls is not None and tls_name and role is not None:
        check_role(tls.check(), role)
    acl = None
    if getattr(args, "acl", None) is not None:
        acl = acl_section(Path(args.acl), ZenohConfigError)
    if config is not None:
        return config_from_file(config, role=role, tls=tls, acl=acl)
    return zenoh_config(mode=mode, listen=listen, connect=connect, role=role, tls=tls, acl=acl)


def check_role(tls, role: str) -> None:
    """Refuse (LPVDSError, exit 2) a certificate whose role (:mod:`lpvds.identity`) is another than
    ``role``: a coordinator's used by a worker, a worker's by a router, ... (no role: the router's ACL decides)."""
    from lpvds.identity import file_identity
    try:
        who = file_identity(tls.cert)
    except ValueError as e:
        raise LPVDSError(f"TLS file {tls.cert}: not a PEM certificate ({e})") from None
    if who.role is not None and who.role != role:
        raise LPVDSError(f"--tls-name {tls.name}: its certificate is a {who.role}'s, and this is a {role} "
                         f"(make one with: lpvds certs {tls.folder} --name {role}-NAME)")


def acl_section(path: Path, error) -> dict:
    """The access_control section of a JSON5 file (DIR/acl.json5 from `lpvds certs`, or a whole
    router configuration such as deploy/router-acl.json5)."""
    import zenoh
    from lpvds.transport.zenoh_config import clean_zenoh_error
    if not path.is_file():
        raise error(f"--acl {path}: no such file")
    try:
        acl = json.loads(zenoh.Config.from_file(str(path)).get_json("access_control"))
    except zenoh.ZError as e:
        raise error(f"--acl {path}: {clean_zenoh_error(e)}") from None
    if not acl.get("enabled"):
        raise error(f"--acl {path}: its access_control section is missing or not enabled")
    return acl


def zenoh_errors(fn):
    """Zenoh's own errors as one `lpvds CMD: error: ...` line (exit 2), never a traceback."""
    @functools.wraps(fn)
    def run(args):
        import zenoh
        from lpvds.transport.zenoh_config import clean_zenoh_error
        try:
            return fn(args)
        except zenoh.ZError as e:
            raise LPVDSError(f"Zenoh: {clean_zenoh_error(e)}") from None
    return run


def exact_line(exact, speed: bool) -> str:
    """One line: the exact proof's verdict (an lpvds.exact.ExactResult), or the first inequality it failed."""
    if exact.proved:
        return (f"exact: proved in rational arithmetic (every Theorem-2 LMI, the μ-LMI, every P_i"
                f"{', σ ≥ 1' if speed else ''}; {exact.matrices} matrices, {exact.seconds:.3f} s)")
    more = f" (and {len(exact.failures) - 1} more)" if len(exact.failures) > 1 else ""
    return f"exact: NOT PROVED: {exact.failures[0]}{more}"
