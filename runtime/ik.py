"""Task-space demonstrations of the Panda's TCP turned into joint-space demonstrations by IK.

The method of the shared data set (see ``shared/data/README.md``, "How they were made"):
damped-least-squares 6-D IK on the Pinocchio model, with joint-limit avoidance and a posture
term in the null space of the task, solved first for the common final pose and then tracked
*backwards* along every demo from its last sample to its first, each sample warm-started from
the solution of the sample after it. All demos therefore end at one joint configuration
(``q_final``) and the solution stays on one IK branch along each demo.

Error and Jacobian are taken in the same frame: the TCP's ``LOCAL_WORLD_ALIGNED`` frame
(origin at the TCP, axes of the base), with the task error

    e = [p_des − p ;  log3(R_des Rᵀ)]      (position error [m], rotation error [rad], base axes)

and the step  Δq = v₀ + Jᵀ (J Jᵀ + λ I)⁻¹ (e − J v₀),  i.e. the damped pseudo-inverse step on the
task plus the secondary motion v₀ projected on the (damped) null space of J. The secondary motion
is a posture pull toward ``posture`` and, inside ``limit_margin`` of a joint limit, a push away
from it (the gradient of a quadratic barrier that is zero outside the margin). Every step is
clipped to the joint limits.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from lpvds.errors import DataError

#: a pose counts as unreachable when its error stays above these after the iterations [m], [rad]
ACCEPT_POS = 1e-4
ACCEPT_ROT = 1e-3
#: null-space posture pull [1/s]: the secondary velocity is POSTURE_RATE · (posture − q)
POSTURE_RATE = 0.2
#: null-space push away from a limit at the limit itself [rad/s] (zero at the margin's edge)
LIMIT_SPEED = 1.0
#: largest change of any joint in one iteration [rad] (keeps far-from-goal Newton steps sane)
MAX_STEP = 0.2
#: the final-pose solve: virtual time step of the secondary motion per iteration [s], and
#: the iteration budgets of its two phases (with the null-space terms, then the task alone)
FINAL_H = 0.5
FINAL_ITERS_NULL = 2000
FINAL_ITERS_TASK = 200
#: seeded restarts of the final-pose solve when the posture does not lead to the pose
FINAL_RESTARTS = 20


@dataclass
class IKReport:
    """What the IK did to one demo.

    fk_pos_err_max [m], fk_rot_err_max [rad]: largest forward-kinematics error of the returned
    joint demo against the requested poses, over all samples.
    min_limit_margin [rad]: closest approach of any joint to its limit (0 means on the limit).
    peak_speed [rad/s]: largest |q̇| of any joint (centred differences, one-sided at the ends);
    peak_speed_ratio: the same relative to that joint's velocity limit (largest over joints).
    max_step [rad]: largest change of any joint between consecutive samples (a branch flip
    shows up here as a jump far above peak_speed · dt).
    iters_max: most iterations any sample needed (the first, null-space step not counted).
    ends_at_q_final: the demo's last sample is exactly ``q_final``.
    end_pos_offset [m], end_rot_offset [rad]: distance of this demo's last pose from the goal
    pose that ``q_final`` was solved for (0 when all demos end at one pose).
    """

    fk_pos_err_max: float
    fk_rot_err_max: float
    min_limit_margin: float
    peak_speed: float
    peak_speed_ratio: float = float("nan")
    max_step: float = float("nan")
    iters_max: int = 0
    ends_at_q_final: bool = True
    end_pos_offset: float = 0.0
    end_rot_offset: float = 0.0


def quat_to_rot(quaternions: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) in (w, x, y, z) order (normalised here)."""
    q = np.asarray(quaternions, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4), (w, x, y, z) with w ≥ 0, of rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R, axis1=-2, axis2=-1)
    # Shepperd's method: pick the largest of 4w², 4x², 4y², 4z² for the division
    cand = np.stack([1 + tr, 1 + 2 * R[..., 0, 0] - tr, 1 + 2 * R[..., 1, 1] - tr,
                     1 + 2 * R[..., 2, 2] - tr], axis=-1)
    k = np.argmax(cand, axis=-1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300))
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s01, s02, s12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    q = np.select([k[..., None] == i for i in range(4)], [
        np.stack([s / 4, d21 / s, d02 / s, d10 / s], -1),
        np.stack([d21 / s, s / 4, s01 / s, s02 / s], -1),
        np.stack([d02 / s, s01 / s, s / 4, s12 / s], -1),
        np.stack([d10 / s, s02 / s, s12 / s, s / 4], -1)])
    q *= np.where(q[..., :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


class _Solver:
    """The per-configuration Pinocchio calls and the batched DLS step."""

    def __init__(self, robot, posture, damping, limit_margin):
        import pinocchio as pin
        self.pin, self.model, self.data, self.ee = pin, robot.model, robot.data, robot.ee
        self.frame = pin.LOCAL_WORLD_ALIGNED
        self.q_min, self.q_max = np.asarray(robot.q_min, float), np.asarray(robot.q_max, float)
        self.posture, self.damping, self.margin = posture, damping, limit_margin

    def error_jacobian(self, Q, P, R):
        """Task errors E (n, 6), their norms (n,), (n,), and Jacobians (n, 6, 7) at Q (n, 7)
        for goal positions P (n, 3) and rotations R (n, 3, 3)."""
        pin, model, data, ee = self.pin, self.model, self.data, self.ee
        n = len(Q)
        E, J = np.empty((n, 6)), np.empty((n, 6, model.nv))
        for i in range(n):
            pin.framesForwardKinematics(model, data, Q[i])
            M = data.oMf[ee]
            E[i, :3] = P[i] - M.translation
            E[i, 3:] = pin.log3(R[i] @ M.rotation.T)
            J[i] = pin.computeFrameJacobian(model, data, Q[i], ee, self.frame)
        return E, np.linalg.norm(E[:, :3], axis=1), np.linalg.norm(E[:, 3:], axis=1), J

    def secondary(self, Q):
        """Secondary velocity (n, 7) [rad/s]: posture pull plus the push out of the limit margins."""
        v = POSTURE_RATE * (self.posture - Q)
        if self.margin > 0:
            lo = np.clip((self.margin - (Q - self.q_min)) / self.margin, 0.0, 1.0)
            hi = np.clip((self.margin - (self.q_max - Q)) / self.margin, 0.0, 1.0)
            v = v + LIMIT_SPEED * (lo - hi)
        return v

    def step(self, Q, E, J, v0=None):
        """Q + Δq, Δq = v₀ + Jᵀ (J Jᵀ + λ I)⁻¹ (e − J v₀), scaled to MAX_STEP and clipped to limits."""
        A = J @ J.transpose(0, 2, 1) + self.damping * np.eye(6)
        rhs = E if v0 is None else E - np.einsum("nij,nj->ni", J, v0)
        dq = np.einsum("nji,nj->ni", J, np.linalg.solve(A, rhs[..., None])[..., 0])
        if v0 is not None:
            dq += v0
        big = np.abs(dq).max(axis=1, keepdims=True)
        dq *= np.minimum(1.0, MAX_STEP / np.maximum(big, 1e-300))
        return np.clip(Q + dq, self.q_min, self.q_max)


def _check_inputs(positions, quaternions):
    P = np.asarray(positions, dtype=float)
    Qt = np.asarray(quaternions, dtype=float)
    if P.ndim != 3 or P.shape[-1] != 3 or P.shape[0] < 1 or P.shape[1] < 1:
        raise DataError(f"ik_demos: positions must have shape (D, T, 3), got {P.shape}")
    if Qt.shape != P.shape[:2] + (4,):
        raise DataError(f"ik_demos: quaternions must have shape {P.shape[:2] + (4,)}, got {Qt.shape}")
    for name, a in (("positions", P), ("quaternions", Qt)):
        bad = ~np.isfinite(a).all(axis=-1)
        if bad.any():
            d, t = np.argwhere(bad)[0]
            raise DataError(f"ik_demos: {name} of demo {d}, sample {t} is not finite")
    norm = np.linalg.norm(Qt, axis=-1)
    if (norm < 1e-9).any():
        d, t = np.argwhere(norm < 1e-9)[0]
        raise DataError(f"ik_demos: quaternion of demo {d}, sample {t} has zero norm")
    return P, quat_to_rot(Qt)


def _rot_angle(Ra, Rb):
    """Angle [rad] of Raᵀ Rb, batched over leading axes (atan2: accurate near 0 and π)."""
    M = np.swapaxes(Ra, -1, -2) @ Rb
    s = np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)
    return np.arctan2(np.linalg.norm(s, axis=-1) / 2.0, (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0)


def _unreachable(what, ep, er, n_iter):
    return DataError(f"ik_demos: {what}: pose unreachable (position error {ep:.3g} m, rotation "
                     f"error {er:.3g} rad after {n_iter} iterations; accepted: {ACCEPT_POS:g} m, "
                     f"{ACCEPT_ROT:g} rad)")


def ik_demos(robot, positions, quaternions, *, q_final=None, dt=0.01, posture=None, damping=1e-3,
             limit_margin=0.25, iters=50, tol_pos=1e-6, tol_rot=1e-5) -> tuple[np.ndarray, list[IKReport]]:
    """positions: (D, T, 3) [m] TCP positions in the base frame; quaternions (D, T, 4) (w, x, y, z).
    Returns q (D, T, 7) [rad] joint demos that all end at one joint configuration, plus a report per demo.

    robot: a ``runtime.robot.Panda`` (model, data, q_min, q_max, v_max, ee).
    q_final (7,) [rad]: a guess for the final configuration; it is refined onto the final pose by
    the task alone (so it stays where it is if it already reaches that pose), and becomes the
    default posture. Without it, the final pose is solved from ``posture``.
    dt [s]: sample period (scales the per-sample null-space motion and the reported speeds).
    posture (7,) [rad]: the null-space pull's target; default ``q_final`` or the middle of the limits.
    damping: λ of the damped pseudo-inverse Jᵀ (J Jᵀ + λ I)⁻¹.
    limit_margin [rad]: width of the band inside each limit where the push away from it acts.
    iters: most task iterations per sample; tol_pos [m], tol_rot [rad]: their stopping tolerance.

    The final pose is the mean of the demos' last poses when they agree (to tol_pos / tol_rot);
    then every demo's last sample is exactly ``q_final``. When they differ, ``q_final`` is solved
    for the first demo's last pose, a warning says so, and the other demos' last samples are
    solved warm-started from ``q_final`` (their reports give ``ends_at_q_final=False`` and the
    offsets). A sample whose error stays above 1e-4 m / 1e-3 rad (or the tolerances, if larger)
    raises ``DataError`` (a ValueError) naming the demo, the sample and the error ("unreachable").
    """
    if not dt > 0:
        raise ValueError(f"ik_demos: dt must be > 0, got {dt}")
    if not damping > 0 or limit_margin < 0 or iters < 1 or not (tol_pos > 0 and tol_rot > 0):
        raise ValueError("ik_demos: need damping > 0, limit_margin ≥ 0, iters ≥ 1, tol_pos, tol_rot > 0")
    P, R = _check_inputs(positions, quaternions)
    D, T = P.shape[:2]
    nq = robot.model.nq
    q_min, q_max = np.asarray(robot.q_min, float), np.asarray(robot.q_max, float)
    accept_pos, accept_rot = max(ACCEPT_POS, tol_pos), max(ACCEPT_ROT, tol_rot)
    if q_final is not None:
        q_final = np.asarray(q_final, dtype=float).reshape(nq)
        if not np.isfinite(q_final).all():
            raise ValueError("ik_demos: q_final is not finite")
    if posture is None:
        posture = q_final.copy() if q_final is not None else (q_min + q_max) / 2.0
    posture = np.asarray(posture, dtype=float).reshape(nq)
    solver = _Solver(robot, posture, float(damping), float(limit_margin))

    # --- the common final pose and q_final ------------------------------------------------------
    p_last, R_last = P[:, -1], R[:, -1]
    p_goal = p_last.mean(axis=0)
    U, _, Vt = np.linalg.svd(R_last.mean(axis=0))  # chordal mean of the rotations
    R_goal = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    differ = (np.linalg.norm(p_last - p_goal, axis=1).max() > tol_pos
              or _rot_angle(R_last, R_goal[None]).max() > tol_rot)
    if differ:
        p_goal, R_goal = p_last[0], R_last[0]
        warnings.warn("ik_demos: the demos' last poses differ (up to "
                      f"{np.linalg.norm(p_last - p_goal, axis=1).max():.3g} m, "
                      f"{_rot_angle(R_last, R_goal[None]).max():.3g} rad from demo 0's): q_final is "
                      "solved for demo 0's last pose, the other demos do not end exactly at it",
                      stacklevel=2)
    end_pos_off = np.linalg.norm(p_last - p_goal, axis=1)
    end_rot_off = _rot_angle(R_last, R_goal[None])

    qf, ep, er, n_iter = _solve_final(solver, q_final, p_goal, R_goal, tol_pos, tol_rot)
    if ep > accept_pos or er > accept_rot:
        who = "demo 0" if differ or D == 1 else f"demos 0..{D - 1}"
        raise _unreachable(f"{who}, sample {T - 1} (the common final pose, from the posture and "
                           f"{FINAL_RESTARTS} restarts)", ep, er, n_iter)

    # --- every demo, backwards from its last sample ----------------------------------------------
    q = np.empty((D, T, nq))
    err_p, err_r = np.zeros((D, T)), np.zeros((D, T))
    n_it = np.zeros((D, T), dtype=int)
    q[:, -1] = qf
    if differ:  # solved from q_final: a demo whose last pose q_final reaches keeps it as is
        _track_sample(solver, np.repeat(qf[None], D, axis=0), P[:, -1], R[:, -1], None, T - 1,
                      iters, tol_pos, tol_rot, accept_pos, accept_rot, q, err_p, err_r, n_it)
    else:
        E, ep, er, _ = solver.error_jacobian(q[:, -1], P[:, -1], R[:, -1])
        err_p[:, -1], err_r[:, -1] = ep, er
    for t in range(T - 2, -1, -1):
        v0 = dt * solver.secondary(q[:, t + 1])
        _track_sample(solver, q[:, t + 1].copy(), P[:, t], R[:, t], v0, t, iters, tol_pos, tol_rot,
                      accept_pos, accept_rot, q, err_p, err_r, n_it)

    # --- reports ---------------------------------------------------------------------------------
    reports = []
    v_max = np.asarray(robot.v_max, float)
    for d in range(D):
        qd = q[d]
        margin = float(np.minimum(qd - q_min, q_max - qd).min())
        speed = np.abs(np.gradient(qd, dt, axis=0)) if T > 1 else np.zeros_like(qd)
        steps = np.abs(np.diff(qd, axis=0)).max() if T > 1 else 0.0
        reports.append(IKReport(
            fk_pos_err_max=float(err_p[d].max()), fk_rot_err_max=float(err_r[d].max()),
            min_limit_margin=margin, peak_speed=float(speed.max()),
            peak_speed_ratio=float((speed / v_max).max()), max_step=float(steps),
            iters_max=int(n_it[d].max()), ends_at_q_final=bool(np.array_equal(qd[-1], qf)),
            end_pos_offset=float(end_pos_off[d]), end_rot_offset=float(end_rot_off[d])))
    worst = min(r.min_limit_margin for r in reports)
    if worst < limit_margin:
        warnings.warn(f"ik_demos: a joint comes within {worst:.3g} rad of its limit "
                      f"(margin asked: {limit_margin:g} rad)", stacklevel=2)
    return q, reports


def _solve_final(solver, q_final, p_goal, R_goal, tol_pos, tol_rot):
    """q_final (7,) for the goal pose, and its position / rotation error and iterations.

    Attempts, until one reaches the pose to the tolerance: a given q_final refined by the task
    alone, then the same after the null-space phase; without q_final, the posture with the
    null-space phase;
    then FINAL_RESTARTS seeded starts inside the limit margins (each with the null-space phase,
    which pulls it toward the posture). The best attempt is returned when none does (the caller
    accepts it within ACCEPT_POS / ACCEPT_ROT)."""
    Pg, Rg = p_goal[None], R_goal[None]
    lo, hi = solver.q_min + solver.margin, solver.q_max - solver.margin
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    rng = np.random.default_rng(0)
    attempts = ([(q_final, False), (q_final, True)] if q_final is not None else [(solver.posture, True)])
    attempts += [(rng.uniform(lo, hi), True) for _ in range(FINAL_RESTARTS)]
    best = None
    for start, null_phase in attempts:
        qf = np.clip(start, solver.q_min, solver.q_max)[None].copy()
        if null_phase:  # phase 1: the task with the null-space terms, until it settles
            for _ in range(FINAL_ITERS_NULL):
                E, _, _, J = solver.error_jacobian(qf, Pg, Rg)
                q_new = solver.step(qf, E, J, FINAL_H * solver.secondary(qf))
                moved = np.abs(q_new - qf).max()
                qf = q_new
                if moved < 1e-10:
                    break
        for k in range(FINAL_ITERS_TASK + 1):  # phase 2: the task alone, to the tolerance
            E, ep, er, J = solver.error_jacobian(qf, Pg, Rg)
            if (ep[0] <= tol_pos and er[0] <= tol_rot) or k == FINAL_ITERS_TASK:
                break
            qf = solver.step(qf, E, J)
        result = (qf[0], float(ep[0]), float(er[0]), k)
        if ep[0] <= tol_pos and er[0] <= tol_rot:
            return result
        if best is None or ep[0] / tol_pos + er[0] / tol_rot < best[1] / tol_pos + best[2] / tol_rot:
            best = result
    return best


def _track_sample(solver, Qc, Pt, Rt, v0, t, iters, tol_pos, tol_rot, accept_pos, accept_rot,
                  q, err_p, err_r, n_it):
    """Solve sample t of every demo from the warm start Qc (D, 7), in place into q[:, t]: one
    step with the null-space motion v0 (if given), then task steps until the tolerance."""
    D = len(Qc)
    idx = np.arange(D)
    if v0 is not None:
        E, _, _, J = solver.error_jacobian(Qc, Pt, Rt)
        Qc = solver.step(Qc, E, J, v0)
    ep_all, er_all = np.empty(D), np.empty(D)
    for k in range(iters + 1):
        E, ep, er, J = solver.error_jacobian(Qc[idx], Pt[idx], Rt[idx])
        ep_all[idx], er_all[idx] = ep, er
        n_it[idx, t] = k
        keep = ~((ep <= tol_pos) & (er <= tol_rot))
        if k == iters or not keep.any():
            break
        idx, E, J = idx[keep], E[keep], J[keep]
        Qc[idx] = solver.step(Qc[idx], E, J)
    bad = (ep_all > accept_pos) | (er_all > accept_rot)
    if bad.any():
        d = int(np.argmax(bad))
        raise _unreachable(f"demo {d}, sample {t}", ep_all[d], er_all[d], int(n_it[d, t]))
    q[:, t] = Qc
    err_p[:, t], err_r[:, t] = ep_all, er_all
