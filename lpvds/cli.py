"""The ``lpvds`` command: learn, check, plot, demo, worker, router. Argument parsing and printing only."""

from __future__ import annotations

import argparse
import atexit
import io
import functools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from lpvds import extras
from lpvds.errors import LPVDSError
from lpvds.layout import PER_JOINT_UP_TO, default_layout
from lpvds.procs import Stopped, on_stop, stop_on_signals

EXIT_OK, EXIT_ERROR, EXIT_NOT_CERTIFIED = 0, 2, 3
EXIT_TIMEOUT = 4   # learn: workers went silent past --worker-timeout and none was left (coordinator.backend.WorkerTimeout)


def _stoppable(cmd):
    """SIGTERM/SIGHUP during ``cmd`` raise lpvds.procs.Stopped: workers and viewers stop in the
    ``finally`` blocks, nothing partial is written, and main exits 128 + the signal number."""
    @functools.wraps(cmd)
    def run(args):
        with stop_on_signals():
            return cmd(args)
    return run


def _json(obj) -> str:
    def default(o):
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(type(o).__name__)
    return json.dumps(obj, default=default, allow_nan=False)


def _finite(x):
    return None if x is None or not np.isfinite(x) else float(x)


def _say(args, *lines):
    if not getattr(args, "quiet", False):
        print(*lines, sep="\n", file=sys.stderr if args.json else sys.stdout)
    ticker = getattr(args, "ticker", None)
    if ticker is not None:   # learn: something was said, the "still working" clock starts again
        ticker.said()


class _Ticker:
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
        self.last = time.monotonic()

    def at(self, stage: str) -> None:
        self.stage = stage

    def _run(self) -> None:
        while not self._stop.wait(0.25):
            if time.monotonic() - self.last >= self.every:
                _say(self.args, f"  still working: {self.stage} ({time.monotonic() - self.t0:.0f} s since the start)")
                (sys.stderr if self.args.json else sys.stdout).flush()

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(1.0)


def _ticking(cmd):
    """Run ``cmd`` with a _Ticker on args.ticker (stopped when it returns or raises)."""
    @functools.wraps(cmd)
    def run(args):
        with _Ticker(args) as args.ticker:
            try:
                return cmd(args)
            finally:
                args.ticker = None
    return run


# -- learn ----------------------------------------------------------------------------------------
def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _robot_limits(robot: str | None) -> dict:
    """load_demos keywords for --robot: absent: the robot the recordings declare, else no limits; none: no
    joint limits; panda: the Panda's (no
    Pinocchio needed); a name of runtime.robot.ROBOTS or a URDF file: its limits, read by Pinocchio."""
    if robot is None:
        return {}  # the robot the recordings declare, if any (lpvds.data.DECLARATION), else no limits
    if robot.lower() == "none":
        return {"robot": "none"}
    if robot.lower() == "panda":
        return {"robot": "panda"}
    extras.require(f"learn --robot {robot}", "runtime", ("pinocchio",))
    from runtime.robot import load_robot
    r = load_robot(robot)
    return {"q_min": r.q_min, "q_max": r.q_max, "robot": r.name}


def _speed_line(sp: dict, fitted: bool) -> str:
    if sp.get("limited_by_fit"):
        return (f"speed factor {'pulled toward' if fitted else 'left at'} σ ≡ 1: the one fitted to the demos' "
                f"timing ({sp['ratio_before']:.2f} × → {sp['ratio_after']:.2f} ×) made the velocity error "
                f"more than 3 × that of f (or + 0.2)")
    worst = f"rollouts from the demo starts take at most {sp['ratio_after']:.2f} × their demo's time to converge"
    if not fitted:
        return f"speed factor: none needed (σ ≡ 1): {worst}"
    return f"speed factor σ in [{sp['s_min']:.2f}, {sp['s_max']:.2f}]: {worst} (without σ: {sp['ratio_before']:.2f} ×)"


def _uncertified_line(args) -> str:
    lstsq = " (--method lstsq has no stability constraint)" if args.method == "lstsq" else ""
    return (f"{args.out} is NOT CERTIFIED{lstsq}: written because you asked for it, but nothing proves that "
            f"its motions converge; `lpvds simulate` refuses it (exit 3) unless given --allow-uncertified")


@_stoppable
@_ticking
def cmd_learn(args) -> int:
    from lpvds.data import load_demos
    from lpvds.learner import LPVDS

    if args.rerun:
        extras.require("learn --rerun", "runtime", ("rerun",))
    if getattr(args, "publish", None) is not None:   # checked before any work: nothing written on bad flags
        _check_publish(args)
    t0 = time.perf_counter()
    kw = {}
    if args.target:
        if not (Path(args.data).is_dir() or Path(args.data).suffix.lower() == ".csv"):
            raise LPVDSError("--target chooses the attractor of raw recordings (.csv); other formats carry theirs")
        try:
            kw["target"] = [float(v) for v in args.target.split(",")]
        except ValueError:
            raise LPVDSError(f"--target takes comma-separated joint values [rad], not {args.target!r}") from None
    if args.save_layout is not None and not Path(args.save_layout).parent.is_dir():
        raise LPVDSError(f"--save-layout {args.save_layout}: folder {Path(args.save_layout).parent} does not exist")
    kw.update(_robot_limits(getattr(args, "robot", None)))
    try:
        demos = load_demos(args.data, **kw)
    except LPVDSError as e:  # the repairs made before the failure are printed first, then the error
        for note in getattr(e, "notes", ()):
            _say(args, f"data: {note}")
        raise
    for note in demos.notes:
        _say(args, f"data: {note}")
    if args.layout is None:   # the default: the paper's per-joint layout on one arm, a proposed one above
        args.layout = default_layout(demos.n)
        if args.layout == "auto" and args.method == "compositional":
            _say(args, f"layout: auto, the default above {PER_JOINT_UP_TO} joints ({demos.n} here; "
                       f"--layout per-joint has every joint read all {demos.n - 1} others)")

    def on_progress(p):   # inside a long setup or round: subsystems done so far
        _say(args, f"  {p.describe()}")
        (sys.stderr if args.json else sys.stdout).flush()
        args.ticker.at(f"round {p.round}" if p.phase == "round" else "the subsystems' mixtures and Gram factors")

    def on_round(r):
        args.ticker.at(f"after round {r.round}: the next round, or the composition (μ-LMI), the speed factor "
                         f"and the certificate check")
        cert = f"  certified {r.certified_fit:.4f}" if r.certified_fit is not None else ""
        _say(args, f"round {r.round:2d}  rel. error {r.fit:.4f}{cert}  primal {r.primal:.2g}  dual {r.dual:.2g}  "
             f"margin {r.margin:.2g}  {r.wall_s * 1e3:.0f} ms")

    rec = viewer = round_logger = None
    zenoh_connect = args.connect
    if args.rerun:
        from runtime.viz import RoundLogger
        if args.connect and args.connect.startswith("rerun+"):  # --connect URL is the viewer's, with --rerun
            args.rerun_url, zenoh_connect = args.connect, None
        else:
            args.rerun_url = None
        rec, viewer = _rerun_target(args, Path(args.out).with_suffix(".solve.rrd"), kind="solve")
        backend = lambda: getattr(learner, "backend", None)   # noqa: E731 (the Zenoh backend, once there)
        round_logger = RoundLogger(rec, workers=lambda: getattr(backend(), "assignment", None),
                                   resends=lambda: getattr(backend(), "losses", 0))
        args.on_coordinator_event = round_logger.event
        if viewer is not None:  # open it now: every round appears as it ends
            print(f"rerun web viewer: {viewer.web_url}   (the solve, live; Ctrl-C stops it)",
                  file=sys.stderr if args.json else sys.stdout, flush=True)

    def on_round_all(r):
        if round_logger:  # in the viewer first, then on the terminal (who reads a line finds the round there)
            round_logger(r)
        on_round(r)
        (sys.stderr if args.json else sys.stdout).flush()

    n_comp = args.components if args.components == "auto" else int(args.components)
    learner = LPVDS(args.layout, args.method, n_components=n_comp, xi=args.xi, max_points=args.max_points,
                    max_rounds=args.rounds, seed=args.seed, on_round=on_round_all, refine_p=args.refine_p,
                    xi_terminal=args.xi_terminal, terminal_radius=args.terminal_radius,
                    speed=getattr(args, "speed", "on") == "on", speed_max=getattr(args, "speed_max", 10.0),
                    gating=getattr(args, "gating", "own"))
    args.connect = zenoh_connect
    distributed = args.method == "compositional" and (args.connect or args.zenoh_config or getattr(args, "listen", None)
                                                      or args.workers > 0)
    args.ticker.at(("proposing the layout from the demos, then " if args.layout == "auto" else "")
                     + "the subsystems' mixtures and Gram factors")
    if distributed:
        args.on_progress = on_progress
        _fit_distributed(args, learner, demos)
    else:
        from lpvds.learner import LocalSubsystems
        learner.backend = LocalSubsystems(on_progress=on_progress)
        try:
            learner.fit_demos(demos)
        finally:
            learner.backend.close()
    model, cert, tm = learner.model_, learner.certificate_, learner.timings_
    if learner.auto_layout_ is not None:
        _say(args, learner.auto_layout_.describe(tuple(demos.names)))
    if args.save_layout is not None:
        _write_atomic(Path(args.save_layout), json.dumps(learner.layout_.to_dict(), indent=1) + "\n")
        _say(args, f"layout written to {args.save_layout} (use it with --layout {args.save_layout})")
    model.provenance["box"] = [np.min(np.concatenate(demos.x), 0).tolist(), np.max(np.concatenate(demos.x), 0).tolist()]
    model.provenance["starts"] = [x[0].tolist() for x in demos.x]
    # how the data were loaded (attractor, joint limits): `lpvds check MODEL DATA` loads them the same way
    model.provenance["load"] = {k: (np.asarray(v, float).tolist() if k != "robot" else v) for k, v in kw.items()}
    if getattr(demos, "robot", ""):   # the robot the data declare (lpvds demos): simulate drives it
        model.provenance["robot"] = demos.robot
    args.ticker.at("the exact proof of the certificate, then writing the model")
    from lpvds.exact import prove      # after learn_s was measured: its own time (exact_s)
    exact = prove(model)
    model.exact = exact.to_dict()
    model.save(args.out)
    wall = time.perf_counter() - t0
    if round_logger:
        round_logger.final(cert)

    rows = []
    for i, (sub, sol) in enumerate(zip(learner.layout_.subsystems, learner.solutions_)):
        rows.append({"subsystem": i, "owns": list(sub.owns), "reads": list(sub.reads), "K": sol.mixture.n_components,
                     "fit": learner.subsystem_fit_[i], "lmi_max": cert.lmi_max[i], "mu": float(model.mu[i]),
                     "solve_s": sol.solve_s})
    _say(args, "", f"{'sub':>3} {'owns':<12} {'reads':>5} {'K':>2} {'rel. err':>9} {'λmax LMI':>10} {'μ':>7}",
         *[f"{r['subsystem']:>3} {str(r['owns']):<12} {len(r['reads']):>5} {r['K']:>2} {r['fit']:>9.4g} "
           f"{r['lmi_max']:>10.3g} {r['mu']:>7.3g}" for r in rows],
         "", f"{'certified' if cert.certified else 'NOT CERTIFIED'}: margin {cert.margin:.3g}, "
             f"μ-LMI λmax {cert.composition_max:.3g}, worst (V̇+ξV)/V {max(cert.vdot_data_max, cert.vdot_sample_max):.3g} "
             f"on data + {cert.n_samples} samples",
         *[f"  - {f}" for f in cert.failures],
         _exact_line(exact, model.speed is not None),
         f"fit relative error {learner.fit_rel_error_:.4f}"
         + ("" if model.speed is None else f" (of σf; f alone {learner.fit_rel_error_lpv_:.4f})")
         + f"  MSE {learner.mse_:.4g}  ({args.method}, {learner.layout_.name}, {len(learner.rounds_)} rounds)",
         *([] if learner.speed_fit_ is None else [_speed_line(model.provenance["speed"], model.speed is not None)]),
         f"time: data {tm.data_s:.3f} s, mixtures {tm.mixtures_s:.3f} s, subsystem solves {tm.solves_s:.3f} s, "
         f"composition {tm.composition_s:.3f} s (speed factor {tm.speed_s:.3f} s), check {tm.check_s:.3f} s  (learn {tm.total_s:.3f} s; "
         f"+ {tm.imports_s + getattr(args, 'startup_s', 0.0):.2f} s start-up: importing and warming cvxpy, scikit-learn)",
         f"model written to {args.out}",
         *([] if cert.certified else [_uncertified_line(args)]))
    if not cert.certified and getattr(args, "quiet", False):   # said even with --quiet
        print(_uncertified_line(args), file=sys.stderr)
    published = _publish(args, model, cert) if getattr(args, "publish", None) is not None else None
    if args.json:
        print(_json({"certified": cert.certified, "fit_rel_error": learner.fit_rel_error_, "mse": learner.mse_,
                     **({} if published is None else {"published": published}),
                     "fit_rel_error_lpv": learner.fit_rel_error_lpv_, "speed": model.provenance.get("speed"),
                     "margin": cert.margin, "wall_s": wall, "learn_s": tm.total_s, "rounds": len(learner.rounds_),
                     "exact": exact.proved, "exact_s": exact.seconds, "exact_failures": list(exact.failures),
                     "n": model.n, "method": args.method, "layout": learner.layout_.name, "subsystems": rows,
                     "timings": {"imports_s": tm.imports_s, "data_s": tm.data_s, "mixtures_s": tm.mixtures_s, "solves_s": tm.solves_s,
                                 "composition_s": tm.composition_s, "speed_s": tm.speed_s, "check_s": tm.check_s},
                     "round_history": [{"round": r.round, "fit": r.fit, "certified_fit": r.certified_fit,
                                        "primal": r.primal, "dual": r.dual, "margin": r.margin, "wall_s": r.wall_s} for r in learner.rounds_],
                     "certificate": {k: v for k, v in cert.to_dict().items() if k != "failures"},
                     "failures": list(cert.failures), "out": str(args.out)}))
    if rec is not None:
        _finish_rerun(args, rec, viewer)
    return EXIT_OK if cert.certified and exact.proved else EXIT_NOT_CERTIFIED


def _exact_line(exact, speed: bool) -> str:
    """One line: the exact proof's verdict (an lpvds.exact.ExactResult), or the first inequality it failed."""
    if exact.proved:
        return (f"exact: proved in rational arithmetic (every Theorem-2 LMI, the μ-LMI, every P_i"
                f"{', σ ≥ 1' if speed else ''}; {exact.matrices} matrices, {exact.seconds:.3f} s)")
    more = f" (and {len(exact.failures) - 1} more)" if len(exact.failures) > 1 else ""
    return f"exact: NOT PROVED: {exact.failures[0]}{more}"


def _zenoh_conf(mode: str, listen: list[str], connect: list[str], config: Path | None = None, *,
                role: str | None = None, args=None):
    """A zenoh.Config (coordinator.zenoh_config): from a JSON5 file (see deploy/), else from the
    flags; with args' --tls DIR --tls-name NAME (mutual TLS) and, for a router, --acl FILE."""
    from coordinator.tls import TlsFiles
    from coordinator.zenoh_config import ZenohConfigError, config_from_file, init_zenoh_logging, zenoh_config
    init_zenoh_logging()
    tls_dir, tls_name = getattr(args, "tls", None), getattr(args, "tls_name", None)
    if tls_name and not tls_dir:
        raise LPVDSError("--tls-name NAME needs --tls DIR (the folder written by `lpvds certs DIR --name NAME`)")
    tls = TlsFiles(Path(tls_dir), tls_name) if tls_dir else None
    acl = None
    if getattr(args, "acl", None) is not None:
        acl = _acl_section(Path(args.acl), ZenohConfigError)
    if config is not None:
        return config_from_file(config, role=role, tls=tls, acl=acl)
    return zenoh_config(mode=mode, listen=listen, connect=connect, role=role, tls=tls, acl=acl)


def _acl_section(path: Path, error) -> dict:
    """The access_control section of a JSON5 file (DIR/acl.json5 from `lpvds certs`, or a whole
    router configuration such as deploy/router-acl.json5)."""
    import zenoh
    from coordinator.zenoh_config import clean_zenoh_error
    if not path.is_file():
        raise error(f"--acl {path}: no such file")
    try:
        acl = json.loads(zenoh.Config.from_file(str(path)).get_json("access_control"))
    except zenoh.ZError as e:
        raise error(f"--acl {path}: {clean_zenoh_error(e)}") from None
    if not acl.get("enabled"):
        raise error(f"--acl {path}: its access_control section is missing or not enabled")
    return acl


def _fit_distributed(args, learner, demos) -> None:
    """The job over Zenoh: workers already running (--connect / --listen / --zenoh-config, with
    --mode and --tls) or N local ones (--workers)."""
    from coordinator.backend import ZenohSubsystems
    from coordinator.local_workers import LocalWorkers, free_loopback_port
    from coordinator.zenoh_config import ZenohUnreachable, open_session
    from lpvds.learner import import_solvers

    def events(msg):
        _say(args, f"coordinator: {msg}")
        if getattr(args, "on_coordinator_event", None):  # learn --rerun: in the solve's log too
            args.on_coordinator_event(msg)
    workers = None
    listen = getattr(args, "listen", None) or []
    if args.connect or args.zenoh_config or listen:
        conf = _zenoh_conf(getattr(args, "zenoh_mode", "peer"), listen, [args.connect] if args.connect else [],
                           args.zenoh_config, role="coordinator", args=args)
        wait = args.worker_timeout
    else:
        if getattr(args, "tls", None) or getattr(args, "tls_name", None):
            raise LPVDSError("--tls is for workers on other machines (--connect or --listen); "
                             "local workers (--workers N) talk over loopback")
        endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        conf, wait = _zenoh_conf("peer", [endpoint], [], role="coordinator"), max(args.worker_timeout, 60.0)
        args.startup_s = import_solvers()  # the forked workers inherit them
        workers = LocalWorkers(args.workers, endpoint, fork=True)  # before this process opens a session
        on_stop.append(workers.terminate)  # a stop signal stops them at once (and they die with us anyway)
        _say(args, f"coordinator: started {args.workers} local workers on {endpoint}")
    try:
        try:
            session = open_session(conf, say=events, timeout=wait)
        except ZenohUnreachable as e:
            raise LPVDSError(f"no subsystem workers answered within {wait:g} s: {e}") from None
    except BaseException:
        if workers is not None:
            on_stop.remove(workers.terminate)
            workers.stop(timeout=1.0)
        raise
    with session:
        try:
            backend = ZenohSubsystems(session, worker_timeout=args.worker_timeout, wait_for_workers=wait,
                                      on_event=events, on_progress=getattr(args, "on_progress", None))
            if workers is not None:  # wait for all local workers (that are still running) to spread the work
                deadline = time.monotonic() + wait
                while (len(backend.live_workers()) < sum(p.poll() is None for p in workers.procs)
                       and time.monotonic() < deadline):
                    time.sleep(0.02)
                if not any(p.poll() is None for p in workers.procs):
                    raise LPVDSError(f"the {len(workers.procs)} local workers exited (codes "
                                     f"{', '.join(str(p.poll()) for p in workers.procs)}) before the job began")
            _say(args, f"coordinator: job {backend.job}, {len(backend.live_workers())} workers")
            learner.backend = backend
            try:
                learner.fit_demos(demos)
            finally:
                backend.close()
        except BaseException:
            if workers is not None:  # the job failed or was stopped: no graceful wait
                on_stop.remove(workers.terminate)
                workers.stop(timeout=1.0)
            raise
        else:
            if workers is not None:
                on_stop.remove(workers.terminate)
                workers.stop()


# -- worker, router -------------------------------------------------------------------------------
def _zenoh_errors(fn):
    """Zenoh's own errors as one `lpvds CMD: error: ...` line (exit 2), never a traceback."""
    @functools.wraps(fn)
    def run(args):
        import zenoh
        from coordinator.zenoh_config import clean_zenoh_error
        try:
            return fn(args)
        except zenoh.ZError as e:
            raise LPVDSError(f"Zenoh: {clean_zenoh_error(e)}") from None
    return run


@_zenoh_errors
def cmd_worker(args) -> int:
    from subsystem_worker.worker import serve
    conf = _zenoh_conf(args.mode, args.listen or [], args.connect or [], args.config, role="worker", args=args)
    serve(conf, worker_id=args.id, log=(lambda *a, **k: None) if args.quiet else print, threads=args.threads)
    return EXIT_OK


@_zenoh_errors
def cmd_router(args) -> int:
    import signal
    import threading
    from coordinator.zenoh_config import endpoints_of, open_session
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    conf = _zenoh_conf("router", args.listen, args.connect or [], args.config, role="router", args=args)
    if endpoints_of(conf, "connect"):  # other routers: connected to when they are up, never waited for
        conf.insert_json5("connect/timeout_ms", "0")
        conf.insert_json5("connect/exit_on_failure", "false")
    with open_session(conf, wait=False):
        print(f"lpvds router: listening on {', '.join(endpoints_of(conf, 'listen')) or 'no endpoint'}"
              + (f" (TLS: {args.tls}/{args.tls_name}.pem, mutual authentication)" if args.tls else "")
              + (f" (access control: {args.acl})" if args.acl else ""), flush=True)
        stop.wait()
    return EXIT_OK


def _pairs(flag: str, values: list[str]) -> dict[str, str]:
    out = {}
    for v in values:
        name, sep, value = v.partition("=")
        if not sep or not name or not value:
            raise LPVDSError(f"{flag} {v!r}: give NAME=VALUE")
        out[name] = value
    return out


def cmd_certs(args) -> int:
    from coordinator.tls import ROLES, acl_json5, acl_roles, make_certs, role_of
    extras.require("certs", "certs", ("cryptography",))
    hosts = {n: [a for a in v.split(",") if a] for n, v in _pairs("--host", args.host).items()}
    roles = {n: role_of(n) for n in args.name}
    for n, r in _pairs("--role", args.role).items():
        if n not in roles:
            raise LPVDSError(f"--role {n}={r}: {n} is not one of the --name values")
        if r not in ROLES:
            raise LPVDSError(f"--role {n}={r}: a role is one of {', '.join(ROLES)}")
        roles[n] = r
    if args.days < 1:
        raise LPVDSError("--days must be at least 1")
    acl_path = args.dir / "acl.json5"
    known = {**acl_roles(acl_path), **{n: r for n, r in roles.items() if r is not None}}  # names made before stay
    written = make_certs(args.dir, args.name, hosts=hosts, days=args.days, force=args.force)
    tmp = acl_path.with_name(f".{acl_path.name}.tmp")
    tmp.write_text(acl_json5(known))
    tmp.replace(acl_path)
    print(f"lpvds certs: CA {'made' if written['ca'] else 'reused'}: {args.dir / 'ca.pem'}"
          + (f" (its key {args.dir / 'ca-key.pem'} stays on this machine)" if written["ca"] else ""))
    for n in args.name:
        print(f"  {n}: {written[n][0]}, {written[n][1]}  ({roles[n] or 'no role: not in acl.json5'})")
    print(f"  access control for the router: {acl_path}  (lpvds router ... --acl {acl_path})")
    return EXIT_OK


# -- simulate -------------------------------------------------------------------------------------
def _rerun_target(args, default_rrd: Path, kind: str = "simulation"):
    """(recording, viewer) for --rrd / --serve / --connect URL; kind: "simulation" or "solve" (the
    blueprint the viewer opens on). Until _finish_rerun, a stop signal stops the viewer and drops the
    unfinished recording file (lpvds.procs.on_stop)."""
    from runtime import viz
    viewer = None
    if getattr(args, "serve", False):
        from runtime.serve import WebViewer
        viewer = WebViewer()
        try:
            rec = viz.open_recording(connect=viewer.grpc_url, kind=kind)
        except BaseException:
            viewer.stop()
            raise
    elif getattr(args, "rerun_url", None):
        rec = viz.open_recording(connect=args.rerun_url, kind=kind)
    else:
        rec = viz.open_recording(rrd=args.rrd or default_rrd, kind=kind)
    try:
        rec._lpvds_abandon = lambda: _abandon_rerun(rec, viewer, wait=False)
        on_stop.append(rec._lpvds_abandon)
    except BaseException:   # a stop signal before the clean-up was registered
        _abandon_rerun(rec, viewer)
        raise
    return rec, viewer


def _abandon_rerun(rec, viewer, wait: bool = True) -> None:
    """A run that did not finish: no recording file, no viewer (wait=False: returns at once)."""
    paths = getattr(rec, "_lpvds_paths", None)
    if paths:
        try:  # the SDK's file sink writes from its own thread: drain it and close it before the unlink
            rec.flush(timeout_sec=2.0)
            rec.disconnect()
        except Exception:
            pass
        paths[0].unlink(missing_ok=True)
        atexit.register(paths[0].unlink, missing_ok=True)   # and once more at exit, after any late write
    if viewer is not None:
        viewer.stop() if wait else viewer.terminate()


def _finish_rerun(args, rec, viewer) -> Path | None:
    from runtime import viz
    if getattr(rec, "_lpvds_abandon", None) in on_stop:
        on_stop.remove(rec._lpvds_abandon)
    path = viz.close_recording(rec)
    if path is not None:
        _say(args, f"rerun recording written to {path}  (open it with: rerun --bind 127.0.0.1 {path})")
    if viewer is not None:
        still = "still serving " if getattr(args, "on_coordinator_event", None) else ""  # learn printed it first
        print(f"rerun web viewer: {still}{viewer.web_url}   (Ctrl-C stops it)",
              file=sys.stderr if args.json else sys.stdout, flush=True)
        try:
            while viewer.proc.poll() is None:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            viewer.stop()
    return path


def _check_limits(robot, q: np.ndarray, what: str, dt: float | None = None) -> None:
    """Refuse (LPVDSError, exit 2) when a state of q (T, n) leaves the robot's joint limits,
    naming the first one: the joint, its value, the limits and (with dt [s]) when."""
    bad = (q < robot.q_min - 1e-9) | (q > robot.q_max + 1e-9)
    if not bad.any():
        return
    k, j = (int(v) for v in np.argwhere(bad)[0])
    when = f" at t = {k * dt:.2f} s" if dt is not None else ""
    whose = "the Panda's" if robot.name in ("", "panda") else f"the {robot.name}'s"
    raise LPVDSError(f"{what} leaves {whose} joint limits{when}: {robot.joint_names[j]} = {q[k, j]:.4g} rad, "
                     f"limits [{robot.q_min[j]:.4g}, {robot.q_max[j]:.4g}] rad ({int(bad.any(axis=1).sum())} of "
                     f"{len(q)} states outside); not simulated")


def _simulated_robot(args, model):
    """simulate's robot: --robot, else the one the model's data declared, else the Panda for a 7-D model."""
    from runtime.robot import robot_for
    name = getattr(args, "robot", None) or model.provenance.get("robot") or ("panda" if model.n == 7 else None)
    if name is None:
        raise LPVDSError(f"{args.model} is a {model.n}-D model; the simulated Panda has 7 joints (the model's data "
                         f"name no robot: give --robot baxter|g1|talos|URDF for another robot)")
    return robot_for(name, model.n, tuple(model.names), what=str(args.model))


@_stoppable
def cmd_simulate(args) -> int:
    extras.require("simulate", "runtime", ("pinocchio", "rerun"))
    from lpvds.model import Model
    from runtime import viz
    from runtime.simulation import Push, simulate

    model = Model.load(args.model)
    robot = _simulated_robot(args, model)
    certified, refusal = _certified_or_refuse(args, model, "simulate")
    if refusal:   # never an uncertified model by accident
        print(refusal, file=sys.stderr)
        return EXIT_NOT_CERTIFIED
    demos = None
    if args.data:
        from lpvds.data import load_demos
        demos = load_demos(args.data)
        if not 0 <= args.start < demos.n_demos:
            raise LPVDSError(f"--start {args.start}: {args.data} has demos 0..{demos.n_demos - 1}")
        q0 = demos.x[args.start][0]
    elif model.provenance.get("starts"):
        q0 = np.array(model.provenance["starts"][min(args.start, len(model.provenance["starts"]) - 1)])
    else:
        raise LPVDSError("give --data DEMOS: the model file does not record where its demonstrations start")
    _check_limits(robot, q0[None], "the start configuration")
    _check_limits(robot, np.asarray(model.target)[None], "the model's target (its attractor)")
    from runtime.simulation import plan_trajectory   # the plan simulate() tracks, checked before the run
    plan = plan_trajectory(lambda x: np.minimum(np.maximum(model.f(x), -robot.v_max), robot.v_max), q0,
                           model.target, args.seconds, 0.01)
    _check_limits(robot, plan, "the planned path (the DS integrated from the start)", dt=0.01)
    push = None
    if args.push is not None:
        tau = np.zeros(robot.nq)
        tau[[1, 3]] = args.push_torque
        push = Push(args.push, tau, args.push_duration)
    result = simulate(robot, model.f, q0, model.target, mode=args.mode, seconds=args.seconds, push=push)
    rec, viewer = _rerun_target(args, Path(args.model).with_suffix(".sim.rrd"))
    limb_figures = {}
    try:
        if robot.name == "panda":
            viz.log_joint_series(rec, demos, result)
            viz.log_task_space(rec, robot, demos, result, meshes=args.meshes)
        else:   # a multi-limb robot or a URDF: its meshes, one view per limb, every end effector's path
            from runtime.limbs import log_simulation
            limb_figures = log_simulation(rec, robot, demos, result)
    except BaseException:
        _abandon_rerun(rec, viewer)
        raise
    summary = {**result.summary(), "robot": robot.name, **limb_figures}
    _say(args, f"{args.mode}: {'converged' if result.converged else 'NOT converged'} after {summary['sim_seconds']:.2f} s "
               f"simulated; final error {result.final_error_rad:.2e} rad, tracking RMS {result.tracking_rms_rad:.2e} rad, "
               f"max |τ|/τ_max {result.max_torque_ratio:.2f}, realtime factor {result.realtime_factor:.0f}")
    if args.json:
        print(_json({**summary, "certified": certified, "mode": args.mode, "rrd": str(args.rrd or Path(args.model).with_suffix(".sim.rrd"))
                     if not (args.serve or args.rerun_url) else None}))
    _finish_rerun(args, rec, viewer)
    return EXIT_OK  # a run that did not converge within --seconds is reported ("converged": false), not an error


# -- runtime, learn --publish ---------------------------------------------------------------------
def _check_publish(args) -> None:
    if not args.publish or len(args.publish) > 200 or any(c in args.publish for c in "/*$?#"):
        raise LPVDSError(f"--publish {args.publish!r}: a name of 1-200 characters without / * $ ? #")
    if not (args.connect or args.zenoh_config or getattr(args, "listen", None)):
        raise LPVDSError("--publish NAME needs a Zenoh endpoint: --connect EP (a router, with workers there), "
                         "--listen EP or --zenoh-config FILE")


def _publish(args, model, cert) -> dict:
    """Publish a certified model on lpvds/model/NAME (runtime.live.publish_model); an uncertified one
    is not published. Returns what happened, for --json."""
    if not cert.certified:
        _say(args, f"not published on lpvds/model/{args.publish}: the model is NOT CERTIFIED")
        return {"name": args.publish, "sent": False, "reason": "not certified"}
    from coordinator.zenoh_config import open_session
    from runtime.live import MODEL_KEY, publish_model
    listen = getattr(args, "listen", None) or []
    conf = _zenoh_conf(getattr(args, "zenoh_mode", "peer"), listen, [args.connect] if args.connect else [],
                       args.zenoh_config, role="coordinator", args=args)
    seq = int(time.time() * 1000)
    with open_session(conf, timeout=args.worker_timeout) as session:
        matched = publish_model(session, args.publish, model, seq=seq, source=str(args.out))
    key = MODEL_KEY.format(name=args.publish)
    _say(args, f"model #{seq} published on {key}" + ("" if matched else " (no runtime subscribed within 5 s)"))
    return {"name": args.publish, "key": key, "seq": seq, "sent": True, "subscriber": matched}


def _parse_start(text: str | None):
    if text is None:
        return None
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise LPVDSError(f"--start takes a demo index K or comma-separated joint values [rad], not {text!r}") from None


@_zenoh_errors
def cmd_runtime(args) -> int:
    """The runtime process (runtime.live): waits for certified models, drives the simulated Panda."""
    import signal
    import threading
    want_rerun = args.rerun or args.rrd is not None or args.serve or args.rerun_url
    extras.require("runtime", "runtime", ("pinocchio",) + (("rerun",) if want_rerun else ()))
    from coordinator.zenoh_config import open_session
    from runtime import live
    from runtime.robot import load_panda
    if args.rerun and not (args.rrd or args.serve or args.rerun_url):
        raise LPVDSError("--rerun needs --rrd FILE, --serve or --connect-viewer URL")
    if args.seconds is not None and not args.seconds > 0:
        raise LPVDSError(f"--seconds {args.seconds}: must be > 0")
    if args.samples < 1:
        raise LPVDSError(f"--samples {args.samples}: at least 1")
    start = _parse_start(args.start)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    sys.setswitchinterval(5e-4)   # the loop thread waits at most 0.5 ms for the others (default 5 ms)
    conf = _zenoh_conf(args.mode, args.listen or [], args.connect or [], args.config, args=args)
    robot = load_panda()
    say = live.printer(sys.stderr if args.json else None)
    if args.quiet:
        say = lambda line: None  # noqa: E731
    rec = viewer = None
    if want_rerun:
        rec, viewer = _rerun_target(args, Path("runtime.rrd"))
        on_stop.remove(rec._lpvds_abandon)   # this command ends on its own stop event and keeps the recording
        if viewer is not None:
            print(f"rerun web viewer: {viewer.web_url}   (live; stops with the runtime)",
                  file=sys.stderr if args.json else sys.stdout, flush=True)
    summary = None
    try:
        session = open_session(conf, say=say, stop=stop)
        if session is not None:
            with session:
                summary = live.run(session, args.name, robot, stop, start=start, seconds=args.seconds,
                                   pace=not args.as_fast_as_possible, rec=rec, meshes=args.meshes, say=say,
                                   n_samples=args.samples, allow_uncertified=args.allow_uncertified)
    finally:
        if rec is not None:
            from runtime import viz
            path = viz.close_recording(rec)
            if path is not None:
                say(f"rerun recording written to {path}  (open it with: rerun --bind 127.0.0.1 {path})")
        if viewer is not None:
            viewer.stop()
    if summary is None:
        say("stopped before any model came")
    else:
        say(f"stopped after {summary['sim_seconds']:.2f} s simulated ({summary['steps']} steps): "
            f"{summary['deadline_misses']} deadline misses" + ("" if not args.as_fast_as_possible else " (not paced)")
            + f", step p50 {summary['step_p50_us']:.0f} µs, p99 {summary['step_p99_us']:.0f} µs; "
            f"models accepted {summary['accepted']}, refused {summary['refused']}")
    if args.json:
        print(_json({"name": args.name, "paced": not args.as_fast_as_possible, **(summary or {"steps": 0})}))
    return EXIT_OK


# -- check ----------------------------------------------------------------------------------------
BOX_SOURCES = {"data": "the bounding box of the data given",
               "recorded": "the bounding box of the training data (recorded in the model file)",
               "mixtures": "the box of the model's own mixtures (means ± 3 σ of every component, and the target): "
                           "the model file records no sampling box"}


def _sampling_box(model, q: np.ndarray | None) -> tuple[tuple[np.ndarray, np.ndarray], str]:
    """Where the V̇ check samples states, and why (a key of BOX_SOURCES): the data's bounding box,
    else the one learn recorded, else the box of the model's own mixtures: never nowhere."""
    from lpvds.certificate import mixture_box
    if q is not None and len(q):
        return (np.min(q, axis=0), np.max(q, axis=0)), "data"
    box = model.provenance.get("box")
    if box:
        return (np.asarray(box[0], float), np.asarray(box[1], float)), "recorded"
    return mixture_box(model), "mixtures"


def _certified_or_refuse(args, model, what: str) -> tuple[bool, str | None]:
    """Re-check ``model``'s certificate (as `lpvds check MODEL` does) before ``what`` uses it:
    (certified, None) when it holds; else, without --allow-uncertified, (False, the refusal's
    message: exit 3); with it, a warning on stderr and (False, None)."""
    from lpvds.certificate import check
    box, source = _sampling_box(model, None)
    cert = check(model, n_samples=100_000, box=box)
    if cert.certified:
        return True, None
    why = "; ".join(cert.failures) or "its certificate does not hold"
    method = (model.provenance or {}).get("method")
    how = f" (learned with --method {method})" if method == "lstsq" else ""
    if getattr(args, "allow_uncertified", False):
        print(f"lpvds {what}: warning: {args.model} is NOT certified{how}: {why}. Running it anyway "
              f"(--allow-uncertified): nothing proves that its motions converge", file=sys.stderr, flush=True)
        return False, None
    return False, (f"lpvds {what}: refused: {args.model} is NOT certified{how}: {why}. Nothing proves that "
                   f"its motions converge; `lpvds check {args.model}` says why. Run it anyway with "
                   f"--allow-uncertified")


def cmd_check(args) -> int:
    from lpvds.certificate import check
    from lpvds.model import Model, NonFiniteModelError

    try:
        model = Model.load(args.model)
    except NonFiniteModelError as e:  # a model with NaN/inf certifies nothing: exit 3, one line
        _say(args, f"NOT CERTIFIED: {e}")
        if args.json:
            print(_json({"certified": False, "margin": None, "failures": [str(e)],
                         "exact": False if getattr(args, "exact", False) else None}))
        return EXIT_NOT_CERTIFIED
    demos = q = None
    if args.data:
        from lpvds.data import load_demos
        load = dict(model.provenance.get("load") or {})   # the attractor and joint limits learn used
        for k in ("q_min", "q_max", "target"):
            if k in load:
                load[k] = np.asarray(load[k], float)
        if load:
            _say(args, "data loaded as for learning: " + ", ".join(
                f"{k} {v if k == 'robot' else np.round(v, 4).tolist()}" for k, v in sorted(load.items(), key=lambda kv: kv[0] != "robot")))
        demos = load_demos(args.data, **load)
        if demos.n != model.n:
            raise LPVDSError(f"{args.data} has {demos.n} coordinates, the model {model.n}")
        q = np.concatenate(demos.x)
    if args.samples < 1:
        raise LPVDSError(f"--samples {args.samples}: at least 1 (with no sampled state V̇ is checked on nothing "
                         f"but the data)")
    box, box_source = _sampling_box(model, q)
    cert = check(model, q, n_samples=args.samples, box=box)
    out = {"certified": cert.certified, "margin": cert.margin, **{k: v for k, v in cert.to_dict().items() if k not in ("certified", "margin")}}
    out["failures"] = list(cert.failures)
    lines = [f"{'certified' if cert.certified else 'NOT CERTIFIED'}: margin {cert.margin:.3g}",
             f"  Theorem-2 LMIs λmax per subsystem: {', '.join(f'{v:.3g}' for v in cert.lmi_max)}",
             f"  μ-LMI λmax {cert.composition_max:.3g}; min λ(P_i) {min(cert.p_min):.3g}; min μ {cert.mu_min:.3g}",
             f"  worst (V̇+ξV)/V: data {cert.vdot_data_max:.3g}, {cert.n_samples} samples {cert.vdot_sample_max:.3g}",
             f"  sampled in {BOX_SOURCES[box_source]}",
             *[f"  - {f}" for f in cert.failures]]
    out.update(box_source=box_source, box=[box[0].tolist(), box[1].tolist()])
    exact_line = _check_exact(args, model, out)
    lines.append(exact_line)
    causes = []
    if demos is not None:  # is it the model learned from these data? (digest, scaling, fit: lpvds.verify)
        from lpvds.verify import provenance_check
        facts, causes = provenance_check(model, demos)
        out.update(facts, learned_from_data=not causes, provenance_failures=causes)
        if facts["data_matches"] is None:
            lines.append("  the model file records no digest of its training data (an older lpvds)")
        if causes:
            lines.append(f"not the model learned from this data: {'; '.join(causes)}")
        elif facts["data_matches"]:
            lines.append(f"learned from this data: its digest, target, scaling and fit ({facts['fit_on_data']:.4g}) "
                         f"are the ones the model file records")
    if demos is not None:
        from lpvds.evaluation import score_rollouts
        scores = score_rollouts(model, demos)
        out.update(scores.to_dict())
        ttc = [t for t in scores.time_to_converge if np.isfinite(t)]
        lines.append(f"rollouts from {demos.n_demos} demo starts: converged {scores.converged:.0%} (≤ 1e-3), "
                     f"RMSE {scores.rmse:.4g}, DTW {scores.dtw:.4g}, time to converge "
                     f"{(f'{min(ttc):.1f}-{max(ttc):.1f} s' if ttc else 'never')}")
    out["vdot_data_max"] = _finite(out["vdot_data_max"])
    out["vdot_sample_max"] = _finite(out["vdot_sample_max"])
    _say(args, *lines)
    if out["exact"] is False and getattr(args, "quiet", False):   # said even with --quiet
        print(exact_line, file=sys.stderr)
    if args.json:
        print(_json(out))
    return EXIT_OK if cert.certified and not causes and out["exact"] is not False else EXIT_NOT_CERTIFIED


def _check_exact(args, model, out: dict) -> str:
    """With --exact: prove the certificate in rational arithmetic (lpvds.exact) now; without: what
    `lpvds learn` recorded in the model file (None: nothing). Sets out["exact"] (True, False or
    None) and returns the line to print."""
    if getattr(args, "exact", False):
        from lpvds.exact import prove
        ex = prove(model)
        out.update(exact=ex.proved, exact_method=ex.method, exact_s=ex.seconds, exact_failures=list(ex.failures))
        return _exact_line(ex, model.speed is not None)
    rec = model.exact
    out.update(exact=None if rec is None else rec["proved"])
    if rec is None:
        return "exact: not run (the model file records no exact proof; --exact runs it)"
    return (f"exact: {'proved' if rec['proved'] else 'NOT PROVED'} when learned (as the model file records; "
            f"--exact proves it again)")


# -- plot -----------------------------------------------------------------------------------------
def cmd_plot(args) -> int:
    extras.require("plot", "runtime", ("matplotlib",))
    from lpvds.data import load_demos
    from lpvds.evaluation import score_rollouts
    from lpvds.model import Model
    from lpvds.plotting import plot_rollouts

    model = Model.load(args.model)
    demos = load_demos(args.data)
    if demos.n != model.n:
        raise LPVDSError(f"{args.data} has {demos.n} coordinates, the model {model.n}")
    path = plot_rollouts(model, demos, score_rollouts(model, demos), args.png)
    print(f"plot written to {path}")
    return EXIT_OK


# -- demo -----------------------------------------------------------------------------------------
@_stoppable
def cmd_demo(args) -> int:
    """Learn on the built-in example, check the certificate, plot the rollouts, simulate the Panda."""
    extras.require("demo", "runtime")
    from lpvds.examples import OPENBOX

    out = Path(args.out)
    model_path, png = out / "openbox-model.npz", out / "openbox-rollouts.png"
    base = argparse.Namespace(json=False, quiet=False)
    rrd = out / "openbox-sim.rrd"
    learn = argparse.Namespace(**vars(base), data=OPENBOX, layout=args.layout, method="compositional",
                               out=model_path, components="auto", xi=0.05, xi_terminal=2.0, terminal_radius=0.7,
                               rounds=6, max_points=4000, seed=0,
                               workers=os.cpu_count() or 1, connect=None, zenoh_config=None, worker_timeout=10.0,
                               rerun=False, rrd=None, serve=False, refine_p=False, target=None, save_layout=None,
                               gating="own")
    rc = cmd_learn(learn)
    print()
    rc = max(rc, cmd_check(argparse.Namespace(**vars(base), model=model_path, data=OPENBOX, samples=100_000)))
    cmd_plot(argparse.Namespace(model=model_path, data=OPENBOX, png=png))
    print()
    cmd_simulate(argparse.Namespace(**vars(base), model=model_path, data=OPENBOX, start=0, mode="plan", seconds=20.0,
                                    push=None, push_torque=20.0, push_duration=0.1, rrd=rrd, serve=False, rerun_url=None,
                                    meshes="visual"))
    print(f"\ndemo outputs in {out}/: {model_path.name} (model), {png.name} (demos in red, DS rollouts in blue), "
          f"{rrd.name} (the simulated Panda: rerun --bind 127.0.0.1 {rrd})")
    return rc


# -- ik-demos -------------------------------------------------------------------------------------
def cmd_stack(args) -> int:
    """Several arms' demonstrations side by side as one (7·arms)-D data set (``lpvds.stacking``)."""
    from lpvds.data import load_demos
    from lpvds.stacking import stack_arms
    if args.arms < 1 or (args.sessions is not None and args.sessions < 1) or args.offset < 0:
        raise LPVDSError("--arms and --sessions must be ≥ 1 and --offset ≥ 0")
    if not Path(args.out).parent.is_dir():
        raise LPVDSError(f"--out {args.out}: folder {Path(args.out).parent} does not exist")
    tasks = [load_demos(p) for p in args.tasks]
    try:
        d = stack_arms(tasks, args.arms, offset_s=args.offset, n_demos=args.sessions, coupling=args.coupling,
                       seed=args.seed)
    except ValueError as e:
        raise LPVDSError(str(e)) from None
    out = Path(args.out)
    tmp = out.with_name(f".{out.name}.tmp.npz")
    np.savez(tmp, q=np.stack(d.x), dq=np.stack(d.x_dot), t=np.stack(d.t), q_target=d.target,
             names=np.array(d.names))
    tmp.replace(out)
    _say(args, f"{d.n_demos} sessions of {args.arms} arms (n = {len(d.target)}), delays up to {args.offset} s, "
               f"written to {out}")
    return EXIT_OK


@_stoppable
def cmd_record_demos(args) -> int:
    """Raw kinesthetic recordings of a task (runtime.recordings), one CSV per demo, into --out."""
    extras.require("record-demos", "runtime", ("pinocchio",))
    from runtime.recordings import write_recording
    meta = write_recording(args.robot, args.task, args.out, n_demos=args.demos, seed=args.seed)
    roles = {}
    for d in meta["demos"]:
        roles.setdefault(d["role"].rstrip("0123456789"), []).append(d["file"])
    _say(args, f"{len(meta['demos'])} recordings of {meta['robot']} {meta['task']} (seed {args.seed}, "
               f"{meta['rate_hz']:.0f} Hz ±{meta['jitter']:.0%} clock, noise {meta['noise_rad']:g} rad) written to "
               f"{args.out}/ with recording.json",
         *[f"  {role}: {', '.join(files)}" for role, files in roles.items()],
         f"learn them with: lpvds learn {args.out} --robot {meta['robot']} --out MODEL.npz")
    if args.json:
        print(_json(meta))
    return EXIT_OK


@_stoppable
def cmd_demos(args) -> int:
    """Coupled demonstrations on a multi-limb robot by whole-body IK (runtime.multilimb), written atomically."""
    extras.require("demos", "runtime", ("pinocchio",))
    from runtime.multilimb import write_demos
    s = write_demos(args.task, args.robot, args.out, n_demos=args.demos, seed=args.seed)
    check = (f"hands' relative pose constant to {s['relative_drift'][0] * 1e3:.2g} mm, "
             f"{np.degrees(s['relative_drift'][1]):.2g}°" if "relative_drift" in s else
             f"CoM inside the support polygon by ≥ {s['com_margin_m'] * 1e3:.0f} mm")
    _say(args, f"{s['demos']} {s['task']} demos on {s['robot']} ({s['n']} joints, {s['samples']} samples, "
               f"{min(s['durations_s']):.1f}-{max(s['durations_s']):.1f} s; IK error ≤ {s['ik_error'][0]:.1g} m, "
               f"{s['ik_error'][1]:.1g} rad; {check}) written to {s['out']}",
         f"learn them with: lpvds learn {s['out']} --layout {'per-arm' if s['task'] == 'carry' else 'auto'} "
         f"--out MODEL.npz")
    if args.json:
        print(_json(s))
    return EXIT_OK


def cmd_ik_demos(args) -> int:
    """Task-space recordings (npz: ee_pos (D, T, 3) [m], ee_quat (D, T, 4) (w, x, y, z), t or dt)
    → Panda joint demonstrations (npz: q, dq, t, q_target, ee_pos, ee_quat), written atomically."""
    import warnings
    extras.require("ik-demos", "runtime", ("pinocchio",))
    from runtime.ik import ik_demos
    from runtime.robot import load_panda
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
    tmp = out.with_name(f".{out.name}.tmp.npz")
    np.savez(tmp, q=q, dq=dq, t=t, q_target=q[0, -1], ee_pos=pos, ee_quat=quat, dt=np.array(dt))
    tmp.replace(out)
    rows = [{"demo": d, "fk_pos_err_max_m": r.fk_pos_err_max, "fk_rot_err_max_rad": r.fk_rot_err_max,
             "min_limit_margin_rad": r.min_limit_margin, "peak_speed_rad_s": r.peak_speed} for d, r in enumerate(reports)]
    _say(args, f"{'demo':>4} {'FK pos err m':>12} {'FK rot err rad':>14} {'limit margin rad':>16} {'peak rad/s':>10}",
         *[f"{r['demo']:>4} {r['fk_pos_err_max_m']:>12.2e} {r['fk_rot_err_max_rad']:>14.2e} "
           f"{r['min_limit_margin_rad']:>16.3f} {r['peak_speed_rad_s']:>10.2f}" for r in rows],
         f"joint demonstrations written to {out}")
    if args.json:
        print(_json({"demos": rows, "out": str(out), "q_target": q[0, -1]}))
    return EXIT_OK


# -- deploy-files ---------------------------------------------------------------------------------
def deploy_files() -> dict[str, object]:
    """{relative name: readable file} of the deployment files: the package data of lpvds.deploy in
    an installed wheel, the checkout's deploy/ folder in a source tree (or an older editable install)."""
    from importlib import resources
    try:
        root = resources.files("lpvds.deploy")
    except ModuleNotFoundError:
        root = Path(__file__).resolve().parents[1] / "deploy"
    files = {}

    def walk(node, prefix=""):
        for entry in sorted(node.iterdir(), key=lambda e: e.name):
            if entry.name.startswith((".", "__")):
                continue
            if entry.is_dir():
                walk(entry, f"{prefix}{entry.name}/")
            elif entry.is_file():
                files[prefix + entry.name] = entry
    if root.is_dir():
        walk(root)
    return files


def cmd_deploy_files(args) -> int:
    files = deploy_files()
    if not files:
        raise LPVDSError("no deployment files found in this install (lpvds.deploy)")
    if args.print_name is not None:
        name = args.print_name if args.print_name in files else next(
            (n for n in files if n.rsplit("/", 1)[-1] == args.print_name), None)
        if name is None:
            raise LPVDSError(f"no deployment file {args.print_name!r}; there are: {', '.join(files)}")
        sys.stdout.write(files[name].read_text())
        return EXIT_OK
    if args.dir is None:
        print("\n".join(files))
        return EXIT_OK
    out = Path(args.dir)
    clash = [n for n in files if (out / n).exists()]
    if clash and not args.force:
        raise LPVDSError(f"{out} already has {', '.join(clash)} (--force overwrites)")
    for name, src in files.items():
        dest = out / name
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(f".{dest.name}.tmp")
        tmp.write_bytes(src.read_bytes())
        tmp.replace(dest)
    print(f"{len(files)} deployment files written to {out}: {', '.join(files)}")
    return EXIT_OK


# -- examples -------------------------------------------------------------------------------------
def example_files() -> dict[str, object]:
    """{name: readable file} of the built-in example data (the package data of lpvds.examples,
    in a wheel as in a checkout): the demonstrations and their NOTICE.md."""
    from importlib import resources
    return {e.name: e for e in sorted(resources.files("lpvds.examples").iterdir(), key=lambda e: e.name)
            if e.is_file() and not e.name.startswith((".", "__")) and not e.name.endswith((".py", ".pyc"))}


def cmd_examples(args) -> int:
    files = example_files()
    if not files:
        raise LPVDSError("no example files found in this install (lpvds.examples)")
    if args.dir is None:
        print("\n".join(files))
        return EXIT_OK
    out = Path(args.dir)
    if out.exists() and not out.is_dir():
        raise LPVDSError(f"{out} exists and is not a folder")
    clash = [n for n in files if (out / n).exists()]
    if clash and not args.force:
        raise LPVDSError(f"{out} already has {', '.join(clash)} (--force overwrites)")
    out.mkdir(parents=True, exist_ok=True)
    for name, src in files.items():
        tmp = out / f".{name}.tmp"
        tmp.write_bytes(src.read_bytes())
        tmp.replace(out / name)
    demos = [n for n in files if n.endswith(".npz")]
    print(f"{len(files)} example files written to {out}: {', '.join(files)}"
          + (f"\nlearn one with: lpvds learn {out / demos[0]} --out model.npz" if demos else ""))
    return EXIT_OK


# -- bench ----------------------------------------------------------------------------------------
def cmd_bench(args) -> int:
    if args.png:
        extras.require("bench --png", "runtime", ("matplotlib",))
    from lpvds import benchmark
    if args.compare:
        print(benchmark.compare(*args.compare))
        return EXIT_OK
    from lpvds.data import load_demos
    from lpvds.examples import OPENBOX
    tasks = [load_demos(p) for p in (args.data or [OPENBOX])]
    try:
        ns = [int(v) for v in args.n.split(",")]
    except ValueError:
        raise LPVDSError(f"--n takes comma-separated dimensions, e.g. 7,14,28,56, not {args.n!r}") from None
    rows = []
    for n in ns:
        demos = benchmark.dataset(tasks, n)
        name = Path(tasks[0].source).stem if n == 7 else f"{n // 7} arms"
        for method in args.methods.split(","):
            if method == "monolithic" and n > args.max_monolithic_n:
                _say(args, f"n = {n}: monolithic skipped (above --max-monolithic-n {args.max_monolithic_n}; "
                           f"it grows like n^3.7)")
                continue
            extra = tuple(v for v in args.layouts.split(",") if v and v != "per-arm")
            for layout in benchmark.layouts_for(n, extra) if method == "compositional" else ["monolithic"]:
                _say(args, f"n = {n}: {method} {getattr(layout, 'name', layout)} ...")
                rows.append(benchmark.run_row(demos, name, layout, method))
                print(benchmark.table(rows[-1:]).splitlines()[-1] if len(rows) > 1 else benchmark.table(rows),
                      flush=True)
    exps = benchmark.fitted_exponents(rows)
    print("\n" + benchmark.table(rows))
    if exps:
        print("time ∝ n^k: " + ", ".join(f"{m} k = {k:.2f}" for m, k in exps.items()))
    if args.json:
        tmp = Path(str(args.json) + ".tmp")
        tmp.write_text(json.dumps({"rows": rows, "exponents": exps}, indent=1))
        tmp.replace(args.json)
        print(f"rows written to {args.json}")
    if args.png:
        print(f"plot written to {benchmark.plot(rows, args.png)}")
    return EXIT_OK


def _tls_flags(parser) -> None:
    parser.add_argument("--tls", type=Path, metavar="DIR",
                        help="mutual TLS for tls/HOST:PORT endpoints with the certificates in DIR (from `lpvds certs`)")
    parser.add_argument("--tls-name", metavar="NAME",
                        help="this machine's identity: DIR/NAME.pem and DIR/NAME-key.pem (with --tls)")


def version() -> str:
    """The installed distribution's version (importlib.metadata), else the package's own."""
    from importlib import metadata
    try:
        return metadata.version("lpvds-compose")
    except metadata.PackageNotFoundError:   # a source tree on sys.path, not installed
        from lpvds import __version__
        return __version__


class _DefaultsHelp(argparse.HelpFormatter):
    """--help shows every option's default, "(default: X)", unless its help already says it (or
    it has none: None, a flag's False)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if ("%(default)" in text or "default" in text.lower() or action.default in (None, False, argparse.SUPPRESS)
                or not action.option_strings or isinstance(action, (argparse._HelpAction, argparse._VersionAction))):
            return text
        return f"{text} (default: %(default)s)".lstrip()


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    """The defaults formatter on the parser and every subcommand's parser (also those added later)."""
    parser.formatter_class = _DefaultsHelp
    for action in parser._actions:
        if action.help is None and action.option_strings and action.default not in (None, False, argparse.SUPPRESS):
            action.help = "(default: %(default)s)"   # argparse shows no help line for help=None
        if isinstance(action, argparse._SubParsersAction):
            for sp in action.choices.values():
                _show_defaults(sp)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lpvds", description="Certified compositional LPV-DS learning.")
    p.add_argument("--version", action="version", version=f"lpvds {version()}")
    sub = p.add_subparsers(dest="command", required=True)

    lp = sub.add_parser("learn", help="learn a certified DS from demonstrations",
                        epilog="exit status: 0 certified; 3 not certified; 2 bad input (data, flags, files; "
                               "also no worker at all within --worker-timeout); 4 worker time-out: a worker "
                               "holding a subsystem sent no heartbeat or answer for --worker-timeout seconds "
                               "(or stayed busy 30 × that without delivering) and no other worker was left "
                               "(the message names the worker, the subsystem and how long it was silent); "
                               "no model is written unless the exit status is 0 or 3")
    lp.add_argument("data", type=Path, help="demonstrations: .npz, LASA .mat, libfranka .csv or a folder of .csv")
    lp.add_argument("--layout", default=None,
                    help='per-joint | per-arm | monolithic | auto (proposed from the demos) | '
                         '"groups=[[0,1,2],[3,4],[5,6]]" | a .json/.toml layout file '
                         f'(default: per-joint up to {PER_JOINT_UP_TO} joints, auto above)')
    lp.add_argument("--save-layout", type=Path, metavar="FILE",
                    help="write the layout used (e.g. the one --layout auto chose) as a JSON layout file")
    lp.add_argument("--method", default="compositional", choices=["compositional", "monolithic", "coupled", "lstsq"])
    lp.add_argument("--out", type=Path, required=True, help="model file to write (.npz)")
    lp.add_argument("--json", action="store_true", help="print one JSON object on stdout (tables go to stderr)")
    lp.add_argument("--components", default="auto", help="mixture components K per subsystem, or auto (BIC)")
    lp.add_argument("--xi", type=float, default=0.05, help="decay rate ξ in V̇ ≤ −ξV [1/s]")
    lp.add_argument("--xi-terminal", type=float, metavar="RATE",
                    help="a faster decay rate [1/s] near the target (mixture components centred within "
                         "--terminal-radius), so that motions end as briskly as demonstrated; e.g. 2")
    lp.add_argument("--terminal-radius", type=float, default=0.7, metavar="R",
                    help="radius of the terminal region in scaled units (each coordinate over its RMS distance from the target)")
    lp.add_argument("--speed", default="on", choices=["on", "off"],
                    help="speed factor σ(V) ≥ 1 of q̇ = σ f, fitted so that rollouts take as long as the demos "
                         "(keeps the certificate; default on)")
    lp.add_argument("--speed-max", type=float, default=10.0, metavar="S", help="bound on the speed factor σ")
    lp.add_argument("--gating", default="own", choices=["inputs", "own"],
                    help="what each subsystem's mixture activations read: inputs (its own joints and those it "
                         "reads) or own (its own joints alone); the certificate holds either way")
    lp.add_argument("--rounds", type=int, default=6, help="most negotiation rounds")
    lp.add_argument("--max-points", type=int, default=4000, help="most training samples (evenly thinned)")
    lp.add_argument("--seed", type=int, default=0)
    lp.add_argument("--target", help="attractor of raw .csv recordings, comma-separated [rad] "
                                     "(default: the mean final configuration of the demos that come to rest)")
    lp.add_argument("--robot", metavar="panda|NAME|URDF|none",
                    help="whose joint limits the repair of raw .csv recordings uses to find joints resting on a "
                         "limit: panda, an arm of example-robot-data (ur5, xarm7), a URDF file, or none (no limits). "
                         "Default: the robot the recordings declare in recording.json beside them (lpvds "
                         "record-demos writes one), else none; the notes say which")
    lp.add_argument("--refine-p", action="store_true",
                    help="alternate P-steps and re-fits after the solve (P otherwise stays at its Lyapunov start)")
    lp.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help="solve subsystems in N local worker processes over Zenoh on loopback "
                         "(default: the number of cores; 0: in this process)")
    lp.add_argument("--connect", help="use workers already running, reached through this Zenoh endpoint "
                                      "(e.g. tcp/127.0.0.1:7447, a router or a worker listening)")
    lp.add_argument("--zenoh-config", type=Path, help="a Zenoh JSON5 configuration (see deploy/) instead of --connect")
    lp.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help="let workers connect to this process (peer to peer), e.g. tcp/10.0.0.2:7447 (repeatable)")
    lp.add_argument("--mode", dest="zenoh_mode", default="peer", choices=["peer", "client"],
                    help="Zenoh mode with --connect (default peer; both work through an lpvds router)")
    _tls_flags(lp)
    lp.add_argument("--worker-timeout", type=float, default=10.0, metavar="SECONDS",
                    help="how long a worker holding a subsystem may stay silent (no heartbeat, no answer; "
                         "busy workers send one every second) before its work goes to another worker, and "
                         "with none left the learn fails with exit 4; also how long to wait for a first "
                         "worker (local workers: at least 60 s)")
    lp.add_argument("--rerun", action="store_true",
                    help="watch the solve live in Rerun: rounds, fits, supply-rate negotiation, μ and margins "
                         "(with --rrd FILE, --serve, or --connect rerun+http://...)")
    lp.add_argument("--rrd", type=Path, help="with --rerun: write the solve recording here (default: OUT.solve.rrd)")
    lp.add_argument("--serve", action="store_true", help="with --rerun: serve the web viewer on 127.0.0.1")
    lp.add_argument("--publish", metavar="NAME",
                    help="after writing a certified model, publish it over Zenoh on lpvds/model/NAME for "
                         "`lpvds runtime --model NAME` (through --connect EP, --listen EP or --zenoh-config FILE; "
                         "an uncertified model is never published)")
    lp.add_argument("--quiet", action="store_true")
    lp.set_defaults(run=cmd_learn)

    wp = sub.add_parser("worker", help="a subsystem worker: solves subsystems for coordinators over Zenoh")
    wp.add_argument("--connect", action="append", help="Zenoh endpoint to connect to (repeatable)")
    wp.add_argument("--listen", action="append", help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7448")
    wp.add_argument("--mode", default="peer", choices=["peer", "client"])
    wp.add_argument("--config", type=Path, help="a Zenoh JSON5 configuration (see deploy/); overrides the flags above")
    _tls_flags(wp)
    wp.add_argument("--id", help="worker id (default: host-pid)")
    wp.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1: run one worker per core)")
    wp.add_argument("--quiet", action="store_true")
    wp.set_defaults(run=cmd_worker, json=False)

    rp = sub.add_parser("router", help="a Zenoh router (a Python session in router mode)")
    rp.add_argument("--listen", action="append", default=None, help="endpoint (default tcp/127.0.0.1:7447)")
    rp.add_argument("--connect", action="append", help="other routers to connect to")
    rp.add_argument("--config", type=Path, help="a Zenoh JSON5 configuration (see deploy/)")
    _tls_flags(rp)
    rp.add_argument("--acl", type=Path, metavar="FILE",
                    help="access control by certificate name: DIR/acl.json5 written by `lpvds certs`, "
                         "or deploy/router-acl.json5 (its access_control section)")
    rp.set_defaults(run=cmd_router, json=False)

    tp = sub.add_parser("certs", help="a private CA and one TLS certificate per machine (for --tls DIR --tls-name NAME)")
    tp.add_argument("dir", type=Path, help="folder to write ca.pem, ca-key.pem, NAME.pem, NAME-key.pem and acl.json5 "
                                           "(an existing ca.pem and ca-key.pem there are reused)")
    tp.add_argument("--name", action="append", required=True,
                    help="certificate common name = identity (repeatable), e.g. router, coordinator, worker-1")
    tp.add_argument("--host", action="append", default=[], metavar="NAME=ADDR[,ADDR]",
                    help="addresses or DNS names the machine NAME is reached at (in its subjectAltName), "
                         "e.g. router=10.0.0.5; needed for the router: workers check that its certificate "
                         "names the address they connect to")
    tp.add_argument("--role", action="append", default=[], metavar="NAME=ROLE",
                    help="router, worker or coordinator, for acl.json5 (default: from the name's prefix: "
                         "worker*, coordinator*/coord*, router*)")
    tp.add_argument("--days", type=int, default=825, help="validity of the machine certificates [days]")
    tp.add_argument("--force", action="store_true", help="replace certificates of these names that exist")
    tp.set_defaults(run=cmd_certs, json=False)

    cp = sub.add_parser("check", help="independent certificate check; exit 0 only when certified")
    cp.add_argument("model", type=Path)
    cp.add_argument("data", type=Path, nargs="?", help="demonstrations: also roll out from every demo start")
    cp.add_argument("--samples", type=int, default=100_000, help="states sampled in the data's bounding box")
    cp.add_argument("--exact", action="store_true",
                    help="also prove every Theorem-2 LMI, the μ-LMI and every P_i in exact rational arithmetic")
    cp.add_argument("--json", action="store_true")
    cp.add_argument("--quiet", action="store_true")
    cp.set_defaults(run=cmd_check)

    pp = sub.add_parser("plot", help="per-joint plot of demonstrations vs DS rollouts "
                                     "(2-D: the field's streamlines over the demonstrations)")
    pp.add_argument("model", type=Path)
    pp.add_argument("data", type=Path)
    pp.add_argument("--png", type=Path, required=True)
    pp.set_defaults(run=cmd_plot, json=False)

    sp = sub.add_parser("simulate", help="drive a simulated Franka Panda with the learned DS (Rerun output)")
    sp.add_argument("model", type=Path)
    sp.add_argument("--data", type=Path, help="demonstrations: start state and the demos shown")
    sp.add_argument("--start", type=int, default=0, help="which demo's first sample to start from")
    sp.add_argument("--mode", default="plan", choices=["plan", "reactive"])
    sp.add_argument("--seconds", type=float, default=20.0, help="time limit [s] of simulated time")
    sp.add_argument("--push", type=float, metavar="T", help="apply a torque impulse at T [s] (joints 2 and 4)")
    sp.add_argument("--push-torque", type=float, default=20.0, help="[N·m]")
    sp.add_argument("--push-duration", type=float, default=0.1, help="[s]")
    out = sp.add_mutually_exclusive_group()
    out.add_argument("--rrd", type=Path, help="write the recording here (default: MODEL.sim.rrd)")
    out.add_argument("--serve", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL")
    out.add_argument("--connect", dest="rerun_url", help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    sp.add_argument("--robot", metavar="panda|baxter|g1|talos|URDF",
                    help="the simulated robot (default: the one the model's data name, else the Panda for 7 joints); "
                         "the model's joints move, the robot's other joints are locked")
    sp.add_argument("--meshes", default="light", choices=["light", "visual"],
                    help="robot meshes in the recording: light (136 KB) or the full visual ones (11 MB)")
    sp.add_argument("--allow-uncertified", action="store_true",
                    help="run a model whose certificate does not hold (learned with --method lstsq, or failing "
                         "`lpvds check`), with a warning; without it such a model is refused (exit 3)")
    sp.add_argument("--json", action="store_true")
    sp.add_argument("--quiet", action="store_true")
    sp.set_defaults(run=cmd_simulate)

    up = sub.add_parser("runtime", help="a long-running process: the simulated Panda at 1 kHz, driven by the "
                                        "certified models `lpvds learn --publish NAME` sends over Zenoh")
    up.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help="Zenoh endpoint to connect to, e.g. a router's tcp/127.0.0.1:7447 (repeatable)")
    up.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on (repeatable)")
    up.add_argument("--mode", default="peer", choices=["peer", "client"])
    up.add_argument("--config", type=Path, help="a Zenoh JSON5 configuration (see deploy/); overrides the flags above")
    _tls_flags(up)
    up.add_argument("--model", dest="name", default="default", metavar="NAME",
                    help="follow the models published under NAME (lpvds/model/NAME); targets, pushes and status "
                         "on lpvds/runtime/NAME/{target,push,status}")
    up.add_argument("--start", metavar="K|Q",
                    help="the start, at rest: K, the first model's K-th demo start (default 0), or 7 joint values "
                         "[rad], comma-separated")
    up.add_argument("--seconds", type=float, metavar="S", help="stop after S s of simulated time (default: run "
                                                               "until SIGINT or SIGTERM)")
    up.add_argument("--as-fast-as-possible", action="store_true",
                    help="do not pace the 1 kHz loop to wall-clock time (no deadlines)")
    up.add_argument("--samples", type=int, default=100_000,
                    help="states sampled by the certificate check of each received model")
    up.add_argument("--allow-uncertified", action="store_true",
                    help="accept a received model whose certificate fails the check, with a warning "
                         "(without it such a model is refused and logged)")
    up.add_argument("--rerun", action="store_true", help="stream to Rerun while it runs (--rrd, --serve or "
                                                         "--connect-viewer; --rrd alone implies it)")
    rout = up.add_mutually_exclusive_group()
    rout.add_argument("--rrd", type=Path, metavar="FILE",
                      help="record to FILE (streamed while it runs; complete, under its name, on exit)")
    rout.add_argument("--serve", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL")
    rout.add_argument("--connect-viewer", dest="rerun_url", metavar="URL",
                      help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    up.add_argument("--meshes", default="light", choices=["light", "visual"], help="robot meshes in the recording")
    up.add_argument("--json", action="store_true", help="on exit, print a JSON summary on stdout")
    up.add_argument("--quiet", action="store_true")
    up.set_defaults(run=cmd_runtime)

    bp = sub.add_parser("bench", help="compositional vs monolithic vs least squares, by state dimension")
    bp.add_argument("--n", default="7,14,28", help="dimensions, multiples of 7 (arms stacked), e.g. 7,14,28,56")
    bp.add_argument("--data", type=Path, action="append", help="tasks the arms perform (default: the built-in example)")
    bp.add_argument("--methods", default="compositional,monolithic,lstsq")
    bp.add_argument("--layouts", default="per-arm,auto",
                    help="compositional layouts above n = 7 (per-arm always; e.g. per-arm,auto,per-joint)")
    bp.add_argument("--max-monolithic-n", type=int, default=28, help="skip the monolithic method above this n")
    bp.add_argument("--json", type=Path, help="save the rows ({\"rows\": [...]})")
    bp.add_argument("--png", type=Path, help="log-log plot of time vs n with fitted exponents")
    bp.add_argument("--compare", type=Path, nargs=2, metavar=("A", "B"), help="compare two saved runs")
    bp.add_argument("--quiet", action="store_true")
    bp.set_defaults(run=cmd_bench)

    ip = sub.add_parser("ik-demos", help="task-space pose recordings -> Panda joint demonstrations (IK)")
    ip.add_argument("poses", type=Path, help="npz with ee_pos (D, T, 3) [m], ee_quat (D, T, 4) (w, x, y, z), t")
    ip.add_argument("--out", type=Path, required=True, help="joint demonstrations (.npz: q, dq, t, q_target)")
    ip.add_argument("--json", action="store_true")
    ip.add_argument("--quiet", action="store_true")
    ip.set_defaults(run=cmd_ik_demos)

    mp = sub.add_parser("demos", help="coupled demonstrations on a multi-limb robot by whole-body IK "
                                      "(carry: Baxter's two arms hold one box; reach: G1 whole-body, feet fixed)")
    mp.add_argument("task", help="carry (--robot baxter) or reach (--robot g1)")
    mp.add_argument("--robot", required=True, help="baxter (carry) or g1 (reach)")
    mp.add_argument("--out", type=Path, required=True, help="joint demonstrations (.npz: q, dq, t, q_target, names, robot, ...)")
    mp.add_argument("--demos", type=int, default=6)
    mp.add_argument("--seed", type=int, default=0)
    mp.add_argument("--json", action="store_true")
    mp.add_argument("--quiet", action="store_true")
    mp.set_defaults(run=cmd_demos)

    gp = sub.add_parser("record-demos", help="realistic raw kinesthetic recordings of a task (libfranka-style CSVs "
                                             "with rests, jitter, noise, limit stretches) for lpvds learn FOLDER")
    gp.add_argument("robot", help="ur5, panda or xarm7 (arms of example-robot-data)")
    gp.add_argument("task", help="the robot's task: ur5 wipe, panda stack, xarm7 pour")
    gp.add_argument("--out", type=Path, required=True, help="folder to create (must not exist or be empty)")
    gp.add_argument("--demos", type=int, default=9, help="demonstrations (plus two aborted recordings)")
    gp.add_argument("--seed", type=int, default=0)
    gp.add_argument("--json", action="store_true", help="print recording.json's content on stdout")
    gp.add_argument("--quiet", action="store_true")
    gp.set_defaults(run=cmd_record_demos)

    kp = sub.add_parser("stack", help="several arms side by side: one (7·arms)-D data set from task demos")
    kp.add_argument("tasks", type=Path, nargs="+", help="demonstrations of each task (arm a does task a mod T)")
    kp.add_argument("--arms", type=int, required=True)
    kp.add_argument("--offset", type=float, default=2.0, metavar="S", help="each arm starts up to S s late")
    kp.add_argument("--sessions", type=int, help="number of demos of the stacked set (default: as many as a task has)")
    kp.add_argument("--coupling", type=float, default=0.0, metavar="C",
                    help="weak chain coupling: arm a follows C × arm a−1's distance to its target")
    kp.add_argument("--seed", type=int, default=0)
    kp.add_argument("--out", type=Path, required=True, help="stacked demonstrations (.npz)")
    kp.add_argument("--quiet", action="store_true")
    kp.set_defaults(run=cmd_stack, json=False)

    dp = sub.add_parser("demo", help="learn, check, plot and simulate the built-in openbox example")
    dp.add_argument("--out", type=Path, default=Path("lpvds-demo"), help="folder for the outputs")
    dp.add_argument("--layout", default="per-joint")
    dp.set_defaults(run=cmd_demo, json=False)

    fp = sub.add_parser("deploy-files", help="the shipped deployment files (Zenoh configurations, ACL, systemd "
                                             "units): list them, print one, or copy them all to DIR")
    fp.add_argument("dir", type=Path, nargs="?", help="copy every file here (folders as shipped, e.g. systemd/)")
    fp.add_argument("--print", dest="print_name", metavar="NAME", help="print one file, e.g. router-acl.json5")
    fp.add_argument("--force", action="store_true", help="with DIR: overwrite files already there")
    fp.set_defaults(run=cmd_deploy_files, json=False)

    ep = sub.add_parser("examples", help="the built-in example data (the Panda openbox demonstrations): list "
                                         "them, or copy them to DIR (from an installed wheel too)")
    ep.add_argument("dir", type=Path, nargs="?", help="folder to copy them to (made if missing)")
    ep.add_argument("--force", action="store_true", help="with DIR: overwrite files already there")
    ep.set_defaults(run=cmd_examples, json=False)
    _show_defaults(p)
    return p


class _ReaderMayLeave(io.TextIOBase):
    """sys.stdout for a command whose reader may go away (`lpvds learn ... | head -3`): the rest of
    the output is dropped (standard output becomes /dev/null) and the work, its files included, is
    finished as if nobody had left."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._drop()
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._drop()

    def _drop(self) -> None:
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, self._stream.fileno())
        os.close(null)

    def fileno(self) -> int:
        return self._stream.fileno()

    def isatty(self) -> bool:
        return self._stream.isatty()

    @property
    def encoding(self):
        return self._stream.encoding


def main(argv: list[str] | None = None) -> int:
    stdout = sys.stdout
    if hasattr(stdout, "fileno") and not isinstance(stdout, _ReaderMayLeave):
        try:
            stdout.fileno()
            sys.stdout = _ReaderMayLeave(stdout)
        except (OSError, ValueError, io.UnsupportedOperation):   # a captured stream without a descriptor
            pass
    try:
        return _main(argv)
    finally:
        sys.stdout = stdout


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "router" and not args.listen:
        args.listen = ["tcp/127.0.0.1:7447"]
    try:
        return args.run(args)
    except extras.MissingExtra as e:
        print(e, file=sys.stderr)
        return EXIT_ERROR
    except Stopped as e:
        print(f"lpvds {args.command}: stopped by {e.name}", file=sys.stderr)
        return e.exit_code
    except ImportError as e:  # an extra's module that a pre-check did not foresee
        missing = extras.from_import_error(args.command, e)
        if missing is None:
            raise
        print(missing, file=sys.stderr)
        return EXIT_ERROR
    except (LPVDSError, OSError) as e:
        print(f"lpvds {args.command}: error: {e}", file=sys.stderr)
        return getattr(e, "exit_code", EXIT_ERROR)   # coordinator.backend.WorkerTimeout: EXIT_TIMEOUT
    except KeyboardInterrupt:
        print(f"lpvds {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
