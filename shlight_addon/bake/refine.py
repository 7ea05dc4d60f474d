"""Bake-time tessellation: split a triangle mesh where a baked per-vertex quantity varies, not uniformly.

Per-vertex PRT can only change at vertices, so a floor that is one quad gets no shadow inside it. This
module refines a *copy* of the mesh, level by level, only where linear interpolation between a
triangle's corners misses what the bake says in between:

1. candidate edges: every edge longer than ``min_edge`` (in the points' space: world metres for scene
   bakes; with ``min_edge_fraction``, also those longer than that fraction of their original triangle); edges longer than ``max_edge`` are split whatever their midpoint says, so that a shadow
   falling between a large face's corners is sampled at all;
2. their midpoints are baked (the caller's ``bake(points, normals) -> (n, C)``);
3. an edge is split where the baked midpoint differs from the mean of its two ends by more than
   ``tolerance * open_norm`` (L2 over the C coefficients; ``open_norm`` is the norm of "fully open");
4. marks spread until every triangle has no split edge, three (split in four) or only its longest edge
   (bisected across it, which keeps angles bounded); a split edge is split on both sides (conforming);
   midpoints of edges marked by the spreading are baked too;
5. repeat until no edge is split, ``max_levels`` is reached, or ``max_vertices`` would be passed (then the
   edges with the largest errors win).

The result keeps, for every refined triangle, its original (parent) triangle and the barycentric
coordinates of its three corners in that parent, so the caller can carry any per-corner attribute (UVs,
object-space positions, custom normals, material) onto the copy. Pure numpy; orientation is preserved.
"""
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RefineOptions:
    """Where and how far to refine (lengths in the points' space)."""
    tolerance: float = 0.06        # midpoint error allowed, as a fraction of ``open_norm`` (docs/decisions.md)
    min_edge: float = 0.3          # edges this short are not split (a 1 m edge stops at 0.25 m)
    max_edge: float = 1.0          # edges this long are split whatever their midpoint says (no sample
                                   # point sees a shadow that falls between a large face's corners)
    max_levels: int = 6            # each level at most halves an edge
    max_vertices: int = 2_000_000  # total vertex budget of the refined copy
    # > 0: an edge is also split down to this fraction of the longest edge of its original triangle when that
    # is below ``min_edge`` (contact shadows on a mesh that is already fine: 10 cm floor cells reach 2.5 cm)
    min_edge_fraction: float = 0.0
    any_mesh: bool = False         # refine meshes with no edge over ``max_edge`` too (the caller's choice)
    # refine meshes with no edge over ``max_edge`` at their contacts: the faces with a corner that starts inside or
    # against other geometry (the caller's ``seeds``), and nothing else, down to
    # ``contact_edge_fraction`` (as ``min_edge_fraction``) of their original triangle's longest edge
    contacts: bool = False
    contact_edge_fraction: float = 0.3
    open_norm: float = float(np.sqrt(2.0 * np.pi))   # L2 norm of an open hemisphere's SH visibility


@dataclass
class RefinedMesh:
    """The refined copy: ``points (V', 3)``, unit ``normals (V', 3)``, ``triangles (T', 3)``,
    ``coeffs (V', C)`` (the bake at every vertex), ``parent (T',)`` original triangle of each triangle,
    ``corner_bary (T', 3, 3)`` barycentrics of each corner in its parent, ``baked`` vertices baked in
    all (including midpoints that were tested and not kept), ``levels`` run, ``budget_hit`` whether
    ``max_vertices`` left edges unsplit that the tolerance (or ``max_edge``) would have split."""
    points: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray
    coeffs: np.ndarray
    parent: np.ndarray
    corner_bary: np.ndarray
    baked: int
    levels: int
    budget_hit: bool = False


_KEY = np.int64(1) << 32      # edge key: low vertex * _KEY + high vertex


def _unit(v):
    length = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(length > 0.0, length, 1.0)


def _baked(bake, points, normals):
    out = np.asarray(bake(points, normals), dtype=np.float64)
    if out.ndim != 2 or len(out) != len(points):
        raise ValueError("bake returned %s for %d points" % (out.shape, len(points)))
    return out


def _edges(triangles):
    """Unique undirected edges ``(E, 2)`` (low, high) and each triangle's edge ids ``(T, 3)``
    (edge j joins corners j and j + 1)."""
    a = triangles
    b = np.roll(triangles, -1, axis=1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    keys = lo.astype(np.int64) * (int(triangles.max()) + 1 if triangles.size else 1) + hi
    uniq, inverse = np.unique(keys.ravel(), return_inverse=True)
    first = np.zeros(len(uniq), dtype=np.int64)
    first[inverse] = np.arange(inverse.size)
    pairs = np.stack([lo.ravel()[first], hi.ravel()[first]], axis=1)
    return pairs, inverse.reshape(triangles.shape)


def _close_marks(tri_edges, marked, length, free=None):
    """Spread edge marks until every triangle has 0 marked edges, 3 (red: split in four) or only its
    longest edge (bisected there): a triangle with two marks, or one mark off its longest edge, gets all
    three. Bisecting only across the longest edge keeps the children's angles bounded (Rivara).
    ``free (T,)``: triangles bisected across whichever single edge is marked (outside a seeded region: the
    conforming split ends at its first ring instead of spreading over the mesh)."""
    longest = np.argmax(length[tri_edges], axis=1)
    while True:
        per_tri = marked[tri_edges]
        count = per_tri.sum(axis=1)
        off_longest = (count == 1) & ~per_tri[np.arange(len(per_tri)), longest]
        if free is not None:
            off_longest &= ~free
        grow = (count == 2) | off_longest
        if not grow.any():
            return marked
        marked = marked.copy()
        marked[tri_edges[grow].ravel()] = True


def _split(triangles, parent, bary, tri_edges, marked, mid_vertex):
    """Children of every triangle for the marked edges (0, 1 or 3 per triangle); orientation kept."""
    per_tri = marked[tri_edges]
    count = per_tri.sum(axis=1)
    keep = count == 0
    out_t, out_p, out_b = [triangles[keep]], [parent[keep]], [bary[keep]]

    red = np.flatnonzero(count == 3)
    if red.size:
        v = triangles[red]
        m = mid_vertex[tri_edges[red]]                       # m0 on (v0, v1), m1 on (v1, v2), m2 on (v2, v0)
        bv = bary[red]
        bm = 0.5 * (bv + np.roll(bv, -1, axis=1))             # corner barycentrics of m0, m1, m2
        kids = [((v[:, 0], m[:, 0], m[:, 2]), (bv[:, 0], bm[:, 0], bm[:, 2])),
                ((m[:, 0], v[:, 1], m[:, 1]), (bm[:, 0], bv[:, 1], bm[:, 1])),
                ((m[:, 2], m[:, 1], v[:, 2]), (bm[:, 2], bm[:, 1], bv[:, 2])),
                ((m[:, 0], m[:, 1], m[:, 2]), (bm[:, 0], bm[:, 1], bm[:, 2]))]
        for idx, bs in kids:
            out_t.append(np.stack(idx, axis=1))
            out_b.append(np.stack(bs, axis=1))
            out_p.append(parent[red])

    one = np.flatnonzero(count == 1)
    if one.size:
        j = np.argmax(per_tri[one], axis=1)                   # the marked edge joins corners j, j + 1
        order = (j[:, None] + np.arange(3)[None, :]) % 3      # rotate so it is edge 0
        v = np.take_along_axis(triangles[one], order, axis=1)
        bv = np.take_along_axis(bary[one], order[:, :, None], axis=1)
        m = mid_vertex[tri_edges[one, j]]
        bm = 0.5 * (bv[:, 0] + bv[:, 1])
        out_t.append(np.stack([v[:, 0], m, v[:, 2]], axis=1))
        out_b.append(np.stack([bv[:, 0], bm, bv[:, 2]], axis=1))
        out_t.append(np.stack([m, v[:, 1], v[:, 2]], axis=1))
        out_b.append(np.stack([bm, bv[:, 1], bv[:, 2]], axis=1))
        out_p += [parent[one], parent[one]]
    return np.concatenate(out_t), np.concatenate(out_p), np.concatenate(out_b)


def _tri_scale(p, tris):
    """Longest edge of each triangle ``(T,)``."""
    e = p[np.roll(tris, -1, axis=1)] - p[tris]
    return np.linalg.norm(e, axis=2).max(axis=1)


def _min_length(scale, parent, tri_edges, n_edges, options):
    """The length under which an edge is not split: ``min_edge``, or with ``min_edge_fraction`` the smaller of
    it and that fraction of the longest original-triangle edge (``scale[parent]``) among the edge's triangles."""
    if options.min_edge_fraction <= 0.0:
        return options.min_edge
    local = np.zeros(n_edges)
    np.maximum.at(local, tri_edges.ravel(), np.repeat(scale[parent], 3))
    return np.minimum(options.min_edge, options.min_edge_fraction * local)


def _seeded(tri_edges, parent, seed_tris, n_edges):
    """``(E,)`` whether each edge belongs to a triangle whose original (``parent``) triangle is in ``seed_tris``
    (bool over the original triangles); None: every edge."""
    if seed_tris is None:
        return None
    out = np.zeros(n_edges, dtype=bool)
    out[tri_edges[seed_tris[parent]].ravel()] = True
    return out


def _seed_triangles(triangles, seeds):
    """``(T,)`` the original triangles with a corner in ``seeds (V,)`` bool (None: None)."""
    if seeds is None:
        return None
    return np.asarray(seeds, dtype=bool)[triangles].any(axis=1)


def first_points(points, normals, triangles, options=RefineOptions(), seeds=None):
    """``(points (n, 3), normals (n, 3))`` that :func:`refine_steps` asks to bake first (the midpoints of every
    edge longer than ``min_edge``; with ``seeds``, of those of a triangle with a seed corner), known before the
    vertices' own bake: a caller may bake them alongside it. Empty when the refinement would ask for nothing."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = _unit(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    tris = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if options.max_levels < 1 or not len(tris) or options.max_vertices - len(p) <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    pairs, tri_edges = _edges(tris)
    length = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=1)
    floor = _min_length(_tri_scale(p, tris), np.arange(len(tris)), tri_edges, len(pairs), options)
    near = _seeded(tri_edges, np.arange(len(tris)), _seed_triangles(tris, seeds), len(pairs))
    cand = np.flatnonzero((length > floor) & (True if near is None else near))
    a, b = pairs[cand, 0], pairs[cand, 1]
    return 0.5 * (p[a] + p[b]), _unit(n[a] + n[b])


def refine_steps(points, normals, triangles, coeffs, options=RefineOptions(), with_ends=False, seeds=None):
    """The refinement as a coroutine, for callers that bake in steps (progress, cancel).

    Yields ``(level, points (n, 3), normals (n, 3))``: the new points to bake; the caller sends back their
    ``(n, C)`` coefficients (``gen.send(c)``). Returns the :class:`RefinedMesh` (``StopIteration.value``).
    ``coeffs (V, C)``: the bake at the original vertices. Closing the generator stops refining.
    ``with_ends``: yields ``(level, points, normals, end_mean (n, C))`` instead, the mean of the coefficients
    at each new point's edge ends (what a caller fills a point's unusable values from, e.g. buried sides).
    ``seeds (V,)`` bool: only the triangles with a seed corner are refined (their edges and, at later levels, the
    edges of their children are tested; a refinement bounded to the faces at contacts; None: every edge).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = _unit(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    tris = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    c = np.asarray(coeffs, dtype=np.float64)
    if c.ndim != 2 or len(c) != len(p):
        raise ValueError("coefficients %s do not match %d vertices" % (c.shape, len(p)))
    baked = 0
    parent = np.arange(len(tris), dtype=np.int64)
    bary = np.broadcast_to(np.eye(3), (len(tris), 3, 3)).copy()
    limit = options.tolerance * options.open_norm
    scale = _tri_scale(p, tris)
    seed_tris = _seed_triangles(tris, seeds)
    level = 0
    budget_hit = False
    memo_keys = np.zeros(0, dtype=np.int64)          # edges (low * _KEY + high) whose midpoint was baked
    memo_c = np.zeros((0, c.shape[1]))

    def bake(pts, nrm, ends):
        request = (level, pts, nrm, 0.5 * (c[ends[:, 0]] + c[ends[:, 1]])) if with_ends else (level, pts, nrm)
        out = np.asarray((yield request), dtype=np.float64)
        if out.ndim != 2 or out.shape != (len(pts), c.shape[1]):
            raise ValueError("bake returned %s for %d points of %d coefficients"
                             % (out.shape, len(pts), c.shape[1]))
        return out

    while level < options.max_levels and len(tris):
        pairs, tri_edges = _edges(tris)
        length = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=1)
        near = _seeded(tri_edges, parent, seed_tris, len(pairs))
        cand = np.flatnonzero((length > _min_length(scale, parent, tri_edges, len(pairs), options))
                              & (True if near is None else near))
        room = options.max_vertices - len(p)
        if not cand.size:
            break
        if room <= 0:
            budget_hit = True
            break
        mid_p = 0.5 * (p[pairs[cand, 0]] + p[pairs[cand, 1]])
        mid_n = _unit(n[pairs[cand, 0]] + n[pairs[cand, 1]])
        # an edge tested at an earlier level and kept has the same ends (vertices are only appended): its
        # midpoint's bake is reused, not traced again
        keys = pairs[cand, 0] * _KEY + pairs[cand, 1]
        mid_c = np.empty((len(cand), c.shape[1]))
        pos = np.searchsorted(memo_keys, keys)
        hit = np.zeros(len(cand), dtype=bool)
        if len(memo_keys):
            hit = memo_keys[np.minimum(pos, len(memo_keys) - 1)] == keys
        mid_c[hit] = memo_c[pos[hit]]
        todo = np.flatnonzero(~hit)
        if todo.size:
            mid_c[todo] = yield from bake(mid_p[todo], mid_n[todo], pairs[cand[todo]])
            baked += int(todo.size)
            memo_keys = np.concatenate([memo_keys, keys[todo]])
            memo_c = np.concatenate([memo_c, mid_c[todo]])
            order = np.argsort(memo_keys, kind="stable")
            memo_keys, memo_c = memo_keys[order], memo_c[order]
        err = np.linalg.norm(mid_c - 0.5 * (c[pairs[cand, 0]] + c[pairs[cand, 1]]), axis=1)
        err = np.where(length[cand] > options.max_edge, np.inf, err)   # forced splits rank first
        ranked = np.argsort(-err, kind="stable")
        wanted = int((err > limit).sum())
        take = min(wanted, room)
        while take:                                           # budget: the largest errors first
            marked = np.zeros(len(pairs), dtype=bool)
            marked[cand[ranked[:take]]] = True
            marked = _close_marks(tri_edges, marked, length, None if seed_tris is None else ~seed_tris[parent])
            if marked.sum() <= room:
                break
            take //= 2
        budget_hit |= take < wanted
        if not take:
            break
        # every marked edge gets a midpoint vertex; candidates reuse their bake, the others are baked now
        known = np.full(len(pairs), -1, dtype=np.int64)
        known[cand] = np.arange(len(cand))
        new_edges = np.flatnonzero(marked)
        np_ = 0.5 * (p[pairs[new_edges, 0]] + p[pairs[new_edges, 1]])
        nn = _unit(n[pairs[new_edges, 0]] + n[pairs[new_edges, 1]])
        nc = np.empty((len(new_edges), c.shape[1]))
        have = known[new_edges] >= 0
        nc[have] = mid_c[known[new_edges][have]]
        if (~have).any():
            nc[~have] = yield from bake(np_[~have], nn[~have], pairs[new_edges[~have]])
            baked += int((~have).sum())
        mid_vertex = np.full(len(pairs), -1, dtype=np.int64)
        mid_vertex[new_edges] = len(p) + np.arange(len(new_edges))
        p, n, c = np.concatenate([p, np_]), np.concatenate([n, nn]), np.concatenate([c, nc])
        tris, parent, bary = _split(tris, parent, bary, tri_edges, marked, mid_vertex)
        level += 1
    return RefinedMesh(points=p, normals=n, triangles=tris, coeffs=c.astype(np.float32), parent=parent,
                       corner_bary=bary, baked=baked, levels=level, budget_hit=budget_hit)


def refine(points, normals, triangles, bake, options=RefineOptions(), coeffs=None):
    """Refine ``triangles`` over ``points``/``normals (V, 3)`` where ``bake`` varies; see the module doc.

    ``bake(points (n, 3), normals (n, 3)) -> (n, C)`` is called for the original vertices (unless
    ``coeffs (V, C)`` is given) and then for each level's new points. Returns a :class:`RefinedMesh`
    whose ``baked`` counts every baked point.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    first = 0
    if coeffs is None:
        coeffs = _baked(bake, p, np.asarray(normals, dtype=np.float64).reshape(-1, 3))
        first = len(p)
    gen = refine_steps(p, normals, triangles, coeffs, options)
    try:
        request = next(gen)
        while True:
            _level, pts, nrm = request
            request = gen.send(bake(pts, nrm))
    except StopIteration as stop:
        result = stop.value
    result.baked += first
    return result
