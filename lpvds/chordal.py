"""Chordal decomposition of the coordinator's LMIs along the interconnection graph.

The composition matrix Σ_i μ_i T_iᵀ D_i T_i (and the budgets' Σ_i T_iᵀ S_i T_i) has entry (j, k)
structurally zero unless some subsystem sees both j and k (owns or reads them): its sparsity is
the *coordinate graph* of the layout, in which the coordinates each subsystem sees form a clique.
Take a chordal extension of that graph (a minimum-degree elimination ordering and its fill-in) and
its maximal cliques C_1, …, C_m. By Agler's theorem (Agler, Helton, McCullough, Rodman 1988; the
dual of Grone's completion theorem), a symmetric matrix X with that chordal sparsity satisfies
X ⪯ 0 if and only if

    X = Σ_c E_cᵀ X_c E_c,   X_c ⪯ 0   (|C_c| × |C_c|, E_c selects the coordinates of C_c),

so one n × n LMI becomes m clique-sized LMIs. :func:`nsd_constraints` poses them without equality
constraints: each subsystem's block goes whole to one clique that holds it, and the cliques trade
free symmetric matrices on the separators of a clique tree. Both forms have the same feasible set;
the answers are still checked on the assembled n × n matrix, by numpy eigenvalues
(:mod:`lpvds.certificate`) and in exact arithmetic (:mod:`lpvds.exact`).

Pure numpy/scipy (and cvxpy for :func:`nsd_constraints`); no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from lpvds.layout import Layout


def coordinate_graph(layout: Layout) -> np.ndarray:
    """Adjacency (n, n) bool: j ~ k when some subsystem sees both (its owns and reads); the
    sparsity of Σ_i T_iᵀ D_i T_i. The diagonal is False."""
    adj = np.zeros((layout.n, layout.n), dtype=bool)
    for s in layout.subsystems:
        c = np.asarray(s.coords)
        adj[np.ix_(c, c)] = True
    np.fill_diagonal(adj, False)
    return adj


def subsystem_graph(layout: Layout) -> np.ndarray:
    """Who reads whom, (N, N) bool: entry (i, j) when subsystem i reads a coordinate j owns."""
    owner = np.empty(layout.n, dtype=int)
    for j, s in enumerate(layout.subsystems):
        owner[list(s.owns)] = j
    g = np.zeros((len(layout.subsystems),) * 2, dtype=bool)
    for i, s in enumerate(layout.subsystems):
        g[i, owner[list(s.reads)]] = True
    return g


def minimum_degree_order(adj: np.ndarray) -> tuple[list[int], np.ndarray]:
    """An elimination ordering (n indices) by minimum degree (ties: smallest index) of the graph adj
    (n, n) bool, and the filled graph (n, n) bool (adjacency of the chordal extension: the input plus
    the fill-in edges of that elimination)."""
    n = len(adj)
    nbrs = [set(np.flatnonzero(adj[v]).tolist()) for v in range(n)]
    filled = adj.copy()
    left, order = set(range(n)), []
    while left:
        v = min(left, key=lambda u: (len(nbrs[u]), u))
        nb = list(nbrs[v])
        for a in nb:          # the neighbours of v become a clique (fill-in)
            nbrs[a].discard(v)
            nbrs[a].update(b for b in nb if b != a)
        if nb:
            filled[np.ix_(nb, nb)] = True
        order.append(v)
        left.remove(v)
        nbrs[v] = set()
    np.fill_diagonal(filled, False)
    return order, filled


def maximal_cliques(filled: np.ndarray, order: list[int]) -> list[tuple[int, ...]]:
    """Maximal cliques of a chordal graph filled (n, n) bool from a perfect elimination ordering of it: each vertex
    with its neighbours eliminated after it, kept when no other such set contains it."""
    pos = np.empty(len(order), dtype=int)
    pos[order] = np.arange(len(order))
    cands = [frozenset([v, *(u for u in np.flatnonzero(filled[v]) if pos[u] > pos[v])]) for v in order]
    cands.sort(key=len, reverse=True)
    kept: list[frozenset] = []
    for c in cands:
        if not any(c <= k for k in kept):
            kept.append(c)
    return sorted((tuple(sorted(c)) for c in kept), key=lambda c: (c[0], len(c)))


def is_chordal(adj: np.ndarray) -> bool:
    """Whether the graph adj (n, n) bool is chordal, checked independently of the elimination above: the reverse of
    a maximum-cardinality-search order is a perfect elimination ordering iff the graph is chordal
    (Tarjan and Yannakakis 1984)."""
    n = len(adj)
    weight, seen, mcs = np.zeros(n, dtype=int), np.zeros(n, dtype=bool), []
    for _ in range(n):
        v = int(np.flatnonzero(~seen)[np.argmax(weight[~seen])])
        mcs.append(v)
        seen[v] = True
        weight[adj[v] & ~seen] += 1
    peo = mcs[::-1]
    pos = np.empty(n, dtype=int)
    pos[peo] = np.arange(n)
    for v in peo:
        later = [u for u in np.flatnonzero(adj[v]) if pos[u] > pos[v]]
        if later:
            first = min(later, key=lambda u: pos[u])
            if any(not adj[first, u] for u in later if u != first):
                return False
    return True


@dataclass(frozen=True)
class Decomposition:
    """The chordal extension of a layout's coordinate graph.

    n: coordinates; cliques: the maximal cliques (sorted coordinate tuples) of the extension;
    order: the elimination ordering used; fill: edges added to make the graph chordal."""

    n: int
    cliques: tuple[tuple[int, ...], ...]
    order: tuple[int, ...]
    fill: int

    @property
    def largest(self) -> int:
        """The size of the largest clique (coordinates)."""
        return max(len(c) for c in self.cliques)

    @property
    def dense(self) -> bool:
        """One clique covering every coordinate: nothing to decompose."""
        return len(self.cliques) == 1 and len(self.cliques[0]) == self.n

    def summary(self) -> str:
        """One line: the number of cliques, their sizes and the fill-in."""
        sizes = sorted((len(c) for c in self.cliques), reverse=True)
        return (f"{len(self.cliques)} cliques (largest {self.largest} of n = {self.n}; sizes "
                f"{', '.join(map(str, sizes[:8]))}{', …' if len(sizes) > 8 else ''}), {self.fill} fill-in edges")


def decompose(layout: Layout) -> Decomposition:
    """The chordal decomposition of ``layout``'s coordinate graph (minimum-degree elimination)."""
    adj = coordinate_graph(layout)
    order, filled = minimum_degree_order(adj)
    fill = int((np.triu(filled) & ~np.triu(adj)).sum())
    return Decomposition(layout.n, tuple(maximal_cliques(filled, order)), tuple(order), fill)


def clique_tree(cliques) -> list[tuple[int, int]]:
    """Edges (child, parent) of a clique tree (a forest where cliques do not meet): a maximum-weight
    spanning tree of the clique intersection graph, weights |C_a ∩ C_b| (Prim, rooted at clique 0;
    for the maximal cliques of a chordal graph it has the running-intersection property)."""
    sets = [set(c) for c in cliques]
    m = len(sets)
    edges = []
    best = {b: (len(sets[0] & sets[b]), 0) for b in range(1, m)}    # clique ↦ (weight, tree neighbour)
    while best:
        b = max(best, key=lambda v: (best[v][0], -v))
        edges.append((b, best.pop(b)[1]))
        for v in best:
            w = len(sets[b] & sets[v])
            if w > best[v][0]:
                best[v] = (w, b)
    return edges


def _placement(rows: np.ndarray, m: int) -> sp.csr_matrix:
    """(m², r²) map vec(M) ↦ vec(Q M Qᵀ) (column-major), Q the m × r selection with Q[rows[a], a] = 1."""
    r = len(rows)
    target = (rows[:, None] + m * rows[None, :]).ravel(order="F")
    return sp.csr_matrix((np.ones(r * r), (target, np.arange(r * r))), shape=(m * m, r * r))


def nsd_constraints(dec: Decomposition, terms, diagonal=0.0) -> tuple[list, list]:
    """cvxpy constraints that hold iff  Σ_i a_i T_iᵀ M_i T_i + diagonal · I ⪯ 0  (n × n), posed as one LMI
    per clique. ``terms``: (coords_i, M_i) or (coords_i, M_i, a_i); M_i of shape (m_i, m_i), symmetric,
    a cvxpy expression or an array; a_i (optional) a scalar cvxpy expression scaling an array M_i
    (the μ-LMI's μ_i); coords_i the coordinates T_i selects, all within one clique; ``diagonal``
    a number or a scalar cvxpy expression.

    Each term goes whole to a clique containing its coordinates, each diagonal entry to one clique
    containing it, and along every edge of a clique tree a free symmetric matrix Y on the separator
    is added to the child's LMI and subtracted from the parent's. The clique matrices X_c sum to the
    n × n matrix; conversely any split of it into clique-supported NSD matrices (Agler) is of this
    form (on a clique tree, what one clique holds beyond its share sits on its separator and can be
    moved to the neighbour), so the two feasible sets coincide. Returns (constraints, [X_c])."""
    import cvxpy as cp
    cliques = [np.asarray(c) for c in dec.cliques]
    where = [dict(zip(c.tolist(), range(len(c)))) for c in cliques]
    const = [np.zeros(len(c) ** 2) for c in cliques]         # vec of the constant part, per clique
    exprs: list[list] = [[] for _ in cliques]                 # vec expressions, per clique
    scaled: list[tuple[list, list]] = [([], []) for _ in cliques]   # (vec(Q M Qᵀ) columns, their scalars)

    def add(k: int, coords, M, coef=None, sign: float = 1.0) -> None:
        m = len(cliques[k])
        place = _placement(np.array([where[k][j] for j in coords]), m)
        if isinstance(M, cp.Expression):
            exprs[k].append(sign * (place @ cp.vec(M, order="F")))
            return
        col = sign * (place @ np.asarray(M, float).ravel(order="F"))
        if coef is None:
            const[k] += col
        else:
            scaled[k][0].append(col)
            scaled[k][1].append(coef)

    for term in terms:
        coords, M, coef = (*term, None) if len(term) == 2 else term
        coords = [int(j) for j in coords]
        k = next((k for k, w in enumerate(where) if all(j in w for j in coords)), None)
        if k is None:
            raise ValueError(f"coordinates {coords} lie in no clique: the decomposition is not for this layout")
        add(k, coords, M, coef)
    home = np.full(dec.n, -1)
    for k in range(len(cliques) - 1, -1, -1):
        home[cliques[k]] = k
    for k in range(len(cliques)):
        mine = np.flatnonzero(home == k).tolist()
        if mine:
            eye = np.eye(len(mine))
            if isinstance(diagonal, cp.Expression):
                add(k, mine, eye, diagonal)
            else:
                add(k, mine, float(diagonal) * eye)
    # the separators' symmetric matrices Y, all in one vector y (upper triangles, column-major)
    seps = [(child, parent, sorted(set(where[child]) & set(where[parent]))) for child, parent in clique_tree(dec.cliques)]
    seps = [(c, p, sep) for c, p, sep in seps if sep]
    y = cp.Variable(sum(len(sep) * (len(sep) + 1) // 2 for _, _, sep in seps)) if seps else None
    coupling: list[list] = [[] for _ in cliques]             # (m², len(y)) blocks, per clique
    offset = 0
    for child, parent, sep in seps:
        r = len(sep)
        a_, b_ = np.triu_indices(r)
        idx = offset + np.arange(len(a_))
        off = a_ < b_                                            # Y[a, b] = Y[b, a] = y[idx]
        sym = sp.csr_matrix((np.ones(len(a_) + off.sum()), (np.r_[a_ + r * b_, b_[off] + r * a_[off]],
                                                            np.r_[idx, idx[off]])), shape=(r * r, y.size))
        offset += len(a_)
        for k, sign in ((child, 1.0), (parent, -1.0)):
            coupling[k].append(sign * (_placement(np.array([where[k][j] for j in sep]), len(cliques[k])) @ sym))
    parts, cons = [], []
    for k, c in enumerate(cliques):                  # X_c ⪯ 0 (cvxpy constrains its symmetric part)
        items = list(exprs[k])
        cols, coefs = scaled[k]
        if cols:
            scalars = cp.hstack(coefs) if len(coefs) > 1 else cp.reshape(coefs[0], (1,), order="F")
            items.append(np.column_stack(cols) @ scalars)
        if coupling[k]:
            items.append(sum(coupling[k][1:], coupling[k][0]).tocsr() @ y)
        vec = sum(items[1:], items[0]) + const[k] if items else cp.Constant(const[k])
        X = cp.reshape(vec, (len(c), len(c)), order="F")
        parts.append(X)
        cons.append(X << 0)
    return cons, parts
