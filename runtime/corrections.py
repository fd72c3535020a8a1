"""Corrections from the moving robot: each push recorded as a demonstration for ``lpvds learn --update``.

While an external torque moves the arm off the field (a push over Zenoh; a real robot's measured torque
later), the runtime records the stretch from the push's start until the arm is back at rest at the target
(within ``REST_RAD`` at under ``REST_SPEED``, or ``MAX_S`` after the push), at ``RATE_HZ``: the path the
user pushed it onto, then the field's way home from there, which ends at the attractor as a
demonstration must. Each correction is a libfranka-style CSV (``time``, ``q_0_`` ... [s, rad]) in the
folder, written atomically from a thread of its own (the 1 kHz loop only appends to a list), and
``recording.json`` declares the robot and its joint limits (``lpvds.data.declared_robot``) and gives each
correction's context: the model in use (seq, source), its target, the push's torque and duration.
``lpvds learn DIR --update MODEL`` learns them (to the model's attractor); ``--publish NAME`` sends the
result back to the runtime, which re-checks and blends it in like any model.
"""

from __future__ import annotations

import json
import os
import tempfile
import threading
from pathlib import Path

import numpy as np

RATE_HZ = 500.0     # [Hz] samples kept of the 1 kHz loop
REST_RAD = 5e-3     # [rad] back at the target: within this of it ...
REST_SPEED = 5e-3   # [rad/s] ... and slower than this
MAX_S = 30.0        # [s] after the push ends, a correction is closed whatever the arm does


def _write_atomic(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class CorrectionRecorder:
    """Records pushes as demonstrations into ``folder`` (made if missing; corrections already there are
    kept and numbered on). robot: a runtime.robot.Robot (its name and joint limits are declared);
    dt [s]: the loop's step; say(line): where "correction N written" goes."""

    def __init__(self, folder, robot, *, dt: float = 1e-3, say=print):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.robot, self.say = robot, say
        self.every = max(1, int(round(1.0 / (RATE_HZ * dt))))
        meta_path = self.folder / "recording.json"
        self.meta = (json.loads(meta_path.read_text()) if meta_path.is_file() else
                     {"robot": robot.name or "robot", "q_min": np.asarray(robot.q_min).tolist(),
                      "q_max": np.asarray(robot.q_max).tolist(), "source": "lpvds runtime --record-corrections",
                      "corrections": []})
        self.count = len(self.meta.get("corrections", []))
        self.rows: list | None = None      # the correction being recorded: [t, q...] rows
        self.context: dict = {}
        self.push_end = None
        self.k = 0
        self._lock = threading.Lock()
        self.written: list[Path] = []
        self._threads: list[threading.Thread] = []

    def step(self, t: float, q: np.ndarray, v: np.ndarray, push, field) -> None:
        """One loop step at time t [s]: q, v (n,) [rad, rad/s]; push: (τ (n,) [N·m], until [s]) while a push
        acts, else None; field: the runtime.live.Field in use."""
        self.k += 1
        if push is not None and self.rows is None:        # a push begins: a correction starts
            tau, until = push
            self.rows, self.push_end = [], until
            self.context = {"model_seq": int(field.seq), "model_source": str(field.source)[-200:],
                            "target": np.asarray(field.target, float).tolist(),
                            "push_nm": np.asarray(tau, float).tolist(), "push_s": float(until - t),
                            "start_s": float(t)}
        if self.rows is None:
            return
        if push is not None:
            self.push_end = push[1]
        if self.k % self.every == 0:
            self.rows.append(np.r_[t, q])
        back = (t > self.push_end and np.linalg.norm(q - field.target) <= REST_RAD
                and np.linalg.norm(v) <= REST_SPEED)
        if back or t > self.push_end + MAX_S:
            rows, context, self.rows = self.rows, self.context, None
            context["ended"] = "back at rest at the target" if back else f"{MAX_S:g} s after the push"
            th = threading.Thread(target=self._write, args=(rows, context), daemon=True)
            th.start()
            self._threads.append(th)

    def _write(self, rows, context) -> None:
        with self._lock:
            name = f"correction_{self.count:03d}.csv"
            self.count += 1
            a = np.asarray(rows)
            a[:, 0] -= a[0, 0]
            n = a.shape[1] - 1
            header = ",".join(["time"] + [f"q_{i}_" for i in range(n)])
            path = self.folder / name
            _write_atomic(path, lambda fh: np.savetxt(fh, a, delimiter=",", header=header, comments="",
                                                       fmt=["%.6f"] + ["%.8f"] * n))
            self.meta.setdefault("corrections", []).append({"file": name, **context})
            _write_atomic(self.folder / "recording.json", lambda fh: fh.write(json.dumps(self.meta, indent=1) + "\n"))
            self.written.append(path)
        self.say(f"correction {name} written ({len(a)} samples, {a[-1, 0]:.2f} s: the push, then back to the "
                 f"target; lpvds learn {self.folder} --update MODEL learns it)")

    def close(self) -> None:
        """Wait for the files being written (a correction still open is not written: it never came home)."""
        for th in self._threads:
            th.join(timeout=10.0)
