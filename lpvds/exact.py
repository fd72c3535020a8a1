"""The certificate proved in exact rational arithmetic: no tolerance, no rounding.

Every float64 of a model file is a rational number, m · 2^e exactly (a dyadic rational; sums,
products and transposes of such matrices stay dyadic, so all of it is integer arithmetic in
python-flint's ``fmpz_mat``, :class:`Dyadic`). From the stored arrays alone, this module re-derives:

  * every Theorem-2 LMI of every subsystem i and component k (the matrices of
    :func:`lpvds.subsystem.dissipativity_lmi`, with the certified rate ξ of the model file),

        L_ik = [[ −D11,           B_kᵀP − D12                 ],
                [ P B_k − D21,    ξP + A_kᵀP + P A_k − D22    ]],

    with P and D replaced by their symmetric parts (P + Pᵀ)/2, (D + Dᵀ)/2: V_i = x_iᵀ P x_i and
    the supply rate [w; x]ᵀ D [w; x] see only those, so the LMI is about the stored functions;
  * the μ-LMI C = Σ_i μ_i T_iᵀ D_i T_i (:func:`lpvds.composition.composition_matrix`);
  * every P_i, and every μ_i > 0, ξ ≥ 0;
  * with a speed factor σ (:mod:`lpvds.speed`), every stored pace coefficient c_kj in (0, 1], so that
    σ = 1 / Σ_k γ_k Σ_j c_kj B_j ≥ 1 at every state (B_j ≥ 0, Σ_j B_j = 1; the gate's γ_k ≥ 0,
    Σ_k γ_k = 1, whether a mixture on the state or splines in f's decay rate).

and proves L_ik ≺ 0, P_i ≻ 0 and C ⪯ 0. What is proved and what the sampled V̇ check adds:
``docs/certificate.md``.

Definiteness, exactly (:func:`positive_definite`). Two proofs, both in exact arithmetic:

  * ``"ldl"``: the LDLᵀ factorisation without pivoting, computed fraction-free (Bareiss, FLINT's
    ``fmpz_mat.fflu`` on the integer matrix, the rational one times a positive factor). Its k-th
    diagonal entry is the k-th leading principal minor d_k, the LDLᵀ pivots are d_k / d_(k−1), so
    all pivots are positive iff every d_k > 0 (Sylvester). A zero leading minor makes FLINT swap
    rows; the matrix is then not positive definite, and the answer is no. Exact both ways.
  * ``"congruence"`` (for matrices above :data:`LDL_MAX` rows, tried first because Bareiss's
    numbers grow to thousands of bits there): from a float Cholesky factor R of the matrix (an
    approximation only), W = 2^s R⁻¹ rounded to integers and cut to its lower triangle,
    B = W M Wᵀ is computed exactly. W is lower triangular with a nonzero diagonal, hence
    nonsingular, so B and M have the same inertia (Sylvester's law of inertia); B ≈ 2^2s I, and a
    positive diagonal that strictly dominates every row (Gershgorin, compared exactly) proves
    B ≻ 0, hence M ≻ 0. The floats only choose W. When it does not go through (M near singular,
    or not definite), the exact LDLᵀ decides. For a subsystem that reads many coordinates
    (p ≫ n: per-joint), B is built by blocks (:func:`congruence_by_blocks`), so that the
    p × p part common to all its K LMIs is computed once.

The semidefinite μ-LMI: −C ≻ 0 by the above; failing that, −C ⪰ 0 by an exact LDLᵀ in which a zero
pivot is allowed only when the rest of its row is zero (a 2×2 minor [[0, b], [b, c]] with b ≠ 0
has determinant −b² < 0).

Pure computation: no I/O, no solver.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
from flint import fmpq, fmpq_mat, fmpz, fmpz_mat

#: Matrices up to this many rows are decided by the exact LDLᵀ directly; larger ones try the
#: exact congruence first (much faster there), then the LDLᵀ.
LDL_MAX = 16

#: The method name recorded in results: every inequality is decided in exact rational arithmetic
#: ("verified-float" would name a floating-point bound; this module never uses one).
METHOD = "exact"


@dataclass(frozen=True)
class ExactResult:
    """proved: every inequality of the certificate holds exactly; failures: one line per failed
    inequality, naming it (subsystem i, component k; the μ-LMI; P_i; μ; the speed factor);
    method: "exact"; proofs: how many matrices each definiteness proof decided ("ldl",
    "congruence", "semidefinite"); matrices: how many matrices were decided; seconds: wall time [s]."""

    proved: bool
    failures: tuple[str, ...]
    method: str = METHOD
    matrices: int = 0
    proofs: dict = field(default_factory=dict)
    seconds: float = 0.0

    def to_dict(self) -> dict:
        """Every field as a plain dict (failures as a list), for JSON."""
        d = asdict(self)
        d["failures"] = list(self.failures)
        return d


# -- floats to rationals ------------------------------------------------------------------------
def rational(x: float) -> fmpq:
    """The float x (finite) as the rational it is, exactly."""
    return fmpq(*float(x).as_integer_ratio())


def to_fmpq(a: np.ndarray) -> fmpq_mat:
    """A float array of shape (r, c) (or (r,), taken as a column) as an exact rational matrix."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if not np.isfinite(a).all():
        raise ValueError("non-finite entries have no rational value")
    return fmpq_mat(a.shape[0], a.shape[1], [fmpq(*x.as_integer_ratio()) for x in a.ravel().tolist()])


@dataclass(frozen=True)
class Dyadic:
    """The exact matrix Z · 2^e (Z an integer ``fmpz_mat``, e an int): every float64 array is one,
    and sums, products and transposes of them stay dyadic, so that everything below is integer
    arithmetic in C."""

    Z: fmpz_mat
    e: int

    @classmethod
    def of(cls, a) -> "Dyadic":
        """The float array a (r, c) (or a scalar, as 1 × 1), exactly."""
        a = np.atleast_2d(np.asarray(a, dtype=float))
        if not np.isfinite(a).all():
            raise ValueError("non-finite entries have no rational value")
        mant, ex = np.frexp(a)                              # a = mant · 2^ex, |mant| in [0.5, 1)
        m = np.ldexp(mant, 53).astype(np.int64)             # exact: |m| < 2^53
        ex = ex.astype(np.int64) - 53
        nz = m != 0
        low = np.where(nz, m & -m, 1)                        # drop trailing zero bits: smaller integers
        tz = (np.frexp(low.astype(float))[1] - 1).astype(np.int64)
        m, ex = m >> tz, ex + tz
        e = int(ex[nz].min()) if nz.any() else 0
        shift = np.where(nz, ex - e, 0)
        r, c = a.shape
        return cls(fmpz_mat(r, c, [mi << si for mi, si in zip(m.ravel().tolist(), shift.ravel().tolist())]), e)

    def at(self, e: int) -> fmpz_mat:
        """Z · 2^(self.e − e), the integer matrix of the same value at exponent e ≤ self.e."""
        return self.Z * (fmpz(2) ** (self.e - e)) if self.e > e else self.Z

    def __add__(self, other: "Dyadic") -> "Dyadic":
        e = min(self.e, other.e)
        return Dyadic(self.at(e) + other.at(e), e)

    def __neg__(self) -> "Dyadic":
        return Dyadic(-self.Z, self.e)

    def __sub__(self, other: "Dyadic") -> "Dyadic":
        return self + (-other)

    def __matmul__(self, other: "Dyadic") -> "Dyadic":
        return Dyadic(self.Z * other.Z, self.e + other.e)

    def times(self, scalar: "Dyadic") -> "Dyadic":
        """Scaled by a 1 × 1 Dyadic."""
        return Dyadic(self.Z * scalar.Z[0, 0], self.e + scalar.e)

    @property
    def T(self) -> "Dyadic":
        """The transpose, (c, r) for a matrix (r, c)."""
        return Dyadic(self.Z.transpose(), self.e)

    def block(self, rows: slice, cols: slice) -> "Dyadic":
        """The sub-matrix [rows, cols] (same exponent)."""
        sub = [r[cols] for r in self.Z.tolist()[rows]]
        nr, nc = len(sub), (len(sub[0]) if sub else 0)
        return Dyadic(fmpz_mat(nr, nc, [v for r in sub for v in r]), self.e)

    def half(self) -> "Dyadic":
        """The matrix divided by two (same shape), exactly."""
        return Dyadic(self.Z, self.e - 1)

    def sym(self) -> "Dyadic":
        """(M + Mᵀ) / 2."""
        return Dyadic(self.Z + self.Z.transpose(), self.e - 1)

    def to_fmpq(self) -> fmpq_mat:
        """The same value as an exact rational matrix (same shape)."""
        two = fmpq(2) ** self.e
        return fmpq_mat(self.Z.nrows(), self.Z.ncols(), [fmpq(v) * two for v in self.Z.entries()])


def _integer(M) -> fmpz_mat:
    """An integer matrix with the signs of M's pivots: M itself, or M times its denominator."""
    return M if isinstance(M, fmpz_mat) else M.numer_denom()[0]


# -- definiteness -------------------------------------------------------------------------------
def ldl_pivots_positive(M) -> int | None:
    """None when every pivot of the LDLᵀ of the symmetric M (n, n) (fmpq_mat or fmpz_mat; no pivoting) is
    > 0, i.e. M ≻ 0; else the index (0-based) of the first pivot that is not."""
    Z = _integer(M)
    n = Z.nrows()
    if n == 0:
        return None
    perm, _L, _D, U = Z.fflu()               # Bareiss: U[k, k] is the leading principal minor d_k
    for k in range(n):
        if perm[k, k] != 1 or not U[k, k] > 0:   # a row swap: a leading minor is 0
            return k
    return None


#: Bits of the fixed-point congruence W (its largest entry is about 2^W_BITS).
W_BITS = 24


def _congruence(M, approx: np.ndarray) -> bool:
    """True when B = W Z Wᵀ is strictly diagonally dominant with a positive diagonal, exactly
    (Z: M as an integer matrix; W: an integer lower-triangular matrix with a nonzero diagonal,
    2^s R⁻¹ rounded, R a float Cholesky factor of ``approx`` ≈ M): then M ≻ 0. False proves nothing."""
    try:
        R = np.linalg.cholesky((approx + approx.T) / 2)           # approx = R Rᵀ, R lower
    except np.linalg.LinAlgError:
        return False
    with np.errstate(all="ignore"):
        W = np.tril(np.linalg.solve(R, np.eye(len(R))))           # ≈ R⁻¹
        if not np.isfinite(W).all():
            return False
        W = np.rint(np.ldexp(W, W_BITS - int(np.ceil(np.log2(np.abs(W).max())))))
    if not (np.diag(W) != 0).all():
        return False
    n = len(W)
    Wz = fmpz_mat(n, n, [int(v) for v in W.ravel().tolist()])     # exact: integers
    Z = _integer(M)
    for i, row in enumerate((Wz * Z * Wz.transpose()).tolist()):  # ≈ c R⁻¹ (R Rᵀ) R⁻ᵀ = c I, c > 0
        d = row[i]
        if not (d > 0 and 2 * d > sum(map(abs, row))):
            return False
    return True


def positive_definite(M, approx: np.ndarray | None = None) -> tuple[bool, str, int | None]:
    """Decide M ≻ 0 exactly for a symmetric M (n, n), an fmpq_mat or an fmpz_mat. approx: a float
    approximation of M, up to a positive factor (n, n), used only to choose the congruence;
    without it, or for n ≤ LDL_MAX, the exact LDLᵀ alone. Returns (holds, proof: "ldl" or
    "congruence", the first non-positive LDLᵀ pivot (0-based) or None)."""
    if approx is not None and M.nrows() > LDL_MAX and _congruence(M, approx):
        return True, "congruence", None
    bad = ldl_pivots_positive(M)
    return bad is None, "ldl", bad


def positive_semidefinite(M) -> int | None:
    """None when the symmetric M (n, n) (fmpq_mat or fmpz_mat) is ⪰ 0 (exact LDLᵀ: every pivot ≥ 0, a
    zero pivot only with the rest of its row zero); else the index of the pivot where that fails."""
    n = M.nrows()
    a = [[fmpq(M[i, j]) for j in range(n)] for i in range(n)]
    for k in range(n):
        d = a[k][k]
        if d < 0:
            return k
        if d == 0:
            if any(a[k][j] != 0 for j in range(k + 1, n)):
                return k
            continue
        row_k = a[k]
        for i in range(k + 1, n):
            if row_k[i] == 0:
                continue
            f = row_k[i] / d
            row_i = a[i]
            for j in range(k + 1, n):
                if row_k[j] != 0:
                    row_i[j] -= f * row_k[j]
    return None


def _fixed(W: np.ndarray, shift: int) -> fmpz_mat | None:
    """round(W · 2^shift) as an integer matrix (exact); None when W is not finite."""
    if not np.isfinite(W).all():
        return None
    Wi = np.rint(np.ldexp(W, shift))
    return fmpz_mat(Wi.shape[0], Wi.shape[1], [int(v) for v in Wi.ravel().tolist()])


def _dominant_rows(diag, rowsum) -> bool:
    """Every 2 d_i > Σ_j |B_ij| (a positive diagonal that strictly dominates its row)."""
    return all(d > 0 and 2 * d > r for d, r in zip(diag, rowsum))


def congruence_by_blocks(D11: fmpz_mat, Es: list[fmpz_mat], Hs: list[fmpz_mat], approx: np.ndarray) -> list[bool]:
    """For every k, whether the exact congruence proves M_k = [[D11, E_kᵀ], [E_k, H_k]] ≻ 0
    (integer matrices on one scale; approx (K, p + n, p + n): float approximations of the M_k).

    As :func:`_congruence` with W_k = [[W1, 0], [G_k, C_k]] (integers: lower triangular with a
    nonzero diagonal), but B_k = W_k M_k W_kᵀ is built by blocks so that W1 D11 W1ᵀ, the costly
    part when the subsystem reads many coordinates (p ≫ n), is computed once for all k:
    B21 = (G_k D11 + C_k E_k) W1ᵀ, B22 = (G_k D11 + C_k E_k) G_kᵀ + (G_k E_kᵀ + C_k H_k) C_kᵀ.
    False proves nothing (the caller then decides M_k by the exact LDLᵀ)."""
    K, p = len(Es), D11.nrows()
    no = [False] * K
    A11 = approx[0][:p, :p]
    try:
        W1 = np.tril(np.linalg.solve(np.linalg.cholesky((A11 + A11.T) / 2), np.eye(p)))
    except np.linalg.LinAlgError:
        return no
    GC = []
    for k in range(K):
        Ef, Hf = approx[k][p:, :p], approx[k][p:, p:]
        try:
            Y = np.linalg.solve(A11, Ef.T)                                   # D11⁻¹ E_kᵀ
            S = Hf - Ef @ Y
            C = np.tril(np.linalg.solve(np.linalg.cholesky((S + S.T) / 2), np.eye(len(S))))
            GC.append((-C @ Y.T, C))
        except np.linalg.LinAlgError:
            GC.append(None)
    with np.errstate(all="ignore"):
        big = max([np.abs(W1).max()] + [max(np.abs(g).max(), np.abs(c).max()) for g, c in filter(None, GC)])
        if not (np.isfinite(big) and big > 0):
            return no
        shift = W_BITS - int(np.ceil(np.log2(big)))
        W1z = _fixed(W1, shift)
    if W1z is None or any(W1z[i, i] == 0 for i in range(p)):
        return no
    rows11 = (W1z * D11 * W1z.transpose()).tolist()
    diag11 = [rows11[i][i] for i in range(p)]
    sum11 = [sum(map(abs, row)) for row in rows11]
    if not _dominant_rows(diag11, sum11):           # D11's part alone is not dominant: B_k are not
        return no
    W1zT = W1z.transpose()
    out = []
    for k, gc in enumerate(GC):
        Gz, Cz = (None, None) if gc is None else (_fixed(gc[0], shift), _fixed(gc[1], shift))
        if Gz is None or Cz is None or any(Cz[i, i] == 0 for i in range(Cz.nrows())):
            out.append(False)
            continue
        T = Gz * D11 + Cz * Es[k]                                             # (n, p)
        r21 = (T * W1zT).tolist()
        r22 = (T * Gz.transpose() + (Gz * Es[k].transpose() + Cz * Hs[k]) * Cz.transpose()).tolist()
        n = len(r22)
        col = [sum(abs(r21[l][i]) for l in range(n)) for i in range(p)]
        ok = (_dominant_rows(diag11, [a + c for a, c in zip(sum11, col)])
              and _dominant_rows([r22[l][l] for l in range(n)],
                                 [sum(map(abs, r21[l])) + sum(map(abs, r22[l])) for l in range(n)]))
        out.append(ok)
    return out


# -- the certificate ----------------------------------------------------------------------------
def theorem2_blocks(part, xi: float, p: int, D: "Dyadic | None" = None
                    ) -> tuple[fmpz_mat, fmpz_mat | None, list[fmpz_mat], list[fmpz_mat]]:
    """(P_s, D11, [E_k], [H_k]) of one subsystem (a :class:`lpvds.model.SubsystemModel`), exactly:
    −L_k = [[D11, E_kᵀ], [E_k, H_k]] (ordered (w, x) as the model stores D; D11 None when p = 0),
    P_s (n, n), D11 (p, p), E_k (n, p), H_k (n, n); xi: ξ [1/s];
    with P_s = (P + Pᵀ)/2, D_s = (D + Dᵀ)/2, E_k = D21 − P_s B_k, H_k = −(ξP_s + A_kᵀP_s + P_sA_k − D22).
    Every block is an integer matrix on one scale 2^e (a positive factor, dropped), so that the
    blocks assemble into −L_k times 2^−e; P_s on its own scale. D: part.D as a Dyadic, when
    already converted."""
    P = Dyadic.of(part.P).sym()
    D = Dyadic.of(part.D) if D is None else D
    w, x_ = slice(0, p), slice(p, None)
    D22 = D.block(x_, x_).sym()
    x = Dyadic.of(xi)
    D21 = (D.block(x_, w) + D.block(w, x_).T).half() if p else None
    Hs, Es = [], []
    for k in range(len(part.A)):
        PA = P @ Dyadic.of(part.A[k])
        Hs.append(-(P.times(x) + PA.T + PA - D22))                  # symmetric: P, D22 are
        if p:
            Es.append(D21 - P @ Dyadic.of(part.B[k]))
    D11 = D.block(w, w).sym() if p else None
    e = min(b.e for b in Hs + Es + ([D11] if p else []))
    return P.Z, (D11.at(e) if p else None), [E.at(e) for E in Es], [H.at(e) for H in Hs]


def assemble(D11: fmpz_mat | None, E: fmpz_mat | None, H: fmpz_mat) -> fmpz_mat:
    """[[D11, Eᵀ], [E, H]], (p + n, p + n) for D11 (p, p), E (n, p), H (n, n) (H alone when D11 is None)."""
    if D11 is None:
        return H
    r11, r12, r21, r22 = D11.tolist(), E.transpose().tolist(), E.tolist(), H.tolist()
    return fmpz_mat([x + y for x, y in zip(r11, r12)] + [x + y for x, y in zip(r21, r22)])


def theorem2_lmis(part, xi: float, p: int) -> tuple[fmpz_mat, list[fmpz_mat]]:
    """(P_s (n, n), [−L_k (p + n, p + n) for every component k]) as integer matrices (each times a
    positive power of two); xi: ξ [1/s], p: the subsystem's input dimension."""
    P, D11, Es, Hs = theorem2_blocks(part, xi, p)
    return P, [assemble(D11, Es[k] if p else None, Hs[k]) for k in range(len(Hs))]


def composition(model, Ds: "list[Dyadic] | None" = None) -> fmpz_mat:
    """C = Σ_i μ_i T_iᵀ D_i T_i (n, n), exactly, with D_i's symmetric part, as an integer matrix
    times a positive power of two (dropped). Ds: the D_i as Dyadics, when already converted."""
    n = model.n
    total = None
    Ds = [Dyadic.of(p.D) for p in model.parts] if Ds is None else Ds
    for sub, D, m in zip(model.layout.subsystems, Ds, np.asarray(model.mu, float)):
        coords = sub.coords
        T = Dyadic(fmpz_mat(len(coords), n, [int(c == j) for c in coords for j in range(n)]), 0)
        term = T.T @ D.sym().times(Dyadic.of(m)) @ T
        total = term if total is None else total + term
    return total.Z


def prove(model) -> ExactResult:
    """Prove ``model``'s certificate (a :class:`lpvds.model.Model`) exactly: every −L_k (p_i + n_i, p_i + n_i),
    every P_i (n_i, n_i), the μ-LMI (n, n), μ and the speed factor; see the module docstring."""
    from lpvds.composition import composition_matrix
    from lpvds.subsystem import SOLVER_CONSTRAINTS, lmi_stack

    t0 = time.perf_counter()
    failures: list[str] = []
    proofs = {"ldl": 0, "congruence": 0, "semidefinite": 0}
    count = 0
    xi = float(model.xi)
    if not SOLVER_CONSTRAINTS["xi"].holds(xi):   # the one rule for ξ (lpvds.subsystem), strictly > 0
        failures.append(f"the decay rate ξ = {xi!r} is not > 0")
        xi = 0.0 if not np.isfinite(xi) else xi
    Dq = [Dyadic.of(part.D) for part in model.parts]
    for i, (sub, part) in enumerate(zip(model.layout.subsystems, model.parts)):
        P, D11, Es, Hs = theorem2_blocks(part, xi, sub.p, Dq[i])
        Ps, Ds = (part.P + part.P.T) / 2, (part.D + part.D.T) / 2
        ok, how, bad = positive_definite(P, Ps)
        proofs[how] += 1
        count += 1
        if not ok:
            failures.append(f"subsystem {i}: P is not positive definite "
                            f"(exact LDLᵀ pivot {bad + 1} of {sub.n} ≤ 0)")
        big = sub.p + sub.n > LDL_MAX
        approx = -lmi_stack(part.A, part.B, Ps, Ds, np.full(len(part.A), xi)) if big else None
        by_blocks = congruence_by_blocks(D11, Es, Hs, approx) if big and sub.p else [False] * len(Hs)
        for k in range(len(Hs)):
            count += 1
            if by_blocks[k]:
                proofs["congruence"] += 1
                continue
            negL = assemble(D11, Es[k] if sub.p else None, Hs[k])
            ok, how, bad = positive_definite(negL, None if approx is None else approx[k])
            proofs[how] += 1
            if not ok:
                failures.append(f"subsystem {i}, component {k}: Theorem-2 LMI is not negative definite "
                                f"(exact LDLᵀ pivot {bad + 1} of {negL.nrows()} of −L has the wrong sign)")
    mu = np.asarray(model.mu, dtype=float)
    for i in np.flatnonzero(~(mu > 0)):
        failures.append(f"subsystem {i}: μ = {mu[i]!r} is not > 0")
    negC = -composition(model, Dq)
    count += 1
    approx = -composition_matrix(model.layout, [(p.D + p.D.T) / 2 for p in model.parts], mu)
    ok, how, _ = positive_definite(negC, approx)
    if ok:
        proofs[how] += 1
    else:                                   # strictly definite fails: semidefinite is what is needed
        proofs["semidefinite"] += 1
        bad = positive_semidefinite(negC)
        if bad is not None:
            failures.append(f"composition: the μ-LMI Σ μ_i T_iᵀ D_i T_i is not negative semidefinite "
                            f"(exact LDLᵀ pivot {bad + 1} of {negC.nrows()} of −C has the wrong sign)")
    speed = getattr(model, "speed", None)
    if speed is not None:
        pace = np.asarray(speed.pace, dtype=float).ravel()   # (K, m + 2) flattened: every coefficient
        bad = [j for j, c in enumerate(pace.tolist()) if not (np.isfinite(c) and 0 < rational(c) <= 1)]
        if bad:
            failures.append(f"speed factor: pace coefficient {bad[0]} = {pace[bad[0]]!r} is not in (0, 1] "
                            f"(σ ≥ 1 is not proved)")
    return ExactResult(not failures, tuple(failures), METHOD, count, proofs, time.perf_counter() - t0)
