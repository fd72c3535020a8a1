"""The runtime as a process: the simulated robot driven by certified models that arrive over Zenoh.

``lpvds runtime`` subscribes to ``lpvds/model/NAME`` (``lpvds learn --publish NAME`` publishes
there; :func:`lpvds.wire.encode_model`), re-checks every model's certificate itself
(:func:`lpvds.certificate.check`, the check ``lpvds check`` runs, on states sampled in the box the
message carries) and refuses one that fails. An accepted model is swapped in while the robot moves:
the commanded velocity is blended from the old field to the new one over ``blend_s`` (a C¹ ramp),
and until the commanded torque has caught up with the new field's it is rate-limited to half of
libfranka's torque rate limit a step (``STEP_BUDGET_NM``), as libfranka's limitRate does: no jump, and
the new field takes over as fast as that allows.

The loop is the reactive mode of :mod:`runtime.simulation` (q̇_d = f(q), τ = 2D(q̇_d − q̇) + g + Cq̇,
``reactive_torque`` and ``advance``), at 1 kHz paced to wall-clock time (each step's deadline is
start + k·dt; a step that ends after its deadline is a miss) or as fast as it goes. Targets
(``.../target``: the field is shifted so that its attractor is the new q*, which leaves the
certificate intact) and pushes (``.../push``: an external torque for a while) arrive on
``lpvds/runtime/NAME/``; the status (model in use, deadline misses, step time p50/p99) is
published on ``lpvds/runtime/NAME/status`` at 5 Hz. Every message is decoded by :mod:`lpvds.wire`
(schema, version, every field checked); a malformed one is refused and logged.

The robot: any of ``runtime.robot.load_robot`` (the Panda, Baxter, G1, Talos, a URDF), with the
joints the models cover (the others locked) and its gains (``runtime.robot.impedance_gains``).

Rerun, while it runs (decimated): the joint series and control/torque at 100 Hz, the meshes at
~33 Hz, runtime/* (distance to the target, step time, deadline misses) and runtime/log (swaps,
refusals, targets, pushes), sent in batches every 0.1 s from a thread of their own. The Panda's
joints are joints/j{k}/robot; any other robot's are joints/{limb}/robot (a line per joint) with its
meshes from Pinocchio's visual model, every end effector's path so far and the plan of each field
swapped in (``runtime.limbs.RobotLog``).
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from lpvds import wire
from lpvds.certificate import CHECK_SAMPLES
from lpvds.errors import LPVDSError, WireError
from lpvds.transport import keys
from lpvds.runtime.simulation import PEAK_CAP, speed_cap, trackable   # the DS no faster than the loop tracks

BLEND_S = 0.08               # [s] a swapped-in model (or target) takes over the commanded velocity in this time,
                             # its torque rate-limited to STEP_BUDGET_NM a step until it has caught up
#: libfranka's torque rate limit (franka/rate_limiting.h, kMaxTorqueRate): 1000 N·m/s, 1 N·m per 1 kHz step
TORQUE_RATE_LIMIT = 1000.0
STEP_BUDGET_NM = 0.5         # [N·m] a blend's own share of a step: half of what libfranka allows
LOG_RATE = 100.0             # [Hz] joint series and torques in Rerun
MESH_EVERY = 3               # of the LOG_RATE samples: meshes at ~33 Hz
STATUS_S = 0.2               # [s] between status messages
SAY_EVERY_S = 10.0           # [s] between status lines on the terminal
RING = 1 << 16               # step times kept for p50/p99 (the last 65 s at 1 kHz)


@dataclass
class Field:
    """The DS in use: a model whose attractor is moved to ``target`` (f(q − target + q*)); the loop commands it
    no faster than it tracks (``runtime.simulation.trackable``). target (N,) [rad]: on all the robot's joints. chain: a
    ``runtime.chain.ClosedChain`` when the model is in a grasp's coordinates (``field_of`` puts the target on
    the grasp): the DS moves the free joints, the follower's keep the grasp."""

    model: object
    seq: int
    source: str
    target: np.ndarray
    chain: object = None
    peak: float | None = None   # [rad/s] the loop's cap on ‖q̇_d‖ (``runtime.simulation.speed_cap``; None: none)

    def __call__(self, q: np.ndarray) -> np.ndarray:
        chain = self.chain
        if chain is None:
            return self.model.f(q - self.target + self.model.target)
        return chain.velocity(q, self.model.f(q[chain.free] - self.target[chain.free] + self.model.target))

    def grad(self, q: np.ndarray) -> np.ndarray | None:
        """∇V at q (N,), V the model's Lyapunov function moved with the target (``trackable`` slows the DS along
        V's level sets first); None for a model in a grasp's coordinates (its V is on the free joints: scaled as
        a whole, the follower's joints keep the grasp)."""
        return None if self.chain is not None else self.model.dV(q - self.target + self.model.target)


def field_of(model, seq: int, source: str, target: np.ndarray | None, chain=None) -> Field:
    """The Field of a model toward ``target`` (N,) [rad] (None: the model's own attractor). For a model in a
    grasp's coordinates, the target's free joints, the follower's by the grasp's IK (continued from the
    model's attractor)."""
    if chain is None:   # capped at PEAK_CAP × the demonstrated peak (a grasp model's is on its free joints: none)
        return Field(model, seq, source, model.target if target is None else np.asarray(target, float), None,
                     speed_cap(model))
    q_t = chain.q_target if target is None else chain.start_joints(np.asarray(target, float)[chain.free])
    return Field(model, seq, source, q_t, chain)


@dataclass
class Swap:
    """One swap (model or target): when, and the torque steps around it [N·m]: the largest per-step
    change during the blend (``jump``), the largest in the 256 ms before it (``before``), and the
    step an instant swap would have made (``instant``, 2D·|f_new − f_old| at the swap)."""

    what: str
    seq: int
    t: float
    speed: float
    distance: float
    instant: float
    before: float = 0.0
    blend_s: float = BLEND_S
    jump: float = 0.0
    done: bool = False

    def to_dict(self) -> dict:
        """JSON form: t [s], speed_rad_s [rad/s], distance_rad [rad], torques [N·m], blend_s [s]."""
        return {"what": self.what, "seq": self.seq, "t": self.t, "speed_rad_s": self.speed,
                "distance_rad": self.distance, "torque_jump_nm": self.jump, "torque_step_before_nm": self.before,
                "instant_swap_nm": self.instant, "blend_s": self.blend_s}


@dataclass
class Stats:
    """The loop's timing: steps, deadline misses, the worst lateness [s] and the last RING step times [s]."""

    steps: int = 0
    misses: int = 0
    worst_late_s: float = 0.0
    times: np.ndarray = field(default_factory=lambda: np.zeros(RING))

    def record(self, k: int, seconds: float) -> None:
        """Keep step k's duration [s] (a ring of RING)."""
        self.times[k % RING] = seconds

    def percentiles(self) -> tuple[float, float]:
        """p50, p99 of the step times kept [µs] (nan before the first step)."""
        n = min(self.steps, RING)
        if n == 0:
            return float("nan"), float("nan")
        p50, p99 = np.percentile(self.times[:n], [50, 99])
        return float(p50 * 1e6), float(p99 * 1e6)


def runtime_robot(robot=None, joints=None):
    """The robot the runtime drives: ``None`` or ``"panda"``: the Panda's 7 joints (libfranka's gains);
    a name of ``runtime.robot.ROBOTS`` (baxter, g1, talos, ur5, xarm7) or a URDF file: that robot,
    fixed base (the humanoids' pelvis), with its default joints or ``joints`` (names, in the URDF's
    order; a comma-separated string too), every other joint locked at the reference posture, its
    limits, armature and gains (``runtime.robot.load_robot``). Raises LPVDSError for an unknown robot
    or joint."""
    from lpvds.runtime.robot import load_panda, load_robot
    if isinstance(joints, str):
        joints = tuple(j.strip() for j in joints.split(",") if j.strip())
    if robot is None or str(robot) == "panda":
        panda = load_panda()
        if joints and tuple(joints) != panda.joint_names:
            raise LPVDSError(f"--joints: the Panda runtime drives {', '.join(panda.joint_names)}")
        return panda
    return load_robot(robot, joints=tuple(joints) if joints else None)


def certify(model, box, n_samples: int = CHECK_SAMPLES):
    """The certificate check ``lpvds check`` runs (no data: states sampled in ``box`` = (lo, hi), each (n,) [rad])."""
    from lpvds.certificate import check
    return check(model, None, n_samples=n_samples, box=box)


class Runtime:
    """The loop's state and one step of it; other threads talk to it through ``inbox`` only.

    robot: a runtime.robot.Robot; q0 (n,) [rad]: the start, at rest; dt [s]; ds_rate [Hz]: how often the
    DS is asked (zero-order hold in between, as ``simulate``); say(line): where event lines go."""

    def __init__(self, robot, q0: np.ndarray, first: Field, *, dt: float = 1e-3, ds_rate: float = 200.0,
                 blend_s: float = BLEND_S, say=print, tol: float = 1e-3):
        self.robot, self.dt, self.blend_s, self.say, self.tol = robot, dt, blend_s, say, tol
        self.q, self.v = np.array(q0, float), np.zeros(len(q0))
        self.tau = np.zeros(len(q0))
        self.field, self.old, self.blend_t0, self.blend_T = first, None, 0.0, blend_s
        self.ds_every = max(1, int(round(1.0 / (ds_rate * dt))))
        self.vd = np.zeros(len(q0))
        self.push_tau, self.push_until = None, -1.0
        self.user_target: np.ndarray | None = None
        self.k, self.t = 0, 0.0
        self.inbox: queue.Queue = queue.Queue()
        self.pending: list = []          # fields waiting for the blend in progress to end
        self.swaps: list[Swap] = []
        self.dtau = np.zeros(256)        # per-step torque changes [N·m], the last 256 ms (for Swap.before)
        self.stats = Stats()
        self.samples: deque = deque()    # (t, q, tau, distance) at LOG_RATE, taken by the logger thread
        self.sampling = False            # set by LiveLogger.start (nothing kept without a logger)
        self.log_every = max(1, int(round(1.0 / (LOG_RATE * dt))))
        self.reached = False
        self.accepted = 1
        self.refused = 0
        self.recorder = None             # a runtime.corrections.CorrectionRecorder: pushes kept as demonstrations
        self.clipping = False            # the swap's torque rate limit is holding τ back

    @property
    def target(self) -> np.ndarray:
        """The attractor of the field in use, (n,) [rad]."""
        return self.field.target

    def _command(self, field: Field) -> np.ndarray:
        """The velocity the loop commands from ``field`` at the robot's state, (n,) [rad/s]: no faster than
        it tracks (``runtime.simulation.trackable``, within the joints' velocity limits)."""
        return trackable(field(self.q), self.q - field.target, v_max=self.robot.v_max, grad=lambda: field.grad(self.q),
                         peak=field.peak)

    def _begin_swap(self, new: Field, what: str) -> None:
        from lpvds.runtime.simulation import REACTIVE_RATE, mass_matrix
        old = self.field
        jump = self._command(new) - self.vd   # the command's change [rad/s]
        inst = float(np.max(np.abs(mass_matrix(self.robot, self.q) @ (REACTIVE_RATE * jump))))   # its torque [N·m]
        # a fast ramp, the torque rate-limited meanwhile (step): a longer ramp would follow the old field for
        # longer, and a robot moving fast would overshoot the new target by that much more
        self.blend_T = self.blend_s
        self.old, self.field, self.blend_t0 = old, new, self.t
        before = float(self.dtau[:min(self.k, len(self.dtau))].max(initial=0.0))
        sw = Swap(what, new.seq, self.t, float(np.linalg.norm(self.v)), float(np.linalg.norm(self.q - new.target)),
                  inst, before, self.blend_T)
        self.swaps.append(sw)
        self.reached = False

    def _take_inbox(self) -> None:
        while True:
            try:
                kind, payload = self.inbox.get_nowait()
            except queue.Empty:
                return
            if kind == "model":   # its own attractor, unless a target was sent: then that one
                self.pending.append(("model", field_of(payload.model, payload.seq, payload.source, self.user_target,
                                                       payload.chain)))
            elif kind == "target":
                self.user_target = payload
                latest = self.pending[-1][1] if self.pending else self.field
                self.pending.append(("target", field_of(latest.model, latest.seq, latest.source, payload,
                                                        latest.chain)))
            elif kind == "push":
                tau, dur = payload
                self.push_tau, self.push_until = tau, self.t + dur

    def step(self) -> None:
        """One control step: τ from the blended DS, then the plant over dt."""
        from lpvds.runtime.simulation import advance, reactive_torque
        k = self.k
        if k % 10 == 0:
            self._take_inbox()
        blending = self.old is not None
        if not blending and self.pending:
            what, new = self.pending.pop(0)
            self._begin_swap(new, what)
            blending = True
        if k % self.ds_every == 0 or blending:
            vd = self._command(self.field)
            if blending:
                a = min(1.0, (self.t - self.blend_t0) / self.blend_T)
                a = 0.5 - 0.5 * np.cos(np.pi * a)          # C¹ ramp 0 → 1
                vd = (1.0 - a) * self._command(self.old) + a * vd
                if self.t - self.blend_t0 >= self.blend_T:
                    self.old = None
            self.vd = vd
        tau = reactive_torque(self.robot, self.q, self.v, self.vd)
        if self.swaps and (not self.swaps[-1].done or self.clipping):
            # during a swap, and until the torque has caught up, rate-limited as libfranka's limitRate does:
            # at most the blend's budget a step (or the loop's own steps before the swap, when larger, up to
            # libfranka's limit)
            lim = max(STEP_BUDGET_NM, min(self.swaps[-1].before, TORQUE_RATE_LIMIT * self.dt))
            change = tau - self.tau
            self.clipping = bool(np.any(np.abs(change) > lim))
            tau = self.tau + np.clip(change, -lim, lim)
        step = float(np.max(np.abs(tau - self.tau))) if k else 0.0
        self.dtau[k % len(self.dtau)] = step
        if self.swaps and not self.swaps[-1].done:
            sw = self.swaps[-1]
            sw.jump = max(sw.jump, step)
            if self.t - sw.t >= sw.blend_s + 0.02 and not self.clipping:
                sw.done = True
                self.say(f"{sw.what} #{sw.seq} in use after a {sw.blend_s * 1e3:.0f} ms blend: torque step at the "
                         f"swap ≤ {sw.jump:.3g} N·m (before it ≤ {sw.before:.3g}; an instant swap: {sw.instant:.3g}; "
                         f"libfranka allows {TORQUE_RATE_LIMIT * self.dt:.3g}); "
                         f"at t = {sw.t:.3f} s, ‖q̇‖ {sw.speed:.3g} rad/s, {sw.distance:.3g} rad from its target")
        self.tau = tau
        ext = self.push_tau if self.t < self.push_until else None
        if self.recorder is not None:
            self.recorder.step(self.t, self.q, self.v, None if ext is None else (ext, self.push_until), self.field)
        if self.sampling and k % self.log_every == 0:
            self.samples.append((self.t, self.q.copy(), tau.copy(), float(np.linalg.norm(self.q - self.target))))
        self.q, self.v = advance(self.robot, self.q, self.v, tau, self.dt, ext)
        self.k, self.t = k + 1, (k + 1) * self.dt
        if k % 100 == 0 and not self.reached and np.linalg.norm(self.q - self.target) <= self.tol:
            self.reached = True
            self.say(f"reached the target of #{self.field.seq} at t = {self.t:.2f} s (within {self.tol:g} rad)")

    def run(self, stop: threading.Event, *, seconds: float | None = None, pace: bool = True) -> None:
        """Steps until ``stop`` is set or ``seconds`` of simulated time have passed; paced: each
        step's deadline is start + (k + 1)·dt (a step that ends later is a miss; after 100 ms
        behind, the schedule restarts from now instead of catching up)."""
        dt, st = self.dt, self.stats
        n_max = None if seconds is None else int(round(seconds / dt))
        deadline = time.perf_counter() + dt
        clock = time.perf_counter
        while not stop.is_set() and (n_max is None or self.k < n_max):
            a = clock()
            self.step()
            b = clock()
            st.record(st.steps, b - a)
            st.steps += 1
            if pace:
                late = b - deadline
                if late > 0:
                    st.misses += 1
                    st.worst_late_s = max(st.worst_late_s, late)
                    if late > 0.1:
                        deadline = b
                else:
                    time.sleep(-late)
                deadline += dt

    def status(self, name: str, state: str = "running") -> dict:
        """The status message's fields: sim_time [s], step_p50_us/p99_us [µs], q, target (n,) [rad], distance [rad]."""
        p50, p99 = self.stats.percentiles()
        return {"name": name, "state": state, "model_seq": self.field.seq, "model_source": self.field.source[-200:],
                "accepted": self.accepted, "refused": self.refused, "sim_time": self.t, "steps": self.stats.steps,
                "deadline_misses": self.stats.misses, "step_p50_us": p50, "step_p99_us": p99, "q": self.q.copy(),
                "target": self.target.copy(), "distance": float(np.linalg.norm(self.q - self.target))}

    def summary(self) -> dict:
        """The run's summary (JSON): sim_seconds [s], worst_late_ms [ms], step times [µs], swaps,
        distance_rad [rad]."""
        p50, p99 = self.stats.percentiles()
        return {"steps": self.stats.steps, "sim_seconds": self.t, "deadline_misses": self.stats.misses,
                "worst_late_ms": self.stats.worst_late_s * 1e3, "step_p50_us": p50, "step_p99_us": p99,
                "model_seq": self.field.seq, "accepted": self.accepted, "refused": self.refused,
                "swaps": [s.to_dict() for s in self.swaps], "distance_rad": float(np.linalg.norm(self.q - self.target))}


# -- Rerun, from a thread of its own -------------------------------------------------------------------
def runtime_blueprint(n: int):
    """The runtime's views: the robot, torques, distance to the target, step time, the event log, joints."""
    import rerun.blueprint as rrb
    from lpvds.runtime import viz
    legend = rrb.PlotLegend(corner="RightTop", visible=True)
    view = lambda origin, name: rrb.TimeSeriesView(origin=origin, name=name, plot_legend=legend)
    joints = rrb.Grid(*[view(f"joints/j{k + 1}", f"joint {k + 1} [rad] vs time [s]") for k in range(n)],
                      grid_columns=2, name="joints")
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Vertical(rrb.Spatial3DView(origin="world", name="task space [m]"),
                     rrb.Horizontal(view("control/torque", "torque [N·m] vs time [s]"),
                                    view("runtime/distance", "distance to the target [rad] vs time [s]")),
                     rrb.TextLogView(origin="runtime/log", name="models, swaps, refusals, targets, pushes"),
                     row_shares=[3, 2, 1]),
        rrb.Vertical(joints, view("runtime/step", "step time [µs], deadline misses vs time [s]"), row_shares=[4, 1]),
        column_shares=[3, 2]), rrb.TimePanel(timeline=viz.TIMELINE), collapse_panels=True)


class LiveLogger:
    """Sends what the loop sampled (``Runtime.samples``) to a RecordingStream every ``every`` s:
    joints/j{k}/robot, control/torque, runtime/distance, runtime/step, the robot's joint transforms
    (every MESH_EVERY-th sample), and runtime/log lines (``event``)."""

    def __init__(self, rec, robot, n: int, *, meshes: str = "light", every: float = 0.1):
        import rerun as rr
        from lpvds.runtime import viz
        self.rec, self.rr, self.viz, self.every, self.n = rec, rr, viz, every, n
        self.runtime: Runtime | None = None
        self.events: deque = deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._meshes_sent = 0
        self._planned = None
        self.limbs = None   # any robot but the Panda: runtime.limbs.RobotLog (meshes, a view per limb, paths)
        if getattr(robot, "name", "") not in ("", "panda"):
            from lpvds.runtime.limbs import RobotLog
            self.limbs = RobotLog(rec, robot)
        else:
            if not getattr(rec, "_lpvds_own_blueprint", False):
                rec.send_blueprint(runtime_blueprint(n))
            rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            for k in range(n):
                rec.log(f"joints/j{k + 1}/robot", rr.SeriesLines(colors=[viz.BLACK], widths=[2.0], names=["robot"]),
                        static=True)
            rec.log("control/torque", rr.SeriesLines(colors=[viz.joint_color(k) for k in range(n)],
                                                     widths=[1.0] * n, names=[f"τ{k + 1}" for k in range(n)]),
                    static=True)
        rec.log("runtime/distance", rr.SeriesLines(colors=[viz.BLACK], names=["‖q − q*‖"]), static=True)
        rec.log("runtime/step/p99", rr.SeriesLines(colors=[viz.RED], names=["step p99 [µs]"]), static=True)
        rec.log("runtime/step/p50", rr.SeriesLines(colors=[viz.BLUE], names=["step p50 [µs]"]), static=True)
        rec.log("runtime/step/misses", rr.SeriesLines(colors=[viz.GREY], names=["deadline misses"]), static=True)
        self.joints = []
        if getattr(robot, "urdf", None) is not None and getattr(robot, "name", "") in ("", "panda"):
            import rerun.urdf as rru
            from scipy.spatial.transform import Rotation
            urdf = viz._urdf_for_rerun(robot, meshes)
            rec.log_file_from_path(urdf, entity_path_prefix="world/robot", static=True)
            tree = rru.UrdfTree.from_file_path(urdf)
            for k in range(n):
                j = tree.get_joint_by_name(f"panda_joint{k + 1}")
                self.joints.append((j, Rotation.from_euler("xyz", j.origin_rpy)))

    def event(self, line: str) -> None:
        """Queue an event line for the recording's log."""
        self.events.append(line)

    def start(self, runtime: Runtime) -> None:
        """Start logging ``runtime`` from a thread of its own (every ``every`` [s])."""
        self.runtime = runtime
        runtime.sampling = True
        if self.limbs is not None:   # the first field's plan from the start, before the loop runs
            self._planned = (runtime.field,)
            self.limbs.plan(runtime.t, runtime.field, runtime.q.copy(), runtime.robot.v_max)
        self._thread = threading.Thread(target=self._loop, name="rerun-logger", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.wait(self.every):
            self.send()

    def send(self) -> None:
        """Send the samples and events gathered since the last call (columns on the duration timeline [s])."""
        from scipy.spatial.transform import Rotation
        rr, rec = self.rr, self.rec
        rt = self.runtime
        if self.limbs is not None and rt is not None:
            field = rt.field   # the field in use (a model or a target swapped in): its plan, once
            if self._planned is None or self._planned[0] is not field:
                self._planned = (field,)
                self.limbs.plan(rt.t, field, rt.q.copy(), rt.robot.v_max)
        if rt is not None and rt.samples:
            batch = [rt.samples.popleft() for _ in range(len(rt.samples))]   # the loop appends meanwhile
            t = np.array([b[0] for b in batch])
            q = np.array([b[1] for b in batch])
            tau = np.array([b[2] for b in batch])
            dist = np.array([b[3] for b in batch])
            idx = [rr.TimeColumn(self.viz.TIMELINE, duration=t)]
            if self.limbs is not None:
                sel = [i for i in range(len(t)) if (self._meshes_sent + i) % MESH_EVERY == 0]
                self._meshes_sent += len(t)
                self.limbs.send(t, q, sel)
            else:
                for k in range(self.n):
                    rec.send_columns(f"joints/j{k + 1}/robot", indexes=idx,
                                     columns=rr.Scalars.columns(scalars=q[:, k]))
            rec.send_columns("control/torque", indexes=idx, columns=rr.Scalars.columns(scalars=tau))
            rec.send_columns("runtime/distance", indexes=idx, columns=rr.Scalars.columns(scalars=dist))
            if self.joints:
                sel = [i for i in range(len(t)) if (self._meshes_sent + i) % MESH_EVERY == 0]
                self._meshes_sent += len(t)
                if sel:
                    ts = [rr.TimeColumn(self.viz.TIMELINE, duration=t[sel])]
                    for k, (j, origin) in enumerate(self.joints):
                        rot = origin * Rotation.from_rotvec(np.outer(q[sel, k], j.axis))
                        m = len(sel)
                        rec.send_columns(f"world/robot/joints/{j.name}", indexes=ts,
                                         columns=rr.Transform3D.columns(translation=np.tile(j.origin_xyz, (m, 1)),
                                                                        quaternion=rot.as_quat(),
                                                                        parent_frame=[j.parent_link] * m,
                                                                        child_frame=[j.child_link] * m))
            p50, p99 = rt.stats.percentiles()
            rec.set_time(self.viz.TIMELINE, duration=float(t[-1]))
            if np.isfinite(p50):
                rec.log("runtime/step/p50", rr.Scalars(p50))
                rec.log("runtime/step/p99", rr.Scalars(p99))
            rec.log("runtime/step/misses", rr.Scalars(float(rt.stats.misses)))
        if self.events:
            lines = [self.events.popleft() for _ in range(len(self.events))]
            if rt is not None:
                rec.set_time(self.viz.TIMELINE, duration=rt.t)
            for line in lines:
                rec.log("runtime/log", rr.TextLog(line))

    def stop(self) -> None:
        """Stop the logging thread (waits up to 5 s for it)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        self.send()


# -- Zenoh: models in, targets and pushes in, status out ------------------------------------------------
@dataclass
class Incoming:
    """An accepted model on its way to the loop (target None: the loop keeps its current target shift;
    chain: its ``runtime.chain.ClosedChain`` when it is in a grasp's coordinates)."""

    model: object
    seq: int
    source: str
    target: np.ndarray | None = None
    chain: object = None


class Link:
    """The runtime's Zenoh side. Models go through a checker thread (decode, certificate check) and,
    when they pass, to ``accept(Incoming)``; targets and pushes are decoded in Zenoh's callback and
    handed to ``on_target(q)`` / ``on_push(tau, s)`` after the runtime's own checks (``limits``)."""

    def __init__(self, session, name: str, robot, say, *, n_samples: int = CHECK_SAMPLES,
                 allow_uncertified: bool = False, trust=None):
        self.session, self.name, self.robot, self.say, self.n_samples = session, name, robot, say, n_samples
        self.allow_uncertified = allow_uncertified
        self.trust = trust   # CA.pem: only models signed by a coordinator it issued (lpvds.signing)
        self.models: queue.Queue = queue.Queue(maxsize=8)
        self.accept = None
        self.runtime: Runtime | None = None
        self.accepted = self.refused = 0
        self.stop = threading.Event()
        self.subs = [
            session.declare_subscriber(keys.model(name), self._on_model),
            session.declare_subscriber(keys.runtime(name, "target"), self._on_target),
            session.declare_subscriber(keys.runtime(name, "push"), self._on_push),
        ]
        self.status_pub = session.declare_publisher(keys.runtime(name, "status"))
        self._checker = threading.Thread(target=self._check_loop, name="model-checker", daemon=True)
        self._checker.start()
        self._status = threading.Thread(target=self._status_loop, name="status", daemon=True)
        self._status.start()

    def _on_model(self, sample) -> None:
        try:
            self.models.put_nowait(bytes(sample.payload))
        except queue.Full:
            self.say(f"model message on {sample.key_expr} dropped: {self.models.maxsize} models wait for their check")

    def _check_loop(self) -> None:
        while not self.stop.is_set():
            try:
                payload = self.models.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self._check(payload)
            except Exception as e:   # whatever a message does, the checker keeps serving
                self.refused += 1
                self.say(f"model REFUSED: checking it failed ({type(e).__name__}: {e})")

    def _check(self, payload: bytes) -> None:
        """One model message: decoded, its certificate checked here, then accepted or refused (logged)."""
        key = keys.model(self.name)
        try:
            m = wire.decode(payload, ("model", "signed"))
            if m["type"] == "signed":
                inner = m["payload"]
                if self.trust is not None:
                    from lpvds.signing import verify_bytes
                    signer = verify_bytes(inner, m["signature"], m["signer"], self.trust, source=f"the model message on {key}")
                m = wire.decode(inner, "model")
            elif self.trust is not None:
                from lpvds.signing import SignatureError
                raise SignatureError(f"the model message on {key} is not signed (--trust {self.trust}: publish it "
                                     f"with lpvds learn --tls DIR --tls-name COORDINATOR --publish {self.name})")
            name, seq, model, box, starts, source = wire.model_fields(m)
        except WireError as e:
            self.refused += 1
            self.say(f"model REFUSED: a message on {key} that is not a valid model message: {e}")
            return
        except LPVDSError as e:   # lpvds.signing.SignatureError
            self.refused += 1
            self.say(f"model REFUSED: not trusted: {e}" + ("; the current model keeps driving" if self.runtime else ""))
            return
        if name != self.name:
            self.refused += 1
            self.say(f"model #{seq} REFUSED: it names {name!r}, this runtime follows {self.name!r}")
            return
        chain, why = self._chain(model)
        if why:
            self.refused += 1
            self.say(f"model #{seq} REFUSED: {why}")
            return
        if chain is None and model.n != self.robot.nq:
            self.refused += 1
            self.say(f"model #{seq} REFUSED: {model.n}-D, the {self.robot.name or 'robot'} here drives {self.robot.nq} "
                     f"joints ({', '.join(self.robot.joint_names)}; lpvds runtime --robot R --joints NAME,... "
                     f"chooses them)")
            return
        t0 = time.perf_counter()
        try:
            with np.errstate(all="ignore"):
                cert = certify(model, box, self.n_samples)
        except Exception as e:   # e.g. a speed factor's gate that does not fit the state (shapes)
            self.refused += 1
            self.say(f"model #{seq} from {source or '?'} REFUSED: its certificate check failed to run ({e})")
            return
        check_s = time.perf_counter() - t0
        if not cert.certified and self.allow_uncertified:
            self.say(f"WARNING: model #{seq} from {source or '?'} is NOT certified ("
                     + "; ".join(cert.failures[:3]) + "): accepted because of --allow-uncertified")
        elif not cert.certified:
            self.refused += 1
            self.say(f"model #{seq} from {source or '?'} REFUSED: certificate re-checked here fails: "
                     + "; ".join(cert.failures[:3]))
            return
        target = model.target if chain is None else chain.q_target
        bad = [j for j in range(len(target)) if not self.robot.q_min[j] <= target[j] <= self.robot.q_max[j]]
        if bad:
            self.refused += 1
            self.say(f"model #{seq} REFUSED: its target leaves the joint limits at joint {bad[0] + 1}")
            return
        if chain is not None:   # the demo starts on every joint (the follower's by the grasp's IK)
            try:
                starts = np.array([chain.start_joints(z) for z in starts])
            except LPVDSError as e:
                self.refused += 1
                self.say(f"model #{seq} REFUSED: its demo starts do not hold the grasp ({e})")
                return
        self.accepted += 1
        model.certificate = cert.to_dict()
        peak = None if chain is not None else speed_cap(model)
        cap = "" if peak is None else f"; commanded at most {peak:.3g} rad/s ({PEAK_CAP:g} × its demonstrations' peak speed)"
        if self.trust is not None:
            self.say(f"model #{seq}: signed by {signer.name}, a coordinator of {self.trust}")
        if cert.certified:
            self.say(f"model #{seq} from {source or '?'} accepted: certificate re-checked here: certified, "
                     f"margin {cert.margin:.3g}, {cert.n_samples} sampled states ({check_s:.2f} s)"
                     + ("" if chain is None else f"; in the grasp's coordinates ({', '.join(chain.spec.follower)} "
                                                 f"follow the grasp)") + cap)
        if self.accept is not None:
            self.accept(Incoming(model, seq, source, None, chain), starts)

    def _chain(self, model):
        """(ClosedChain or None, why refused or None) for a model that may be in a grasp's coordinates."""
        spec = (model.provenance or {}).get("chain")
        if spec is None:
            return None, None
        from lpvds.chain import ChainSpec
        from lpvds.runtime.chain import ClosedChain
        spec = ChainSpec.from_dict(spec)     # checked by the wire already
        if spec.robot != self.robot.name or tuple(spec.joints) != tuple(self.robot.joint_names):
            return None, (f"it is in the grasp's coordinates of {spec.robot}'s joints {', '.join(spec.joints)}; the "
                          f"{self.robot.name or 'robot'} here drives {', '.join(self.robot.joint_names)}")
        try:
            return ClosedChain(spec, self.robot), None
        except LPVDSError as e:
            return None, str(e)

    def _limits(self, q) -> str | None:
        bad = np.flatnonzero((q < self.robot.q_min) | (q > self.robot.q_max))
        if len(bad):
            j = int(bad[0])
            return (f"joint {j + 1} = {q[j]:.4g} rad is outside its limits [{self.robot.q_min[j]:.4g}, "
                    f"{self.robot.q_max[j]:.4g}]")
        return None

    def _on_target(self, sample) -> None:
        try:
            name, q = wire.decode_target(bytes(sample.payload), self.robot.nq)
        except WireError as e:
            self.say(f"target REFUSED: {e}")
            return
        why = self._limits(q)
        if why or name != self.name:
            self.say(f"target REFUSED: {why or f'it names {name!r}'}")
            return
        if self.runtime is None:
            self.say("target REFUSED: no model in use yet")
            return
        self.say(f"new target {np.round(q, 3).tolist()} (the field moved there, blended in)")
        self.runtime.inbox.put(("target", q))

    def _on_push(self, sample) -> None:
        try:
            name, tau, dur = wire.decode_push(bytes(sample.payload), self.robot.nq)
        except WireError as e:
            self.say(f"push REFUSED: {e}")
            return
        if name != self.name or self.runtime is None:
            self.say(f"push REFUSED: {'no model in use yet' if self.runtime is None else f'it names {name!r}'}")
            return
        self.say(f"push of {np.abs(tau).max():.3g} N·m for {dur:g} s")
        self.runtime.inbox.put(("push", (tau, dur)))

    def _status_loop(self) -> None:
        last = time.monotonic()
        while not self.stop.wait(STATUS_S):
            self.publish_status()
            rt = self.runtime
            if rt is not None and time.monotonic() - last >= SAY_EVERY_S:
                last = time.monotonic()
                p50, p99 = rt.stats.percentiles()
                self.say(f"t = {rt.t:.1f} s: model #{rt.field.seq}, {np.linalg.norm(rt.q - rt.target):.3g} rad from "
                         f"the target; {rt.stats.misses} deadline misses in {rt.stats.steps} steps, step p50 "
                         f"{p50:.0f} µs, p99 {p99:.0f} µs")

    def publish_status(self, state: str | None = None) -> None:
        """Put the runtime's status (:meth:`Runtime.status`; "waiting" before the first model), best effort."""
        rt = self.runtime
        if rt is None:
            n = self.robot.nq
            st = {"name": self.name, "state": state or "waiting", "model_seq": -1, "model_source": "",
                  "accepted": self.accepted, "refused": self.refused, "sim_time": 0.0, "steps": 0,
                  "deadline_misses": 0, "step_p50_us": float("nan"), "step_p99_us": float("nan"),
                  "q": np.zeros(n), "target": np.zeros(n), "distance": float("nan")}
        else:
            rt.accepted, rt.refused = self.accepted, self.refused
            st = rt.status(self.name, state or "running")
        try:
            self.status_pub.put(wire.encode_status(**st))
        except Exception:   # a closing session: the status is best effort
            pass

    def close(self) -> None:
        """Stop the checker and status threads and undeclare every subscriber and the publisher."""
        self.stop.set()
        self._checker.join(5)
        self._status.join(2)
        for s in self.subs:
            s.undeclare()
        self.status_pub.undeclare()


def printer(file=None):
    """say(line): "runtime: LINE" on ``file`` (default stdout), flushed, from any thread."""
    lock = threading.Lock()

    def say(line: str) -> None:
        with lock:
            print(f"runtime: {line}", file=file or sys.stdout, flush=True)
    return say


def publish_model(session, name: str, model, *, seq: int, source: str, wait_s: float = 5.0, say=None,
                  signer=None) -> bool:
    """Publish ``model`` on lpvds/model/NAME (after waiting up to wait_s [s] for a subscriber to match,
    so that a runtime that is up receives it), signed when ``signer`` (:class:`lpvds.signing.Signer`) is
    given (``lpvds runtime --trust CA`` takes only signed ones); True when one matched."""
    pub = session.declare_publisher(keys.model(name))
    try:
        deadline = time.monotonic() + wait_s
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        matched = bool(pub.matching_status.matching)
        box = model.provenance.get("box")
        starts = model.provenance.get("starts")
        if box is None or not starts:
            raise LPVDSError("the model records no sampling box or demo starts: it cannot be published")
        payload = wire.encode_model(name, seq, model, box=box, starts=starts, source=source)
        pub.put(payload if signer is None else wire.encode_signed(payload, signer))
        time.sleep(0.2)   # let the message leave before the session closes
        return matched
    finally:
        pub.undeclare()


def run(session, name: str, robot, stop: threading.Event, *, start=None, seconds: float | None = None,
        pace: bool = True, rec=None, meshes: str = "light", say=print, n_samples: int = CHECK_SAMPLES,
        ds_rate: float = 200.0, blend_s: float = BLEND_S, allow_uncertified: bool = False, trust=None,
        corrections=None) -> dict | None:
    """The runtime process's work: wait for a first certified model on lpvds/model/NAME, start the
    robot at rest at ``start`` (an int: that demo start of the first model; an array: a joint
    configuration (n,) [rad]; None: demo start 0), and run the loop until ``stop`` or ``seconds`` [s]
    of simulated time; ds_rate [Hz], blend_s [s] as :class:`Runtime`; corrections: a folder where every push
    is recorded as a demonstration (:mod:`runtime.corrections`). Returns Runtime.summary()
    (None when stopped before a model came)."""
    first: queue.Queue = queue.Queue()
    logger = LiveLogger(rec, robot, robot.nq, meshes=meshes) if rec is not None else None
    out = say

    def say(line: str) -> None:       # every event line printed and, with Rerun, in runtime/log
        out(line)
        if logger is not None:
            logger.event(line)

    link = Link(session, name, robot, say, n_samples=n_samples, allow_uncertified=allow_uncertified, trust=trust)
    link.accept = lambda inc, starts: first.put((inc, starts))
    rt = None
    try:
        say(f"waiting for certified models on {keys.model(name)} "
            f"(targets, pushes: {keys.runtime(name, 'target|push')}; "
            f"status: {keys.runtime(name, 'status')})")
        while not stop.is_set():
            try:
                inc, starts = first.get(timeout=0.1)
                break
            except queue.Empty:
                continue
        else:
            return None
        if start is None or isinstance(start, int):
            k = 0 if start is None else start
            if not 0 <= k < len(starts):
                raise LPVDSError(f"--start {k}: model #{inc.seq} records demo starts 0..{len(starts) - 1}")
            q0 = np.asarray(starts[k], float)
        else:
            q0 = np.asarray(start, float)
        if q0.shape != (robot.nq,):
            raise LPVDSError(f"--start: {len(q0)} joint values for a robot with {robot.nq} joints")
        why = link._limits(q0)
        if why:
            raise LPVDSError(f"the start configuration: {why}")
        rt = Runtime(robot, q0, field_of(inc.model, inc.seq, inc.source, None, inc.chain), ds_rate=ds_rate,
                     blend_s=blend_s, say=say)
        link.runtime = rt
        if corrections is not None:
            from lpvds.runtime.corrections import CorrectionRecorder
            rt.recorder = CorrectionRecorder(corrections, robot, dt=rt.dt, say=say)
            say(f"recording every push as a correction in {corrections} (lpvds learn {corrections} --update MODEL)")
        link.accept = lambda inc, starts: rt.inbox.put(("model", inc))
        while not first.empty():
            rt.inbox.put(("model", first.get()[0]))
        if logger is not None:
            logger.start(rt)
        say(f"driving the {robot.name or 'robot'} with model #{inc.seq} from {np.round(q0, 3).tolist()}, "
            f"{np.linalg.norm(q0 - rt.target):.3g} rad from its target; 1 kHz "
            + ("paced to wall-clock time" if pace else "as fast as possible"))
        rt.run(stop, seconds=seconds, pace=pace)
        rt.accepted, rt.refused = link.accepted, link.refused
        if rt.recorder is not None:
            rt.recorder.close()
        return {**rt.summary(), **({} if rt.recorder is None else
                                   {"corrections": [str(p) for p in rt.recorder.written]})}
    finally:
        link.publish_status("stopped")
        link.close()
        if logger is not None:
            logger.stop()
