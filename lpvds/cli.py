"""The ``lpvds`` command: learn, check, plot, demo, worker, router. Argument parsing and printing only."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from lpvds.errors import LPVDSError

EXIT_OK, EXIT_ERROR, EXIT_NOT_CERTIFIED = 0, 2, 3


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


# -- learn ----------------------------------------------------------------------------------------
def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def cmd_learn(args) -> int:
    from lpvds.data import load_demos
    from lpvds.learner import LPVDS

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
    demos = load_demos(args.data, **kw)
    for note in demos.notes:
        _say(args, f"data: {note}")

    def on_round(r):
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
        rec, viewer = _rerun_target(args, Path(args.out).with_suffix(".solve.rrd"))
        round_logger = RoundLogger(rec)

    def on_round_all(r):
        on_round(r)
        if round_logger:
            round_logger(r)

    n_comp = args.components if args.components == "auto" else int(args.components)
    learner = LPVDS(args.layout, args.method, n_components=n_comp, xi=args.xi, max_points=args.max_points,
                    max_rounds=args.rounds, seed=args.seed, on_round=on_round_all, refine_p=args.refine_p,
                    xi_terminal=args.xi_terminal, terminal_radius=args.terminal_radius)
    args.connect = zenoh_connect
    distributed = args.method == "compositional" and (args.connect or args.zenoh_config or args.workers > 0)
    if distributed:
        _fit_distributed(args, learner, demos)
    else:
        learner.fit_demos(demos)
    model, cert, tm = learner.model_, learner.certificate_, learner.timings_
    if learner.auto_layout_ is not None:
        _say(args, learner.auto_layout_.describe(tuple(demos.names)))
    if args.save_layout is not None:
        _write_atomic(Path(args.save_layout), json.dumps(learner.layout_.to_dict(), indent=1) + "\n")
        _say(args, f"layout written to {args.save_layout} (use it with --layout {args.save_layout})")
    model.provenance["box"] = [np.min(np.concatenate(demos.x), 0).tolist(), np.max(np.concatenate(demos.x), 0).tolist()]
    model.provenance["starts"] = [x[0].tolist() for x in demos.x]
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
         f"fit relative error {learner.fit_rel_error_:.4f}  MSE {learner.mse_:.4g}  ({args.method}, {learner.layout_.name}, "
         f"{len(learner.rounds_)} rounds)",
         f"time: data {tm.data_s:.3f} s, mixtures {tm.mixtures_s:.3f} s, subsystem solves {tm.solves_s:.3f} s, "
         f"composition {tm.composition_s:.3f} s, check {tm.check_s:.3f} s  (learn {tm.total_s:.3f} s; "
         f"+ {tm.imports_s + getattr(args, 'startup_s', 0.0):.2f} s start-up: importing and warming cvxpy, scikit-learn)",
         f"model written to {args.out}")
    if args.json:
        print(_json({"certified": cert.certified, "fit_rel_error": learner.fit_rel_error_, "mse": learner.mse_,
                     "margin": cert.margin, "wall_s": wall, "learn_s": tm.total_s, "rounds": len(learner.rounds_),
                     "n": model.n, "method": args.method, "layout": learner.layout_.name, "subsystems": rows,
                     "timings": {"imports_s": tm.imports_s, "data_s": tm.data_s, "mixtures_s": tm.mixtures_s, "solves_s": tm.solves_s,
                                 "composition_s": tm.composition_s, "check_s": tm.check_s},
                     "round_history": [{"round": r.round, "fit": r.fit, "certified_fit": r.certified_fit,
                                        "primal": r.primal, "dual": r.dual, "margin": r.margin, "wall_s": r.wall_s} for r in learner.rounds_],
                     "certificate": {k: v for k, v in cert.to_dict().items() if k != "failures"},
                     "failures": list(cert.failures), "out": str(args.out)}))
    if rec is not None:
        _finish_rerun(args, rec, viewer)
    return EXIT_OK if cert.certified else EXIT_NOT_CERTIFIED


def _zenoh_conf(mode: str, listen: list[str], connect: list[str], config: Path | None = None):
    """A zenoh.Config: from a JSON5 file (see deploy/), else loopback-safe defaults and the flags."""
    import zenoh
    from lpvds.wire import zenoh_config_json
    zenoh.init_log_from_env_or("error")
    if config is not None:
        if not Path(config).is_file():
            raise LPVDSError(f"Zenoh configuration {config} does not exist")
        try:
            return zenoh.Config.from_file(str(config))
        except Exception as e:
            raise LPVDSError(f"Zenoh configuration {config}: {e}") from None
    return zenoh.Config.from_json5(zenoh_config_json(mode=mode, listen=listen, connect=connect))


def _fit_distributed(args, learner, demos) -> None:
    """The job over Zenoh: workers already running (--connect) or N local ones (--workers)."""
    import zenoh
    from coordinator.backend import ZenohSubsystems
    from coordinator.local_workers import LocalWorkers, free_loopback_port
    from lpvds.learner import import_solvers

    events = lambda msg: _say(args, f"coordinator: {msg}")
    workers = None
    if args.connect or args.zenoh_config:
        conf = _zenoh_conf("peer", [], [args.connect] if args.connect else [], args.zenoh_config)
        wait = args.worker_timeout
    else:
        endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        conf, wait = _zenoh_conf("peer", [endpoint], []), max(args.worker_timeout, 60.0)
        args.startup_s = import_solvers()  # the forked workers inherit them
        workers = LocalWorkers(args.workers, endpoint, fork=True)  # before this process opens a session
        _say(args, f"coordinator: started {args.workers} local workers on {endpoint}")
    with zenoh.open(conf) as session:
        try:
            backend = ZenohSubsystems(session, wait_for_workers=wait, on_event=events)
            if workers is not None:  # wait for all local workers (that are still running) to spread the work
                deadline = time.monotonic() + wait
                while (len(backend.live_workers()) < sum(p.poll() is None for p in workers.procs)
                       and time.monotonic() < deadline):
                    time.sleep(0.02)
            _say(args, f"coordinator: job {backend.job}, {len(backend.live_workers())} workers")
            learner.backend = backend
            try:
                learner.fit_demos(demos)
            finally:
                backend.close()
        finally:
            if workers is not None:
                workers.stop()


# -- worker, router -------------------------------------------------------------------------------
def cmd_worker(args) -> int:
    from subsystem_worker.worker import serve
    conf = _zenoh_conf(args.mode, args.listen or [], args.connect or [], args.config)
    serve(conf, worker_id=args.id, log=(lambda *a, **k: None) if args.quiet else print, threads=args.threads)
    return EXIT_OK


def cmd_router(args) -> int:
    import signal
    import threading
    import zenoh
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(_zenoh_conf("router", args.listen, args.connect or [], args.config)):
        print(f"lpvds router: listening on {'the endpoints of ' + str(args.config) if args.config else ', '.join(args.listen)}",
              flush=True)
        stop.wait()
    return EXIT_OK


# -- simulate -------------------------------------------------------------------------------------
def _rerun_target(args, default_rrd: Path):
    """(recording, viewer) for --rrd / --serve / --connect URL."""
    from runtime import viz
    if getattr(args, "serve", False):
        from runtime.serve import WebViewer
        viewer = WebViewer()
        return viz.open_recording(connect=viewer.grpc_url), viewer
    url = getattr(args, "rerun_url", None)
    if url:
        return viz.open_recording(connect=url), None
    return viz.open_recording(rrd=args.rrd or default_rrd), None


def _finish_rerun(args, rec, viewer) -> Path | None:
    from runtime import viz
    path = viz.close_recording(rec)
    if path is not None:
        _say(args, f"rerun recording written to {path}  (open it with: rerun {path})")
    if viewer is not None:
        print(f"rerun web viewer: {viewer.web_url}   (Ctrl-C stops it)", file=sys.stderr if args.json else sys.stdout,
              flush=True)
        try:
            while viewer.proc.poll() is None:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            viewer.stop()
    return path


def cmd_simulate(args) -> int:
    from lpvds.model import Model
    from runtime import viz
    from runtime.robot import load_panda
    from runtime.simulation import Push, simulate

    model = Model.load(args.model)
    if model.n != 7:
        raise LPVDSError(f"{args.model} is a {model.n}-D model; the simulated Panda has 7 joints")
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
    robot = load_panda()
    if np.any(q0 < robot.q_min) or np.any(q0 > robot.q_max):
        raise LPVDSError("the start configuration is outside the Panda's joint limits")
    push = None
    if args.push is not None:
        tau = np.zeros(7)
        tau[[1, 3]] = args.push_torque
        push = Push(args.push, tau, args.push_duration)
    result = simulate(robot, model.f, q0, model.target, mode=args.mode, seconds=args.seconds, push=push)
    rec, viewer = _rerun_target(args, Path(args.model).with_suffix(".sim.rrd"))
    viz.log_joint_series(rec, demos, result)
    viz.log_task_space(rec, robot, demos, result, meshes=args.meshes)
    summary = result.summary()
    _say(args, f"{args.mode}: {'converged' if result.converged else 'NOT converged'} after {summary['sim_seconds']:.2f} s "
               f"simulated; final error {result.final_error_rad:.2e} rad, tracking RMS {result.tracking_rms_rad:.2e} rad, "
               f"max |τ|/τ_max {result.max_torque_ratio:.2f}, realtime factor {result.realtime_factor:.0f}")
    if args.json:
        print(_json({**summary, "mode": args.mode, "rrd": str(args.rrd or Path(args.model).with_suffix(".sim.rrd"))
                     if not (args.serve or args.rerun_url) else None}))
    _finish_rerun(args, rec, viewer)
    return EXIT_OK  # a run that did not converge within --seconds is reported ("converged": false), not an error


# -- check ----------------------------------------------------------------------------------------
def cmd_check(args) -> int:
    from lpvds.certificate import check
    from lpvds.model import Model

    model = Model.load(args.model)
    demos = q = None
    box = model.provenance.get("box")
    if args.data:
        from lpvds.data import load_demos
        demos = load_demos(args.data)
        if demos.n != model.n:
            raise LPVDSError(f"{args.data} has {demos.n} coordinates, the model {model.n}")
        q = np.concatenate(demos.x)
        box = None
    cert = check(model, q, n_samples=args.samples, box=(np.array(box[0]), np.array(box[1])) if box else None)
    out = {"certified": cert.certified, "margin": cert.margin, **{k: v for k, v in cert.to_dict().items() if k not in ("certified", "margin")}}
    out["failures"] = list(cert.failures)
    lines = [f"{'certified' if cert.certified else 'NOT CERTIFIED'}: margin {cert.margin:.3g}",
             f"  Theorem-2 LMIs λmax per subsystem: {', '.join(f'{v:.3g}' for v in cert.lmi_max)}",
             f"  μ-LMI λmax {cert.composition_max:.3g}; min λ(P_i) {min(cert.p_min):.3g}; min μ {cert.mu_min:.3g}",
             f"  worst (V̇+ξV)/V: data {_finite(cert.vdot_data_max)}, {cert.n_samples} samples {_finite(cert.vdot_sample_max)}",
             *[f"  - {f}" for f in cert.failures]]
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
    if args.json:
        print(_json(out))
    return EXIT_OK if cert.certified else EXIT_NOT_CERTIFIED


# -- plot -----------------------------------------------------------------------------------------
def cmd_plot(args) -> int:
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
def cmd_demo(args) -> int:
    """Learn on the built-in example, check the certificate, plot the rollouts, simulate the Panda."""
    from lpvds.examples import OPENBOX

    out = Path(args.out)
    model_path, png = out / "openbox-model.npz", out / "openbox-rollouts.png"
    base = argparse.Namespace(json=False, quiet=False)
    rrd = out / "openbox-sim.rrd"
    learn = argparse.Namespace(**vars(base), data=OPENBOX, layout=args.layout, method="compositional",
                               out=model_path, components="auto", xi=0.05, xi_terminal=2.0, terminal_radius=0.7,
                               rounds=6, max_points=4000, seed=0,
                               workers=os.cpu_count() or 1, connect=None, zenoh_config=None, worker_timeout=10.0,
                               rerun=False, rrd=None, serve=False, refine_p=False, target=None, save_layout=None)
    rc = cmd_learn(learn)
    print()
    rc = max(rc, cmd_check(argparse.Namespace(**vars(base), model=model_path, data=OPENBOX, samples=100_000)))
    cmd_plot(argparse.Namespace(model=model_path, data=OPENBOX, png=png))
    print()
    cmd_simulate(argparse.Namespace(**vars(base), model=model_path, data=OPENBOX, start=0, mode="plan", seconds=20.0,
                                    push=None, push_torque=20.0, push_duration=0.1, rrd=rrd, serve=False, rerun_url=None,
                                    meshes="visual"))
    print(f"\ndemo outputs in {out}/: {model_path.name} (model), {png.name} (demos in red, DS rollouts in blue), "
          f"{rrd.name} (the simulated Panda: rerun {rrd})")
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


def cmd_ik_demos(args) -> int:
    """Task-space recordings (npz: ee_pos (D, T, 3) [m], ee_quat (D, T, 4) (w, x, y, z), t or dt)
    → Panda joint demonstrations (npz: q, dq, t, q_target, ee_pos, ee_quat), written atomically."""
    import warnings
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


# -- bench ----------------------------------------------------------------------------------------
def cmd_bench(args) -> int:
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lpvds", description="Certified compositional LPV-DS learning.")
    sub = p.add_subparsers(dest="command", required=True)

    lp = sub.add_parser("learn", help="learn a certified DS from demonstrations")
    lp.add_argument("data", type=Path, help="demonstrations: .npz, LASA .mat, libfranka .csv or a folder of .csv")
    lp.add_argument("--layout", default="per-joint",
                    help='per-joint | per-arm | monolithic | auto (proposed from the demos) | '
                         '"groups=[[0,1,2],[3,4],[5,6]]" | a .json/.toml layout file')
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
    lp.add_argument("--rounds", type=int, default=6, help="most negotiation rounds")
    lp.add_argument("--max-points", type=int, default=4000, help="most training samples (evenly thinned)")
    lp.add_argument("--seed", type=int, default=0)
    lp.add_argument("--target", help="attractor of raw .csv recordings, comma-separated [rad] "
                                     "(default: the mean final configuration of the demos that come to rest)")
    lp.add_argument("--refine-p", action="store_true",
                    help="alternate P-steps and re-fits after the solve (P otherwise stays at its Lyapunov start)")
    lp.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help="solve subsystems in N local worker processes over Zenoh on loopback "
                         "(default: the number of cores; 0: in this process)")
    lp.add_argument("--connect", help="use workers already running, reached through this Zenoh endpoint "
                                      "(e.g. tcp/127.0.0.1:7447, a router or a worker listening)")
    lp.add_argument("--zenoh-config", type=Path, help="a Zenoh JSON5 configuration (see deploy/) instead of --connect")
    lp.add_argument("--worker-timeout", type=float, default=10.0,
                    help="seconds to wait for a first worker before failing")
    lp.add_argument("--rerun", action="store_true",
                    help="watch the solve live in Rerun: rounds, fits, supply-rate negotiation, μ and margins "
                         "(with --rrd FILE, --serve, or --connect rerun+http://...)")
    lp.add_argument("--rrd", type=Path, help="with --rerun: write the solve recording here (default: OUT.solve.rrd)")
    lp.add_argument("--serve", action="store_true", help="with --rerun: serve the web viewer on 127.0.0.1")
    lp.add_argument("--quiet", action="store_true")
    lp.set_defaults(run=cmd_learn)

    wp = sub.add_parser("worker", help="a subsystem worker: solves subsystems for coordinators over Zenoh")
    wp.add_argument("--connect", action="append", help="Zenoh endpoint to connect to (repeatable)")
    wp.add_argument("--listen", action="append", help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7448")
    wp.add_argument("--mode", default="peer", choices=["peer", "client"])
    wp.add_argument("--config", type=Path, help="a Zenoh JSON5 configuration (see deploy/); overrides the flags above")
    wp.add_argument("--id", help="worker id (default: host-pid)")
    wp.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1: run one worker per core)")
    wp.add_argument("--quiet", action="store_true")
    wp.set_defaults(run=cmd_worker, json=False)

    rp = sub.add_parser("router", help="a Zenoh router (a Python session in router mode)")
    rp.add_argument("--listen", action="append", default=None, help="endpoint (default tcp/127.0.0.1:7447)")
    rp.add_argument("--connect", action="append", help="other routers to connect to")
    rp.add_argument("--config", type=Path, help="a Zenoh JSON5 configuration (see deploy/)")
    rp.set_defaults(run=cmd_router, json=False)

    cp = sub.add_parser("check", help="independent certificate check; exit 0 only when certified")
    cp.add_argument("model", type=Path)
    cp.add_argument("data", type=Path, nargs="?", help="demonstrations: also roll out from every demo start")
    cp.add_argument("--samples", type=int, default=100_000, help="states sampled in the data's bounding box")
    cp.add_argument("--json", action="store_true")
    cp.add_argument("--quiet", action="store_true")
    cp.set_defaults(run=cmd_check)

    pp = sub.add_parser("plot", help="per-joint plot of demonstrations vs DS rollouts")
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
    sp.add_argument("--meshes", default="light", choices=["light", "visual"],
                    help="robot meshes in the recording: light (136 KB) or the full visual ones (11 MB)")
    sp.add_argument("--json", action="store_true")
    sp.add_argument("--quiet", action="store_true")
    sp.set_defaults(run=cmd_simulate)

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
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "router" and not args.listen:
        args.listen = ["tcp/127.0.0.1:7447"]
    try:
        return args.run(args)
    except (LPVDSError, OSError) as e:
        print(f"lpvds {args.command}: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"lpvds {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
