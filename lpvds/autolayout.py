"""A decomposition proposed from the demonstrations (``--layout auto``).

Coordinates of one mechanism vary together from demonstration to demonstration: when a demo of
an arm runs early, late, wide or slow, all its joints do. Coordinates of independent mechanisms
(two arms doing their own tasks) vary independently. So:

1. each demo's velocities are resampled on its own normalised time (T samples), and the mean over
   demos is removed: what remains, R (D, T, n), is how each demo deviates;
2. the affinity of coordinates i, j is how much of their deviations co-vary across demos at the
   same moment: Σ_t (Σ_d R_i R_j)² / Σ_t (Σ_d R_i²)(Σ_d R_j²), a time-weighted r² (the sign of
   the relation may change along the motion); its null distribution comes from pairing the demos
   at random (a permutation test: the demos of j reassigned to other demos of i);
3. clusters are merged greedily, always the pair with the largest z-score of their mean affinity
   against its null (the demos of one cluster permuted as a block), while z ≥ ``z_merge`` (3: one
   arm's joints end up together, two arms doing their own tasks never do), and never into a
   subsystem of more than ``max_block`` coordinates (7, one arm: a subsystem's problem stays the
   size of one arm's whatever n is, and two coupled arms stay two subsystems that read each other).
   The threshold is lowered where z_merge asks more than the data can say: with few demos (the
   permutation null of 6 demos is so wide that a coordinate against itself scores z ≈ 4.5, so the
   threshold is a third of that score) and when few pairs are left to compare (3 is the chance
   maximum of many pairs; the last pair of two clusters is one comparison, merged from z ≈ 1.9),
   never below z = 1.5;
4. a subsystem reads a coordinate of another when their z-score is ≥ ``z_read`` (the sparsity
   threshold for who reads whom);
5. a subsystem also reads what it needs to explain its own velocity: demos that do not differ
   together can still be coupled in their shape (a joint that swings out and back while the others
   move on is not a function of its own position). How well q̇_own is predicted from the
   coordinates a subsystem sees is measured on held-out demos (k-nearest-neighbour regression,
   leave demos out), and the coordinate that lowers that error most is added while it lowers it
   by at least ``read_gain`` (relative) and 0.02 (absolute). Above 16 candidates only the 16 that
   explain most of the held-out error on their own (a binned fit of the residual on each
   coordinate, numpy bincounts) are tried, so step 5 grows as n, not n²;
6. and it reads what the DS's own form needs: near the target an LPV-DS is linear in what a
   subsystem sees, and coupled mechanisms (a whole body keeping its balance, a wrist following the
   shoulder) make q̇_own a linear function of coordinates it neither co-varies with (step 4) nor
   needs for its shape (step 5). The coordinate that lowers the held-out error of the linear
   least-squares fit of q̇_own most is added while it lowers it by at least ``linear_gain``
   (0.5: by half; held out, so a coordinate that fits only noise raises the error, and one of a
   mechanism that merely runs in step with it, a proxy for the phase, lowers it by a third or so on
   the tests' data and is not read). Every fit comes
   from per-fold Gram matrices of all coordinates, computed once: a step costs small solves, no
   pass over the samples.

On a closed chain's data (two hands holding one object, learned on the joints the grasp leaves free:
:mod:`lpvds.chain`) the arms are found among all the chain's joints, where they move, and the layout is
projected onto the free ones (``project_onto_chain``).

Steps 1-4 and 6 are numpy on the demos; step 5 uses scipy's k-d tree for the neighbours. No model of
the DS is fitted.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations
from statistics import NormalDist

import numpy as np

from lpvds.chain import ChainSpec
from lpvds.data import Demos, from_arrays
from lpvds.errors import LayoutError
from lpvds.layout import Layout, Subsystem, coordinate_runs


@dataclass(frozen=True)
class AutoLayout:
    """layout: the proposal; merges: (z, owns after the merge) in order; z: (n, n) coordinate z-scores;
    z_perfect: the median z-score of a coordinate against itself (the largest z these demos can give)."""

    layout: Layout
    merges: tuple[tuple[float, tuple[int, ...]], ...]
    z: np.ndarray
    z_perfect: float = float("nan")

    def describe(self, names: tuple[str, ...] = ()) -> str:
        """One line per subsystem: the coordinates it owns and reads, numbered from 1, with names."""
        def coords(cs):
            return coordinate_runs(cs, names)
        N = len(self.layout.subsystems)
        lines = [f"auto layout: {N} subsystem{'' if N == 1 else 's'} (merged while z ≥ threshold; last merge "
                 f"z = {self.merges[-1][0]:.1f})" if self.merges else "auto layout: no coordinates vary together"]
        lines += [f"  {i}: owns {coords(s.owns)}; reads {coords(s.reads)}" for i, s in enumerate(self.layout.subsystems)]
        return "\n".join(lines)


def deviations(demos: Demos, samples: int = 200) -> np.ndarray:
    """R (D, samples, n): each demo's velocities on its own normalised time, minus the mean over
    demos, each coordinate scaled to unit RMS (a coordinate that never deviates stays 0)."""
    grid = np.linspace(0.0, 1.0, samples)
    rows = []
    for v, t in zip(demos.x_dot, demos.t):
        s = (t - t[0]) / (t[-1] - t[0])
        rows.append(np.stack([np.interp(grid, s, v[:, j]) for j in range(v.shape[1])], axis=1))
    R = np.stack(rows)
    R -= R.mean(axis=0, keepdims=True)
    rms = np.sqrt(np.mean(R ** 2, axis=(0, 1)))
    return np.divide(R, rms, out=np.zeros_like(R), where=rms > 1e-12 * max(1.0, rms.max()))


def _demo_pairings(D: int, count: int, seed: int) -> np.ndarray:
    """(P, D) permutations of the demos other than the identity: all of them when D! − 1 ≤ count."""
    if D <= 6:
        perms = np.array([p for p in permutations(range(D))][1:])
        if len(perms) <= count:
            return perms
    rng = np.random.default_rng(seed)
    perms = np.array([rng.permutation(D) for _ in range(count)])
    return perms[~np.all(perms == np.arange(D), axis=1)]


def _heldout_fit(X: np.ndarray, Y: np.ndarray, folds: np.ndarray, cols: list[int], k: int = 10
                 ) -> tuple[float, np.ndarray]:
    """(relative error, predictions (S, m)) of heldout_error."""
    from scipy.spatial import cKDTree
    err, Xc, pred = 0.0, X[:, cols], np.empty_like(Y)
    for f in np.unique(folds):
        train, test = folds != f, folds == f
        kk = min(k, int(train.sum()))
        dist, idx = cKDTree(Xc[train]).query(Xc[test], k=kk)
        dist, idx = dist.reshape(len(idx), kk), idx.reshape(len(idx), kk)
        w = 1.0 / np.maximum(dist, 1e-12)
        pred[test] = np.einsum("sk,skm->sm", w, Y[train][idx]) / w.sum(axis=1, keepdims=True)
        err += float(np.sum((pred[test] - Y[test]) ** 2))
    return err / max(float(np.sum(Y ** 2)), 1e-300), pred


def heldout_error(X: np.ndarray, Y: np.ndarray, folds: np.ndarray, cols: list[int], k: int = 10) -> float:
    """Relative error Σ‖Ŷ − Y‖² / Σ‖Y‖² of predicting Y (S, m) from X[:, cols] (S, n) by inverse-distance
    weighted k-nearest neighbours, each fold (folds (S,): a fold index per sample) predicted from the others."""
    return _heldout_fit(X, Y, folds, cols, k)[0]


def quantile_bins(X: np.ndarray, bins: int = 16) -> np.ndarray:
    """(S, n) int: each sample's bin of each coordinate, ``bins`` bins of about equal counts."""
    edges = np.quantile(X, np.linspace(0.0, 1.0, bins + 1)[1:-1], axis=0)           # (bins − 1, n)
    return np.stack([np.searchsorted(edges[:, j], X[:, j], side="right") for j in range(X.shape[1])], axis=1)


def screen_gains(residual: np.ndarray, bins: np.ndarray, folds: np.ndarray, candidates: list[int]) -> np.ndarray:
    """(len(candidates),): how much of ``residual`` (S, m) each candidate coordinate explains on its
    own on held-out demos: Σ‖r‖² − Σ‖r − r̂_j‖², r̂_j(sample) the mean residual of its bin of
    coordinate j over the other folds (a piecewise-constant fit on one coordinate; numpy bincounts,
    O(S · candidates · m))."""
    B = int(bins.max()) + 1
    C = len(candidates)
    fold_ids, f = np.unique(folds, return_inverse=True)
    F = len(fold_ids)
    cell = (f[:, None] * C + np.arange(C)[None, :]) * B + bins[:, candidates]   # (S, C): (fold, candidate, bin)
    size = F * C * B
    count = np.bincount(cell.ravel(), minlength=size).reshape(F, C, B).astype(float)
    count_out = count.sum(axis=0, keepdims=True) - count                           # over the other folds
    gains = np.zeros(C)
    own = cell - f[:, None] * C * B                                                 # (candidate, bin) index
    for c in range(residual.shape[1]):
        r = residual[:, c]
        total = np.bincount(cell.ravel(), weights=np.repeat(r, C), minlength=size).reshape(F, C, B)
        mean_out = (total.sum(axis=0, keepdims=True) - total) / np.maximum(count_out, 1.0)    # (F, C, B)
        fit = mean_out.reshape(F, C * B)[f[:, None], own]                            # (S, C)
        gains += np.sum(r[:, None] ** 2 - (r[:, None] - fit) ** 2, axis=0)
    return gains


def folded_samples(demos: Demos, n_folds: int, max_samples: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples for held-out fits: every s-th of each demo (about ``max_samples`` in all), positions
    relative to the target X (S, n) and velocities Y (S, n), both divided by the positions' standard
    deviation per coordinate, and each sample's fold (S,) (demo d in fold d mod n_folds)."""
    stride = max(1, sum(len(x) for x in demos.x) // max_samples)
    X = np.concatenate([x[::stride] for x in demos.x]) - demos.target
    Y = np.concatenate([v[::stride] for v in demos.x_dot])
    folds = np.concatenate([np.full(len(x[::stride]), d % n_folds) for d, x in enumerate(demos.x)])
    scale = X.std(axis=0)
    scale[scale < 1e-12 * max(1.0, scale.max())] = 1.0
    X, Y = X / scale, Y / scale
    return X, Y, folds


def explaining_reads(demos: Demos, layout: Layout, *, read_gain: float = 0.15, max_samples: int = 1000,
                     n_folds: int = 5, screen: int | None = 16) -> Layout:
    """The layout with, for each subsystem, the coordinates added to its reads that it needs to
    predict its own velocity on held-out demos (step 5 of the module docstring; greedy forward
    selection). Coordinates are relative to the target and scaled to unit standard deviation.

    screen: at each step of the selection only this many candidates are tried by the k-NN error,
    those whose bins explain most of the current held-out residual (screen_gains); all of them when
    no more than that are left, or with None. So each step costs a screen of O(S · n) bincounts and
    at most ``screen`` k-NN fits: O(n) k-NN fits in all (n/7 subsystems) instead of O(n²) (each
    subsystem trying all n coordinates)."""
    X, Y, folds = folded_samples(demos, n_folds, max_samples)
    bins = quantile_bins(X) if screen is not None else None
    subs = []
    for sub in layout.subsystems:
        seen, own = list(sub.owns) + list(sub.reads), list(sub.owns)
        error, pred = _heldout_fit(X, Y[:, own], folds, seen)
        while len(seen) < layout.n:
            candidates = [j for j in range(layout.n) if j not in seen]
            if screen is not None and len(candidates) > screen:
                gains = screen_gains(Y[:, own] - pred, bins, folds, candidates)
                best = np.argsort(-gains, kind="stable")[:screen]
                candidates = [candidates[i] for i in sorted(best)]
            trial = {j: _heldout_fit(X, Y[:, own], folds, seen + [j]) for j in candidates}
            j, (e, p) = min(trial.items(), key=lambda kv: kv[1][0])
            if e > error * (1 - read_gain) or error - e < 0.02:
                break
            seen, error, pred = seen + [j], e, p
        subs.append(Subsystem(sub.owns, tuple(sorted(seen[len(own):]))))
    return Layout(layout.n, tuple(subs), layout.name)


def _fold_grams(demos: Demos, n_folds: int = 5, max_samples: int = 2000) -> tuple[np.ndarray, ...]:
    """Per fold the Gram blocks of its samples (``folded_samples``): XX (F, n, n), XY (F, n, n), YY (F, n),
    and XX, XY summed over the folds (a fold's training blocks are those less its own)."""
    X, Y, folds = folded_samples(demos, n_folds, max_samples)
    ids = np.unique(folds)
    XX = np.stack([X[folds == f].T @ X[folds == f] for f in ids])
    XY = np.stack([X[folds == f].T @ Y[folds == f] for f in ids])
    YY = np.stack([np.sum(Y[folds == f] ** 2, axis=0) for f in ids])
    return XX, XY, YY, XX.sum(axis=0), XY.sum(axis=0)


#: the linear fits' ridge, relative to a coordinate's Σx² (unit standard deviation: about the samples' count)
LINEAR_RIDGE = 1e-6


def _ridge(grams: tuple[np.ndarray, ...], f: int) -> float:
    XX, _, _, XX_all, _ = grams
    return LINEAR_RIDGE * max(float(np.mean(np.diag(XX_all - XX[f]))), 1e-300)


def linear_heldout(grams: tuple[np.ndarray, ...], cols: list[int], own: list[int]) -> float:
    """Relative held-out error Σ‖Ŷ − Y‖² / Σ‖Y‖² of the linear least-squares fit of the velocities of
    ``own`` from the positions of ``cols``, each fold predicted from the others (``_fold_grams``)."""
    XX, XY, YY, XX_all, XY_all = grams
    c, o = np.ix_(cols, cols), np.ix_(cols, own)
    err = 0.0
    for f in range(len(XX)):
        G = XX_all[c] - XX[f][c] + _ridge(grams, f) * np.eye(len(cols))
        theta = np.linalg.solve(G, XY_all[o] - XY[f][o])                 # (|cols|, |own|)
        err += float(YY[f][own].sum() - 2 * np.sum(theta * XY[f][o]) + np.sum(theta * (XX[f][c] @ theta)))
    return max(err, 0.0) / max(float(YY[:, own].sum()), 1e-300)


def linear_heldout_added(grams: tuple[np.ndarray, ...], cols: list[int], own: list[int], cands: list[int]) -> np.ndarray:
    """``linear_heldout(grams, cols + [j], own)`` for every j of ``cands`` at once (J,): each fit is the one
    on ``cols`` bordered by one row and column (block elimination), so no candidate costs a solve."""
    XX, XY, YY, XX_all, XY_all = grams
    S, C = np.asarray(cols), np.asarray(cands)
    err = np.zeros(len(C))
    for f in range(len(XX)):
        G_all, B_all, H, T = XX_all - XX[f], XY_all - XY[f], XX[f], XY[f]
        lam = _ridge(grams, f)
        G = G_all[np.ix_(S, S)] + lam * np.eye(len(S))
        b, g = B_all[np.ix_(S, own)], G_all[np.ix_(S, C)]                # (s, m), (s, J)
        W = np.linalg.solve(G, np.hstack([b, g]))
        Wb, Wc = W[:, :b.shape[1]], W[:, b.shape[1]:]                      # G⁻¹b, G⁻¹g
        schur = G_all[C, C] + lam - np.sum(g * Wc, axis=0)                 # (J,)
        beta = (B_all[np.ix_(C, own)] - Wc.T @ b) / schur[:, None]         # (J, m): the new row of θ
        # θ_S(j) = Wb − w_j β_jᵀ; test error Y'Y − 2 tr(θᵀ T) + tr(θᵀ H θ) over cols + [j]
        T_S, T_c = T[np.ix_(S, own)], T[np.ix_(C, own)]
        H_SS, H_Sc, eta = H[np.ix_(S, S)], H[np.ix_(S, C)], H[C, C]
        HWb = H_SS @ Wb
        lin = np.sum(Wb * T_S) - np.sum(beta * (Wc.T @ T_S), axis=1) + np.sum(beta * T_c, axis=1)
        wHw, wh = np.sum(Wc * (H_SS @ Wc), axis=0), np.sum(Wc * H_Sc, axis=0)
        bb = np.sum(beta ** 2, axis=1)
        quad = (np.sum(Wb * HWb) - 2 * np.sum(beta * (Wc.T @ HWb), axis=1) + bb * wHw
                + 2 * np.sum(beta * (H_Sc.T @ Wb), axis=1) - 2 * bb * wh + eta * bb)
        err += YY[f][own].sum() - 2 * lin + quad
    return np.maximum(err, 0.0) / max(float(YY[:, own].sum()), 1e-300)


def linear_reads(demos: Demos, layout: Layout, *, linear_gain: float = 0.5, n_folds: int = 5) -> Layout:
    """The layout with, for each subsystem, the coordinates added to its reads that its velocity is a
    linear function of on held-out demos (step 6 of the module docstring; greedy forward selection)."""
    grams = _fold_grams(demos, n_folds)
    subs = []
    for sub in layout.subsystems:
        own = list(sub.owns)
        seen = own + list(sub.reads)
        error = linear_heldout(grams, seen, own)
        while len(seen) < layout.n:
            cands = [j for j in range(layout.n) if j not in seen]
            errors = linear_heldout_added(grams, seen, own, cands)
            j, e = cands[int(np.argmin(errors))], float(errors.min())
            if e > error * (1 - linear_gain):
                break
            seen, error = seen + [j], e
        subs.append(Subsystem(sub.owns, tuple(sorted(seen[len(own):]))))
    return Layout(layout.n, tuple(subs), layout.name)


def propose_layout(demos: Demos, *, z_merge: float = 3.0, z_read: float = 4.0, pairings: int = 200,
                   samples: int = 50, seed: int = 0, read_gain: float | None = 0.15,
                   linear_gain: float | None = 0.5,
                   max_block: int | None = 7, z_relative: float | None = 1 / 3,
                   family_rate: float | None = 0.03, z_floor: float = 1.5) -> AutoLayout:
    """The decomposition of the module docstring. z_merge, z_read: thresholds (null standard
    deviations); pairings: random demo pairings for the null; read_gain: step 5's threshold (None:
    no step 5); linear_gain: step 6's (None: no step 6); max_block: no merge makes a subsystem own
    more coordinates than this (None: no bound).

    The merge threshold of a step is the smallest of three (step 3 of the module docstring):
    z_merge; z_relative × z_perfect, z_perfect the median z-score of a coordinate against itself
    (the largest z these demos can give: about 4.5 from 6 demos, 11-13 from 9, 13-15 from 16; with few
    demos even a perfectly coupled pair cannot reach z_merge; None: not applied); and the z that m
    chance z-scores exceed with probability ``family_rate`` (one-sided normal tail family_rate / m,
    m the pairs that may still merge: 2.9 for the 15 pairs of 6 coordinates, 1.9 for the last pair
    of two clusters; None: not applied); neither lowers it below ``z_floor`` (1.5: from 4 demos a
    third of z_perfect is under 1, noise)."""
    D, n = demos.n_demos, demos.x[0].shape[1]
    if D < 4:
        raise LayoutError(f"--layout auto compares how demonstrations differ: it needs at least 4, got {D}")
    R = deviations(demos, samples)                                   # (D, T, n)
    perms = _demo_pairings(D, pairings, seed)
    pairing = np.concatenate([np.arange(D)[None, :], perms])         # row 0: the demos as recorded
    R_paired = R[pairing]                                            # (1 + P, D, T, n)
    var_t = np.sum(R ** 2, axis=0)                                   # (T, n): Σ_d R²
    denom = np.einsum("ti,tj->ij", var_t, var_t)                     # Σ_t var_i(t) var_j(t)
    stats = np.empty((n, n, 1 + len(perms)))                         # weighted r² over time, per pairing
    R_t = np.ascontiguousarray(R.transpose(1, 2, 0))                 # (T, n, D)
    for p, R_p in enumerate(R_paired):                               # one pairing: (T, n, n) products
        cov_t = R_t @ R_p.transpose(1, 0, 2)                         # Σ_d R_i(d, t) R_j(π(d), t)
        stats[:, :, p] = np.einsum("tij,tij->ij", cov_t, cov_t) / np.maximum(denom, 1e-300)

    def zscore(s: np.ndarray) -> float:
        null = s[1:]
        return float((s[0] - null.mean()) / max(null.std(), 1e-12))

    null = stats[:, :, 1:]
    z = (stats[:, :, 0] - null.mean(axis=2)) / np.maximum(null.std(axis=2), 1e-12)   # zscore of every pair
    moving = np.any(R != 0.0, axis=(0, 1))           # a coordinate that never deviates scores 0 against itself
    z_perfect = float(np.median(np.diagonal(z)[moving])) if moving.any() else float("inf")   # the largest z they give
    threshold = z_merge if z_relative is None else min(z_merge, max(z_floor, z_relative * z_perfect))
    np.fill_diagonal(z, np.inf)
    # clusters by a fixed id (their first coordinate's index); the pairs that may still merge (at most
    # max_block coordinates together: a pair too big stays too big), their sums and z-scores kept up
    # to date: a merge changes only the pairs of the merged cluster (O(n) z-scores per merge)
    clusters = {i: [i] for i in range(n)}
    may = max_block is None or max_block >= 2
    sums = {(a, b): stats[a, b] for a in range(n) for b in range(a + 1, n) if may}   # cluster-pair sums
    pair_z = {(a, b): float(z[a, b]) for a, b in sums}
    merges = []
    while pair_z:
        (a, b), zb = max(pair_z.items(), key=lambda kv: kv[1])
        step = threshold   # the best of m = len(pair_z) chance z-scores passes family_rate / m's tail
        if family_rate is not None:
            step = min(threshold, max(z_floor, NormalDist().inv_cdf(1.0 - family_rate / len(pair_z))))
        if zb < step:
            break
        # merge b into a; cluster-pair sums add up
        del sums[a, b], pair_z[a, b]
        clusters[a] = sorted(clusters[a] + clusters[b])
        del clusters[b]
        for c, members in clusters.items():
            if c == a:
                continue
            key, gone = (min(a, c), max(a, c)), (min(b, c), max(b, c))
            s_b = sums.pop(gone, None)
            pair_z.pop(gone, None)
            if key not in sums:
                continue
            if s_b is None or (max_block is not None and len(clusters[a]) + len(members) > max_block):
                del sums[key], pair_z[key]
                continue
            sums[key] = sums[key] + s_b
            pair_z[key] = zscore(sums[key] / (len(clusters[a]) * len(members)))
        merges.append((zb, tuple(clusters[a])))
    clusters = list(clusters.values())
    clusters.sort(key=min)
    subs = []
    for owns in clusters:
        reads = [j for j in range(n) if j not in owns
                 and zscore(stats[owns, j].sum(axis=0) / len(owns)) >= z_read]
        subs.append(Subsystem(tuple(owns), tuple(reads)))
    layout = Layout(n, tuple(subs), "auto")
    if read_gain is not None and len(subs) > 1:
        layout = explaining_reads(demos, layout, read_gain=read_gain)
    if linear_gain is not None and len(subs) > 1:
        layout = linear_reads(demos, layout, linear_gain=linear_gain)
    return AutoLayout(layout, tuple(merges), z, z_perfect)


def project_onto_chain(layout: Layout, chain: ChainSpec) -> Layout:
    """A layout of the chain's N joints on its n free ones (the state): each subsystem owns its free
    joints (one with none is dropped) and reads the free joints it read. A joint the grasp determines
    is a function of the whole state (the grasp's inverse kinematics), so a subsystem that read one,
    or owned one (its motion was a function of it), reads every free joint it does not own: the
    follower arm's subsystem reads the leader's joints, the coupling the grasp imposes."""
    free = {chain.joints.index(j): k for k, j in enumerate(chain.state)}
    subs = []
    for sub in layout.subsystems:
        owns = tuple(sorted(free[j] for j in sub.owns if j in free))
        if not owns:
            continue
        reads = {free[j] for j in sub.reads if j in free}
        if any(j not in free for j in sub.reads + sub.owns):
            reads |= set(range(len(free))) - set(owns)
        subs.append(Subsystem(owns, tuple(sorted(reads))))
    return Layout(len(free), tuple(subs), layout.name)


def propose_chain_layout(demos: Demos, **kw) -> AutoLayout:
    """``propose_layout`` on a closed chain's demos: on every joint (``demos.joints``), projected onto the
    free ones (``project_onto_chain``); the merges and z-scores are the joints'."""
    joints = from_arrays(list(demos.joints), None, list(demos.t), target=demos.chain.q_target,
                         source=f"{demos.source} (q_joints)", names=demos.chain.joints)
    auto = propose_layout(joints, **kw)
    return AutoLayout(project_onto_chain(auto.layout, demos.chain), auto.merges, auto.z, auto.z_perfect)
