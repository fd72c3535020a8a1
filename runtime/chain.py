"""The kinematics of a closed chain (``lpvds.chain``): from the grasp's coordinates to all the joints.

The state z is the chain's free joints (the leader arm's and the follower joints the grasp leaves
free); the follower's six other joints q_f solve c(q) = 0, where

    c(q) = log₆(G⁻¹ · T_leader(q)⁻¹ · T_follower(q))   (6,) [m, rad]

is the follower hand's pose error against the grasp G (its pose in the leader hand's frame). Given
z, Newton's method on q_f finds the joints (``joints_of``); given ż, the joints' velocity keeps
ċ = −k c (``velocity``: ċ = J_z ż + J_f q̇_f solved for q̇_f), so the grasp holds along any DS
rollout and a controller's tracking error in the grasp decays at rate k. The map is a local
diffeomorphism where J_f (6 × 6) is invertible; ``sigma_min`` is its distance from singular.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lpvds.chain import ChainSpec
from lpvds.errors import LPVDSError
from lpvds.runtime.ik import quat_to_rot, rot_to_quat

#: [1/s] the rate at which an error in the grasp decays (well below the 1 kHz loop's 120 1/s)
GRASP_RATE = 10.0
#: Newton's stopping residual ‖c‖ [m, rad], and the iterations allowed
NEWTON_TOL, NEWTON_ITERS = 1e-10, 50
#: the smallest singular value of J_f [m/rad] below which the grasp's inverse kinematics is refused
SIGMA_MIN = 1e-3
#: homotopy steps from the attractor to a start (``start_joints``)
HOMOTOPY_STEPS = 20


class ClosedChain:
    """A chain on a robot of ``runtime.robot.load_robot(spec.robot, joints=spec.joints)``.

    free (n,), follower (6,): indices into the robot's q of the state's joints and of those the
    grasp determines; q_target (N,) [rad]: the attractor over all joints."""

    def __init__(self, spec: ChainSpec, robot=None):
        import pinocchio as pin
        from lpvds.runtime.robot import load_robot
        self.pin, self.spec = pin, spec
        self.robot = robot if robot is not None else load_robot(spec.robot, joints=spec.joints)
        if tuple(self.robot.joint_names) != tuple(spec.joints):
            raise LPVDSError(f"closed chain: the robot's joints {list(self.robot.joint_names)} are not the "
                             f"chain's {list(spec.joints)}")
        model = self.robot.model
        self.model, self.data = model, model.createData()
        for frame in spec.frames:
            if not model.existFrame(frame):
                raise LPVDSError(f"closed chain: {spec.robot} has no frame {frame!r}")
        self.leader, self.follower_frame = (model.getFrameId(f) for f in spec.frames)
        self.free = np.array([spec.joints.index(j) for j in spec.state])
        self.follower = np.array([spec.joints.index(j) for j in spec.follower])
        self.q_target = np.asarray(spec.q_target, float)
        self.grasp_inv = pin.SE3(quat_to_rot(spec.grasp_quat[None])[0], spec.grasp_pos).inverse()

    @property
    def target(self) -> np.ndarray:
        """The attractor in the state's coordinates, (n,) [rad]."""
        return self.q_target[self.free]

    def residual(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """c(q) (6,) [m, rad] and its Jacobian dc/dq (6, N) at joints q (N,)."""
        pin, model, data = self.pin, self.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        T_lead, T_fol = data.oMf[self.leader], data.oMf[self.follower_frame]
        E = self.grasp_inv * T_lead.inverse() * T_fol
        J_lead = pin.getFrameJacobian(model, data, self.leader, pin.LOCAL)
        J_fol = pin.getFrameJacobian(model, data, self.follower_frame, pin.LOCAL)
        # E's body velocity: the follower's, less the leader's carried into E's frame
        V = J_fol - (E.inverse() * self.grasp_inv).action @ J_lead
        return pin.log6(E).vector, pin.Jlog6(E) @ V

    def sigma_min(self, q: np.ndarray) -> float:
        """The smallest singular value of J_f at q (N,): how far the grasp's IK is from singular."""
        return float(np.linalg.svd(self.residual(q)[1][:, self.follower], compute_uv=False)[-1])

    def _solve_follower(self, J: np.ndarray, rhs: np.ndarray, q: np.ndarray) -> np.ndarray:
        J_f = J[:, self.follower]
        s = np.linalg.svd(J_f, compute_uv=False)
        if s[-1] < SIGMA_MIN:
            raise LPVDSError(f"closed chain: the grasp's inverse kinematics is singular at q = "
                             f"{np.array2string(q, precision=3)} (σ_min {s[-1]:.2g} < {SIGMA_MIN})")
        return np.linalg.solve(J_f, rhs)

    def joints_of(self, z: np.ndarray, q_guess: np.ndarray) -> np.ndarray:
        """All joints (N,) [rad] for state z (n,), by Newton on the follower joints from q_guess (N,).
        Raises LPVDSError when it does not converge or the IK is singular."""
        q = np.array(q_guess, float)
        q[self.free] = z
        for _ in range(NEWTON_ITERS):
            c, J = self.residual(q)
            if np.linalg.norm(c) <= NEWTON_TOL:
                return q
            q[self.follower] -= self._solve_follower(J, c, q)
        c = self.residual(q)[0]
        if np.linalg.norm(c) > 1e3 * NEWTON_TOL:
            raise LPVDSError(f"closed chain: no joints hold the grasp at z = {np.array2string(z, precision=3)} "
                             f"(residual {np.linalg.norm(c):.2g} after {NEWTON_ITERS} Newton steps)")
        return q

    def start_joints(self, z: np.ndarray) -> np.ndarray:
        """All joints (N,) for state z (n,), continued from the attractor along the straight line in z
        (the IK branch of the attractor's configuration)."""
        q = self.q_target.copy()
        for s in np.linspace(0.0, 1.0, HOMOTOPY_STEPS + 1)[1:]:
            q = self.joints_of(self.target + s * (np.asarray(z, float) - self.target), q)
        return q

    def joints_along(self, Z: np.ndarray) -> np.ndarray:
        """All joints (T, N) along states Z (T, n) that end at (or near) the attractor: backwards from the
        last sample, each warm-started from the next."""
        Q = np.empty((len(Z), len(self.q_target)))
        q = self.start_joints(Z[-1])
        for t in range(len(Z) - 1, -1, -1):
            q = Q[t] = self.joints_of(Z[t], q)
        return Q

    def velocity(self, q: np.ndarray, z_dot: np.ndarray, rate: float = GRASP_RATE) -> np.ndarray:
        """The joints' velocity (N,) [rad/s] at q (N,) for the state's ż (n,): q̇_free = ż and the
        follower's q̇_f with ċ = −rate · c."""
        c, J = self.residual(q)
        v = np.zeros(len(q))
        v[self.free] = z_dot
        v[self.follower] = self._solve_follower(J, -J[:, self.free] @ z_dot - rate * c, q)
        return v

    def field(self, f, v_max: np.ndarray):
        """q (N,) -> q̇ (N,): the DS f (state (n,) -> ż (n,)) on all the joints, scaled as a whole (not
        clipped joint by joint, which would bend it off the grasp) to stay within v_max (N,) [rad/s]."""
        def q_dot(q):
            v = self.velocity(q, f(q[self.free]))
            over = float(np.max(np.abs(v) / v_max))
            return v / over if over > 1.0 else v
        return q_dot


def choose_free_joint(robot, frames: tuple[str, str], leader: list[int], follower_arm: list[int],
                      q_target: np.ndarray, Q, every: int = 10) -> int:
    """The joint of the follower arm (an index of ``follower_arm``'s, into q) whose freedom leaves the grasp's
    IK best conditioned over the samples of Q (demos, each (T, N)) (the largest smallest σ_min of J_f)."""
    best, best_s = None, -1.0
    samples = np.concatenate([np.asarray(q, float) for q in Q])[::every]
    for j in follower_arm:
        spec = grasp_spec(robot, frames, [k for k in follower_arm if k != j], q_target)
        chain = ClosedChain(spec, robot)
        s = min(chain.sigma_min(q) for q in samples)
        if s > best_s:
            best, best_s = j, s
    return best


def grasp_spec(robot, frames: tuple[str, str], follower: list[int], q_target: np.ndarray) -> ChainSpec:
    """The chain of ``robot``'s hands ``frames`` (leader, follower) holding the grasp they have at q_target (N,);
    follower: the indices (into q) of the 6 joints the grasp determines."""
    import pinocchio as pin
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q_target)
    T_lead, T_fol = (data.oMf[robot.model.getFrameId(f)] for f in frames)
    G = T_lead.inverse() * T_fol
    return ChainSpec(robot.name, tuple(robot.joint_names), np.asarray(q_target, float), tuple(frames),
                     tuple(robot.joint_names[k] for k in follower), G.translation.copy(),
                     rot_to_quat(G.rotation[None])[0])


#: how far [m], [rad] the hands' relative pose may stray along the demos from the attractor's before
#: ``grasp_fields`` refuses them (they then do not hold one rigid object)
HOLD_POS, HOLD_ROT = 1e-3, np.radians(0.5)


def grasp_limbs(robot, leader: str | None = None) -> tuple[str, str] | None:
    """(leader, follower): two of ``robot``'s arms (limbs named "... arm"), the leader ``leader`` or the
    right arm (else the first); None when the robot has no two arms."""
    arms = [limb for limb in robot.limbs if "arm" in limb]
    leader = leader or ("right arm" if "right arm" in robot.limbs else arms[0] if arms else None)
    follower = next((limb for limb in arms if limb != leader), None)
    return None if leader is None or follower is None else (leader, follower)


@dataclass(frozen=True)
class Hold:
    """How far the hands' relative pose strays along demos from the attractor's: the worst position
    [m] and rotation [rad] deviations, and the first (demo, sample) where it strays past HOLD_POS or
    HOLD_ROT (None: nowhere, the hands hold one rigid object)."""

    pos: float
    rot: float
    first_off: tuple[int, int] | None

    @property
    def holds(self) -> bool:
        """Whether the hands hold one rigid object (within HOLD_POS and HOLD_ROT all along)."""
        return self.first_off is None

    def describe(self) -> str:
        """The deviations in mm and degrees."""
        return f"{self.pos * 1e3:.3g} mm, {np.degrees(self.rot):.3g}°"


def _limb_frames(robot, limbs: tuple[str, str]) -> tuple[list[int], list[int], tuple[str, str]]:
    """(leader joints, follower joints, their hand frames) of ``robot``'s two ``limbs``; LPVDSError when
    they are not two limbs of it or the follower has not 7 joints."""
    for limb in limbs:
        if limb not in robot.limbs:
            raise LPVDSError(f"{robot.name}: no limb {limb!r} (limbs: {', '.join(robot.limbs)})")
    if limbs[0] == limbs[1]:
        raise LPVDSError(f"the leader and the follower must be two limbs, got {limbs[0]!r} twice")
    leader, follower = (list(robot.limbs[limb]) for limb in limbs)
    if len(follower) != 7:
        raise LPVDSError(f"{robot.name}'s {limbs[1]} has {len(follower)} joints: the grasp's coordinates need a "
                         f"7-joint follower (6 follow the grasp, one stays free)")
    return leader, follower, tuple(robot.model.frames[robot.ees[limb]].name for limb in limbs)


def hands_hold(robot, Q, q_target: np.ndarray, limbs: tuple[str, str]) -> Hold:
    """How far the relative pose of ``robot``'s hands (of ``limbs``) strays from q_target's (N,) along the
    demos Q (each (T, N) [rad])."""
    leader, follower, frames = _limb_frames(robot, limbs)
    check = ClosedChain(grasp_spec(robot, frames, follower[:6], q_target), robot)   # any follower set: the residual is the grasp's
    pos = rot = 0.0
    first_off = None
    for d, q in enumerate(Q):
        for k, qk in enumerate(np.asarray(q, float)):
            c = check.residual(qk)[0]
            p, r = float(np.linalg.norm(c[:3])), float(np.linalg.norm(c[3:]))
            pos, rot = max(pos, p), max(rot, r)
            if first_off is None and (p > HOLD_POS or r > HOLD_ROT):
                first_off = (d, k)
    return Hold(pos, rot, first_off)


def grasp_chain(robot, Q, q_target: np.ndarray, limbs: tuple[str, str]) -> ChainSpec:
    """The closed chain of ``robot``'s hands holding the grasp they have at q_target (N,), its free follower
    joint the one that keeps the IK best conditioned over the demos Q (each (T, N))."""
    leader, follower, frames = _limb_frames(robot, limbs)
    free = choose_free_joint(robot, frames, leader, follower, q_target, Q)
    return grasp_spec(robot, frames, [k for k in follower if k != free], q_target)


def grasp_fields(robot, Q: np.ndarray, dQ: np.ndarray, q_target: np.ndarray, limbs: tuple[str, str],
                 source: str = "the demos") -> dict:
    """Joint demos of ``robot`` whose two hands hold one object, in the grasp's coordinates: the npz fields
    q, dq (D, T, n) [rad, rad/s], q_target (n,), names (n,) of the free joints, the chain's
    (``ChainSpec.npz_fields``) and q_joints (D, T, N), from Q, dQ (D, T, N) on the robot's joints and
    q_target (N,). limbs: (leader, follower), names of ``robot.limbs`` (the follower's joints but one
    follow the grasp: the one whose freedom keeps the IK best conditioned over the demos). Raises
    DataError (naming ``source``, the demo and the sample) when the hands' relative pose strays more
    than HOLD_POS / HOLD_ROT from the attractor's, LPVDSError when the limbs are not two arms."""
    from lpvds.errors import DataError
    hold = hands_hold(robot, Q, q_target, limbs)
    if not hold.holds:
        d, k = hold.first_off
        raise DataError(f"{source}: demo {d}, sample {k}: the hands' relative pose leaves the target's (up to "
                        f"{hold.describe()} along the demos, at most {HOLD_POS * 1e3:g} mm, {np.degrees(HOLD_ROT):g}° "
                        f"allowed): these demos do not hold one object")
    spec = grasp_chain(robot, Q, q_target, limbs)
    keep = [robot.joint_names.index(j) for j in spec.state]
    return {"q": Q[:, :, keep], "dq": dQ[:, :, keep], "q_target": q_target[keep], "names": np.array(spec.state),
            "q_joints": Q, **spec.npz_fields()}


def grasp_of(robot, demos, leader: str | None = None) -> tuple[ChainSpec | None, str]:
    """The closed chain of joint ``demos`` (:class:`lpvds.data.Demos` on ``robot``'s joints, in its order)
    when two of its arms' hands keep one relative pose along every demo (within HOLD_POS, HOLD_ROT of the
    attractor's: they hold one object), else None; and why, in words."""
    limbs = grasp_limbs(robot, leader)
    if limbs is None:
        return None, f"the {robot.name} has no two arms"
    try:
        hold = hands_hold(robot, demos.x, np.asarray(demos.target, float), limbs)
    except LPVDSError as e:   # the follower is no 7-joint arm
        return None, str(e)
    if not hold.holds:
        return None, (f"the {robot.name}'s hands hold no one object: their relative pose changes by up to "
                      f"{hold.describe()} along the demos")
    spec = grasp_chain(robot, demos.x, np.asarray(demos.target, float), limbs)
    return spec, (f"the {robot.name}'s {limbs[0]} and {limbs[1]} keep one relative pose along every demo, within "
                  f"{hold.describe()}: they hold one object")
