"""One subsystem's learning problem (Theorem 2 of the paper), convex in (A, B) for fixed P.

For subsystem i with state x_i (n), internal input w_i (p) and K mixture components:

    f_i(x_i, w_i) = Σ_k γ_k(x_i) (A_k x_i + B_k w_i),   V_i(x_i) = x_iᵀ P x_i,

    L_k = [[ -D11,  B_kᵀP - D12               ],
           [  ⋆,    ξP + A_kᵀP + P A_k - D22   ]]  ≺ 0   for every k,

with D = [[D11, D12], [D21, D22]] ordered as (w_i, x_i). L_k ≺ 0 says
V̇_i + ξ V_i < [w; x]ᵀ D [w; x]: the subsystem is dissipative with supply rate D.

γ_k reads x_i alone (gating "own") or everything the subsystem sees, z_i = (x_i, w_i) (gating
"inputs", so that a joint's mixture knows where the rest of the arm is). The certificate is the
same either way: V̇_i + ξV_i − [w; x]ᵀD[w; x] = Σ_k γ_k [w; x]ᵀ L_k [w; x] ≤ 0 holds for any
γ_k ≥ 0 that sum to one, whatever γ depends on (:func:`lpvds.mixture.gate_input`).

The fit Σ‖ẋ_i − f_i‖² depends on the data only through a Gram factor R (d×d) and C (d×n),
built once, so every later solve is a small SDP whatever the number of samples. Problems are
built once with cvxpy Parameters (DPP) so that a re-solve does not recompile.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from lpvds.constraints import Interval, check_settings
from lpvds import defaults
from lpvds.errors import SettingsError, SolverError
from lpvds.sdp import CLARABEL_OPTIONS, PROPOSAL_OPTIONS, solve as solve_sdp
from lpvds.mixture import Mixture, fit_mixture, fit_mixture_canonical, gate_input


@dataclass(frozen=True)
class SolverSettings:
    """xi: decay rate ξ [1/s]; eps: strict-LMI margin (P is normalised to λ_min(P) ≥ 1);
    kappa: largest condition number of P; ridge: Tikhonov weight on the Gram matrix;
    n_components: K, or "auto" (BIC); seed: mixture seed; xi_terminal: a faster decay rate
    [1/s] for the components centred within ``terminal_radius`` (scaled units) of the target,
    so that the motion ends as briskly as demonstrated instead of creeping in (None: ξ everywhere);
    gating: what γ_k reads, "inputs" (z_i = (x_i, w_i), everything the subsystem sees) or "own"
    (x_i alone). Either way the certificate is the same (see :func:`gate_input`).
    mixture: "position" (γ fitted on the positions it reads) or "direction" (fitted on them and
    the unit direction of the subsystem's velocity, then marginalised: :func:`fit_mixture`);
    k_max: the largest K "auto" tries (BIC over 2..k_max);
    p_init: the fixed P of V_i = x_iᵀ P x_i (n_i > 1; 1 for n_i = 1): "lyapunov" (AᵀP + PA = −I
    of the linear least-squares fit), "data" (:func:`data_p_init`: P along which the
    demonstrations climb V least), or "best" (of the two, the one whose proposal fits better).
    The certificate is the same whatever they are: they choose γ and P, the LMIs do the rest."""

    xi: float = defaults.XI
    eps: float = 1e-3
    kappa: float = 100.0
    ridge: float = 1e-7
    n_components: int | str = defaults.N_COMPONENTS
    seed: int = 0
    d_max: float = 10.0
    rho: float = defaults.RHO   # the negotiation's ADMM penalty ρ (NegotiationSettings.rho has the same default)
    xi_terminal: float | None = None
    terminal_radius: float = defaults.TERMINAL_RADIUS
    gating: str = defaults.GATING
    mixture: str = "position"
    k_max: int = defaults.K_MAX
    p_init: str = defaults.P_INIT

    def __post_init__(self):
        check_settings(self, SOLVER_CONSTRAINTS)
        if not (self.n_components == "auto" or SOLVER_K.holds(self.n_components)):
            raise SettingsError(f"n_components (mixture components K) must be \"auto\" or {SOLVER_K.describe()}, "
                                f"got {self.n_components!r}", "n_components", self.n_components)
        if self.gating not in GATINGS:
            raise SettingsError(f"gating must be one of {', '.join(GATINGS)}, got {self.gating!r}", "gating", self.gating)
        if self.mixture not in MIXTURES:
            raise SettingsError(f"mixture must be one of {', '.join(MIXTURES)}, got {self.mixture!r}", "mixture", self.mixture)
        if self.p_init not in P_INITS:
            raise SettingsError(f"p_init must be one of {', '.join(P_INITS)}, got {self.p_init!r}", "p_init", self.p_init)


#: The range of every numeric SolverSettings field (checked when the settings are made).
SOLVER_CONSTRAINTS = {
    "xi": Interval(0, None, "neither", "the decay rate ξ in V̇ ≤ −ξV [1/s]"),
    "eps": Interval(0, None, "neither", "the strict-LMI margin ε"),
    "kappa": Interval(1, None, "left", "the largest condition number κ of P"),
    "ridge": Interval(0, None, "left", "the Tikhonov weight"),
    "seed": Interval(0, None, "left", "the mixture seed", integer=True),
    "d_max": Interval(0, None, "neither", "the bound on the supply rates"),
    "rho": Interval(0, None, "left", "the proximal weight ρ (0: no proximal term; the negotiation needs > 0)"),
    "xi_terminal": Interval(0, None, "neither", "the terminal decay rate [1/s]", optional=True),
    "terminal_radius": Interval(0, None, "left", "the terminal region's radius, scaled units"),
    "k_max": Interval(2, None, "left", "the largest K that n_components \"auto\" tries", integer=True),
}
SOLVER_K = Interval(1, None, "left", integer=True)

#: What a subsystem's mixture activations γ_k are functions of (``SolverSettings.gating``).
GATINGS = ("inputs", "own")
#: What γ_k is fitted on (``SolverSettings.mixture``) and how P is chosen (``SolverSettings.p_init``).
MIXTURES = ("position", "direction")
P_INITS = ("lyapunov", "data", "best")
#: a slice's fit of the zero field below which its SDP objective is scaled up (weighted (1/s)², scaled units)
TINY_ENERGY = 1e-4


@dataclass(frozen=True)
class SubsystemData:
    """Scaled data slice of one subsystem: x (M, n), w (M, p), x_dot (M, n); weight (n,) weighs
    each owned coordinate's squared error (scale², so that the fit is in data units, e.g. (rad/s)²)."""

    x: np.ndarray
    w: np.ndarray
    x_dot: np.ndarray
    weight: np.ndarray | None = None


@dataclass
class SubsystemSolution:
    """A (K, n, n), B (K, n, p), P (n, n), D (p+n, p+n) as (w, x); fit is the weighted
    Σ‖ẋ−f‖²/M on the slice; lmi_max the largest eigenvalue of its LMIs (numpy)."""

    A: np.ndarray
    B: np.ndarray
    P: np.ndarray
    D: np.ndarray
    fit: float
    lmi_max: float
    solve_s: float = 0.0
    mixture: Mixture | None = None       # the subsystem's γ_k (fitted by whoever solved it)


def features(gamma: np.ndarray, x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Φ of shape (M, K (n + p)): block k is γ_k · [x, w], for γ (M, K), x (M, n), w (M, p)."""
    z = np.hstack([x, w])
    return (gamma[:, :, None] * z[:, None, :]).reshape(len(z), -1)


def fit_gating(data: SubsystemData, settings: SolverSettings, cache: dict | None = None) -> Mixture:
    """γ_k for one subsystem's slice: on x (M, n) alone (gating "own"), or on [x, w] (M, n + p) (gating "inputs"),
    then fitted on the columns in a canonical order so that subsystems that see the same
    coordinates in another order share one fit (``cache``) and a worker fits the same γ."""
    k_range = (2, settings.k_max)
    if settings.mixture == "direction":   # the direction of the subsystem's own velocity (all it has)
        z = data.x if settings.gating == "own" or data.w.shape[1] == 0 else np.hstack([data.x, data.w])
        return fit_mixture(z, settings.n_components, seed=settings.seed, k_range=k_range, x_dot=data.x_dot)
    if settings.gating == "own" or data.w.shape[1] == 0:
        return fit_mixture(data.x, settings.n_components, seed=settings.seed, k_range=k_range)
    return fit_mixture_canonical(np.hstack([data.x, data.w]), settings.n_components, seed=settings.seed, cache=cache,
                                 k_range=k_range)


def gram_factor(mixture: Mixture, x: np.ndarray, w: np.ndarray, y: np.ndarray, ridge: float,
                chunk: int = 2048) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, C, c0) with Σ‖y − Φ Θ‖²/M + ridge‖Θ‖² = ‖Rᵀ Θ − C‖² + c0 for every Θ, where
    Φ = features(γ(z), x, w) (z = :func:`gate_input`) (M, K (n + p)) and y (M, n); R (d, d) lower triangular and
    C (d, n), d = K (n + p); c0 a float. Φ is built ``chunk`` rows at a time, so
    the memory needed stays a few chunks whatever M is (a slice may be large)."""
    m = len(x)
    G = ridge * m * np.eye(mixture.n_components * (x.shape[1] + w.shape[1]))
    b = np.zeros((G.shape[0], y.shape[1]))
    for s in range(0, m, chunk):
        sl = slice(s, s + chunk)
        phi = features(mixture.gamma(gate_input(mixture, x[sl], w[sl])), x[sl], w[sl])
        G += phi.T @ phi
        b += phi.T @ y[sl]
    R = np.linalg.cholesky(G / m)
    C = sla.solve_triangular(R, b / m, lower=True)
    return R, C, float(np.einsum("mi,mi->", y, y) / m - np.sum(C * C))


def split_theta(theta: np.ndarray, K: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Θ (K (n+p), n) → A (K, n, n), B (K, n, p)."""
    blocks = theta.reshape(K, -1, n)
    return blocks[:, :n].transpose(0, 2, 1).copy(), blocks[:, n:].transpose(0, 2, 1).copy()


def dissipativity_lmi(A, B, P, D, xi: float, p: int):
    """L_k of the module docstring, (p + n, p + n), for numpy arrays or cvxpy expressions (symmetrised).

    A (n, n), B (n, p), P (n, n), D (p + n, p + n) as (w, x); xi: ξ [1/s]; p: the input dimension."""
    PB = P @ B if p else None
    PA = P @ A
    L22 = xi * P + PA.T + PA - D[p:, p:]
    if not p:
        L = L22
    else:
        import cvxpy as cp
        stack = cp.bmat if any(isinstance(v, cp.Expression) for v in (A, B, P, D)) else np.block
        L = stack([[-D[:p, :p], PB.T - D[:p, p:]], [PB - D[p:, :p], L22]])
    return (L + L.T) / 2


def lmi_stack(A: np.ndarray, B: np.ndarray, P: np.ndarray, D: np.ndarray, xis: np.ndarray) -> np.ndarray:
    """Every L_k of the module docstring at once, numpy only: (K, p + n, p + n) for A (K, n, n),
    B (K, n, p), P (n, n), D (p + n, p + n), ξ_k (K,) [1/s]; the same matrices as dissipativity_lmi."""
    K, n = A.shape[:2]
    p = D.shape[0] - n
    PA = P @ A                                                    # (K, n, n)
    L = np.empty((K, p + n, p + n))
    L[:, p:, p:] = np.asarray(xis, float)[:, None, None] * P + PA.transpose(0, 2, 1) + PA - D[p:, p:]
    if p:
        PB = P @ B                                                # (K, n, p)
        L[:, :p, :p] = -D[:p, :p]
        L[:, :p, p:] = PB.transpose(0, 2, 1) - D[:p, p:]
        L[:, p:, :p] = PB - D[p:, :p]
    return (L + L.transpose(0, 2, 1)) / 2


def lmi_max_eig(A, B, P, D, xi) -> float:
    """Largest eigenvalue over k of L_k (numpy, independent of any solver); xi: ξ, or ξ_k (K,) [1/s].

    A (K, n, n), B (K, n, p), P (n, n), D (p + n, p + n), as in :func:`lmi_stack`."""
    xis = np.broadcast_to(np.asarray(xi, dtype=float), (len(A),))
    return float(np.linalg.eigvalsh(lmi_stack(A, B, P, D, xis)).max())


def lyapunov_init(x: np.ndarray, w: np.ndarray, x_dot: np.ndarray, kappa: float) -> np.ndarray:
    """P (n, n) from AᵀP + PA = −I for the least-squares linear fit ẋ ≈ A x + B w, λ_min = 1, cond ≤ kappa.

    x (M, n), w (M, p), x_dot (M, n), scaled (dimensionless, x_dot [1/s]). When that A is not
    Hurwitz, the A of the fit ẋ ≈ A x without the reads (the P the subsystem gets when it reads
    nothing: on coupled data, e.g. two arms holding one box, the reads explain the motion and the
    joint fit's A is often not Hurwitz, and the identity fitted Baxter carry 2-4× worse than the
    no-read P); the identity when neither is."""
    n = x.shape[1]
    if n == 1:
        return np.ones((1, 1))
    # the normal equations from blocks: nothing of M rows is allocated (a slice may be large)
    G = np.block([[x.T @ x, x.T @ w], [w.T @ x, w.T @ w]])
    coef = np.linalg.lstsq(G, np.vstack([x.T @ x_dot, w.T @ x_dot]), rcond=None)[0]
    A = coef[:n].T
    if np.linalg.eigvals(A).real.max() >= 0 and w.shape[1]:
        A = np.linalg.lstsq(x.T @ x, x.T @ x_dot, rcond=None)[0].T
    if np.linalg.eigvals(A).real.max() >= 0:
        return np.eye(n)
    P = sla.solve_continuous_lyapunov(A.T, -np.eye(n))
    lam, V = np.linalg.eigh((P + P.T) / 2)
    lam = np.clip(lam / lam.min(), 1.0, kappa)
    return (V * lam) @ V.T


def data_p_init(x: np.ndarray, x_dot: np.ndarray, kappa: float) -> np.ndarray:
    """P (n, n), λ_min = 1, cond ≤ kappa, along which the demonstrations x (M, n), x_dot (M, n)
    climb V = xᵀPx least: the minimiser of Σ_m max(0, ẋ_mᵀ P x_m / (‖ẋ_m‖ ‖x_m‖)) (the normalised
    V̇/2 wherever it is positive, i.e. where a sample climbs V) over tr P = n, P ⪰ I/kappa. Convex (linear in P), so
    it is the global optimum of that criterion; it plays the part of the estimated P of the
    physically-consistent LPV-DS (Figueroa & Billard 2018), whose criterion is not convex. P is
    then fixed: the fit is solved for it (any P ≻ 0 gives a valid certificate). Falls back to the
    identity when there is nothing to fit or the solver fails. n = 1: [[1]]."""
    n = x.shape[1]
    if n == 1:
        return np.ones((1, 1))
    import cvxpy as cp

    nrm = np.linalg.norm(x, axis=1) * np.linalg.norm(x_dot, axis=1)
    keep = nrm > 1e-9 * max(float(nrm.max()), 1e-300)
    if not keep.any():
        return np.eye(n)
    step = max(1, int(keep.sum()) // 2000)     # at most ~2000 samples: the criterion is a mean, P is n×n
    M = (x_dot[keep][:, :, None] * x[keep][:, None, :] / nrm[keep][:, None, None])[::step].reshape(-1, n * n)
    P = cp.Variable((n, n), symmetric=True)
    prob = cp.Problem(cp.Minimize(cp.sum(cp.pos(M @ cp.vec(P, order="C"))) / len(M)),
                      [P >> np.eye(n) / kappa, cp.trace(P) == n])
    try:
        solve_sdp(prob, "data P")
    except SolverError:
        return np.eye(n)
    lam, V = np.linalg.eigh((P.value + P.value.T) / 2)
    lam = np.clip(lam / max(lam.min(), lam.max() / kappa), 1.0, kappa)
    return (V * lam) @ V.T


class SubsystemSolver:
    """One subsystem's mixture, Gram factor and compiled problem, kept between rounds.

    ``solve(center, P, cap)`` returns the best (A, B, D) for fit + ρ/2‖D − center‖² subject to
    the LMIs L_k ≺ −eps I and D ⪯ cap; ``refine_p`` re-centres P for fixed (A, B, D).
    """

    def __init__(self, data: SubsystemData, settings: SolverSettings = SolverSettings(),
                 mixture: Mixture | None = None, *, mixture_cache: dict | None = None):
        t0 = time.perf_counter()
        self.settings = settings
        self.n, self.p = data.x.shape[1], data.w.shape[1]
        self.mixture = mixture or fit_gating(data, settings, mixture_cache)
        t1 = time.perf_counter()
        self.sqrt_w = np.sqrt(np.ones(self.n) if data.weight is None else np.asarray(data.weight, dtype=float))
        self.R, self.C, self.c0 = gram_factor(self.mixture, data.x, data.w, data.x_dot * self.sqrt_w, settings.ridge)
        self._problem = self._p_problem = self._problem_P = None
        if settings.p_init == "lyapunov" or self.n == 1:
            self.P_init = lyapunov_init(data.x, data.w, data.x_dot, settings.kappa)
        elif settings.p_init == "data":
            self.P_init = data_p_init(data.x, data.x_dot, settings.kappa)
        else:   # "best": of the two, the one whose proposal fits the slice better: a subsystem
            # with inputs, the free proposal (centre 0, D ⪯ d_max I); one without (p = 0, the
            # monolithic LPV-DS), the certified fit under D ⪯ −eps I (V̇ ≤ −ξV on its own)
            cands = [lyapunov_init(data.x, data.w, data.x_dot, settings.kappa),
                     data_p_init(data.x, data.x_dot, settings.kappa)]
            m = self.n + self.p
            cap = -settings.eps * np.eye(m) if self.p == 0 else None
            fits = []
            for P in cands:
                try:
                    fits.append(self.solve(np.zeros((m, m)), P, cap).fit)
                except SolverError:
                    fits.append(np.inf)
            self.P_init = cands[int(np.argmin(fits))]
        self.timings = {"mixture_s": t1 - t0, "gram_s": time.perf_counter() - t1}

    @property
    def K(self) -> int:
        """The number of mixture components."""
        return self.mixture.n_components

    def decay_rates(self) -> np.ndarray:
        """ξ_k (K,) [1/s] in L_k: ξ, or ``xi_terminal`` for the component nearest the target and any
        other centred within ``terminal_radius`` of it. ξ_k ≥ ξ, so every L_k(ξ_k) ≺ 0 implies the
        certified L_k(ξ) ≺ 0."""
        s = self.settings
        xis = np.full(self.K, s.xi)
        if s.xi_terminal is not None:
            dist = np.linalg.norm(self.mixture.means, axis=1)
            xis[(dist <= s.terminal_radius) | (dist == dist.min())] = max(s.xi_terminal, s.xi)
        return xis

    def _build_problem(self, P: np.ndarray):
        """The fit problem for a fixed P (a constant: compiling products of parameters and
        variables costs ~5× more, and P changes only when refined); center and cap are DPP
        parameters, so rounds re-solve without recompiling."""
        import cvxpy as cp
        n, p, K, s = self.n, self.p, self.K, self.settings
        m = n + p
        theta = cp.Variable((K * m, n))
        D = cp.Variable((m, m), symmetric=True)
        center = cp.Parameter((m, m), symmetric=True)
        cap = cp.Parameter((m, m), symmetric=True)
        cons = [D << cap]
        # L_k = H_k vec(Θ) + L_k(0) − D: the Θ-part as one constant matrix per k keeps the
        # expression tree a few nodes deep (compiling is then ~10× faster than atom by atom)
        vec_theta = cp.vec(theta, order="F")
        zero = np.zeros((m, m))
        rows, cols, vals = ([[] for _ in range(K)] for _ in range(3))
        for j in range(K * m * n):   # the image of each basis vector of Θ (sparse: ~2m entries)
            e = np.zeros(K * m * n)
            e[j] = 1.0
            A_j, B_j = split_theta(e.reshape((K * m, n), order="F"), K, n)
            k = (j % (K * m)) // m
            col = dissipativity_lmi(A_j[k], B_j[k], P, zero, 0.0, p).ravel(order="F")
            nz = np.flatnonzero(col)
            rows[k].append(nz); cols[k].append(np.full(len(nz), j)); vals[k].append(col[nz])
        xis = self.decay_rates()
        for k in range(K):
            offset = dissipativity_lmi(np.zeros((n, n)), np.zeros((n, p)), P, zero, xis[k], p)
            H = sp.csr_matrix((np.concatenate(vals[k]), (np.concatenate(rows[k]), np.concatenate(cols[k]))),
                              shape=(m * m, K * m * n))
            L = cp.reshape(H @ vec_theta, (m, m), order="F") + offset - D
            cons.append((L + L.T) / 2 << -s.eps * np.eye(m))
        # a slice whose velocities barely move (a principal layout's trailing modes: 1e-9 of the energy) has
        # its whole objective scaled up to TINY_ENERGY: the same minimiser, inside Clarabel's tolerances
        energy = float(np.sum(self.C ** 2) + self.c0)    # the zero field's fit of the slice
        c = max(1.0, TINY_ENERGY / max(energy, 1e-300))
        cost = c * (cp.sum_squares(self.R.T @ theta @ np.diag(self.sqrt_w) - self.C)
                    + s.rho / 2 * cp.sum_squares(D - center))
        self._problem = (cp.Problem(cp.Minimize(cost), cons), theta, D, center, cap)
        self._problem_P = P.copy()

    def solve(self, center: np.ndarray, P: np.ndarray | None = None, cap: np.ndarray | None = None) -> SubsystemSolution:
        """center, cap: (p+n, p+n) as (w, x); cap None means ‖D‖ ≤ d_max (a free proposal);
        P: (n, n), None for the Lyapunov initialisation. With ``cap`` a budget that composes,
        the answer composes too."""
        t0 = time.perf_counter()
        P = self.P_init if P is None else (np.asarray(P, dtype=float) + np.asarray(P, dtype=float).T) / 2
        if self._problem is None or not np.array_equal(P, self._problem_P):
            self._build_problem(P)
        prob, theta, D, center_par, cap_par = self._problem
        m = self.n + self.p
        free = cap is None
        cap = self.settings.d_max * np.eye(m) if free else np.asarray(cap, dtype=float)
        center = np.asarray(center, dtype=float)
        center_par.value, cap_par.value = (center + center.T) / 2, (cap + cap.T) / 2
        solve_sdp(prob, "subsystem fit", PROPOSAL_OPTIONS if free else CLARABEL_OPTIONS)
        A, B = split_theta(theta.value, self.K, self.n)
        Dv = (D.value + D.value.T) / 2
        return SubsystemSolution(A, B, P, Dv, self.fit_residual(theta.value),
                                 lmi_max_eig(A, B, P, Dv, self.decay_rates()), time.perf_counter() - t0,
                                 mixture=self.mixture)

    def solve_refined(self, center, P=None, cap=None, alternations: int = 1) -> SubsystemSolution:
        """``solve``, then alternate P-step and re-fit, keeping the best fit (monotone); center, cap
        (p+n, p+n) and P (n, n) as in ``solve``."""
        best = self.solve(center, P, cap)
        for _ in range(alternations if self.n > 1 else 0):
            P2 = self.refine_p(best.A, best.B, best.D, best.P)
            trial = self.solve(center, P2, cap)
            trial.solve_s += best.solve_s
            if trial.fit >= best.fit:
                break
            best = trial
        return best

    def _build_p_problem(self):
        import cvxpy as cp
        n, p, K, s = self.n, self.p, self.K, self.settings
        P = cp.Variable((n, n), symmetric=True)
        t = cp.Variable()
        A = [cp.Parameter((n, n)) for _ in range(K)]
        B = [cp.Parameter((n, p)) for _ in range(K)]
        D = cp.Parameter((n + p, n + p), symmetric=True)
        E = np.diag(np.r_[np.zeros(p), np.ones(n)])
        cons = [P >> np.eye(n), P << s.kappa * np.eye(n), t <= 1e3]
        cons += [dissipativity_lmi(A[k], B[k], P, D, s.xi, p) << -s.eps * np.eye(n + p) - t * E for k in range(K)]
        self._p_problem = (cp.Problem(cp.Maximize(t), cons), P, A, B, D)

    def refine_p(self, A: np.ndarray, B: np.ndarray, D: np.ndarray, P_fallback: np.ndarray) -> np.ndarray:
        """P (n, n) with 1 ⪯ P ⪯ kappa that maximises the slack of the x-block of every L_k for
        fixed (A, B, D): the room the next fit has to move A. Falls back to ``P_fallback``."""
        if self._p_problem is None:
            self._build_p_problem()
        prob, P, A_par, B_par, D_par = self._p_problem
        for k in range(self.K):
            A_par[k].value, B_par[k].value = A[k], B[k]
        D_par.value = (D + D.T) / 2
        try:
            solve_sdp(prob, "P refinement")
        except SolverError:
            return P_fallback
        return (P.value + P.value.T) / 2

    def _residual(self, theta: np.ndarray) -> np.ndarray:
        return self.R.T @ theta * self.sqrt_w - self.C

    def fit_residual(self, theta: np.ndarray) -> float:
        """Weighted Σ‖ẋ−f‖²/M (+ ridge term) for stacked parameters Θ of shape (K (n+p), n)."""
        return float(np.sum(self._residual(theta) ** 2) + self.c0)

    def least_squares(self) -> SubsystemSolution:
        """The unconstrained fit (the floor no certificate can beat); D is zero, nothing certified."""
        theta = sla.solve_triangular(self.R.T, self.C, lower=False) / self.sqrt_w
        A, B = split_theta(theta, self.K, self.n)
        m = self.n + self.p
        return SubsystemSolution(A, B, self.P_init, np.zeros((m, m)), self.fit_residual(theta),
                                 lmi_max_eig(A, B, self.P_init, np.zeros((m, m)), self.settings.xi), mixture=self.mixture)


_WARM = False


def import_solvers() -> float:
    """Import cvxpy and scikit-learn and run each once on a toy problem (their lazy imports and
    first-call set-up are a fixed start-up cost, once per process); returns the seconds spent."""
    global _WARM
    t0 = time.perf_counter()
    if not _WARM:
        import cvxpy as cp

        fit_mixture(np.linspace(0.0, 1.0, 20)[:, None], 2)
        X = cp.Variable((2, 2), symmetric=True)
        solve_sdp(cp.Problem(cp.Minimize(cp.trace(X)), [X >> np.eye(2)]), "warm-up")
        _WARM = True
    return time.perf_counter() - t0
