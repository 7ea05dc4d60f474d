"""Two-sided PRT visibility: the hemispheres on both sides of a surface, and buried sides filled from neighbours.

A baked vertex holds two visibility sets (``docs/decisions.md``, "Two-sided visibility"):

* ``front (V, K)``: the hemisphere around the vertex's bake *axis* ``a`` (rays from ``p + a eps``, the
  directions with ``d . a > 0``; the others count as blocked), exactly the one-sided bake of
  :mod:`.visibility_bake` with normal ``a``;
* ``back (V, K)``: the same around ``-a`` (rays from ``p - a eps``).

The axis does not depend on the face winding (:func:`vertex_axes`): it is the angle-weighted mean of the
incident face normals after turning each one to agree with their principal axis, then signed to agree with
the given (Blender) vertex normal, so that on a consistently wound mesh ``front`` is the usual one-sided bake.
A renderer picks, per pixel, the set of the side the pixel is seen from.

Buried sides (:func:`side_validity`, :func:`fill_invalid_sides`): a side whose rays start inside geometry
(more than ``BACKFACE_THRESHOLD`` of a few validity rays first hit a back face of a closed patch, as the
probe volumes test their probes; the casters are first wound consistently, closed patches outward, by
:func:`oriented_triangles`, so the user's winding does not matter) would count that geometry as occlusion. Such
a side is invalid. By default (``buried="FIT"``) it takes the value whose linear interpolation along its
edges to valid neighbours best matches the visibility baked at points on those edges' visible parts
(:func:`edge_samples`, :func:`fit_buried`): what the renderer shows there. Contact sides are refitted the same
way: valid sides of which more than ``CONTACT_SHARE`` of the validity rays hit geometry nearer than
``CONTACT_FRACTION`` of the vertex's mean edge length (a point right behind a trim plate, or just under a
floor: its own view is not what its triangles see). Sides with no such edge take the mean of the same side of
their valid mesh neighbours, ring by ring (the side matched by the sign of the axes' dot product); a side with
no valid vertex connected to it keeps its baked value (the inside of a closed solid: never seen).
"""
from math import pi

import numpy as np

from ..errors import InvalidGeometryError
from ..sh.sampling import hemisphere_local
from .ray_engine import thread_pool
from .validity_rays import side_fractions
from .visibility_bake import POOL_SIZE, VisibilityBake, run_steps

#: a side is buried when more than this fraction of its validity rays first hit a back face
BACKFACE_THRESHOLD = 0.5
#: what a buried side gets: FIT = the value whose linear interpolation along its edges to valid neighbours
#: best matches the visibility baked on those edges' visible parts (least squares, :func:`fit_buried`),
#: MOVE = re-baked at the nearest visible surface point along those edges (both: those with no such edge get
#: the fill), FILL = its valid neighbours' mean, ring by ring
BURIED_MODES = ("FIT", "MOVE", "FILL")
#: FIT: sample points per edge's visible part, and the weight that pulls a vertex towards its MOVE value
FIT_SAMPLES = 3
FIT_PRIOR = 0.02
#: FIT also refits *contact* sides: valid sides of which more than CONTACT_SHARE of the validity rays first hit
#: geometry nearer than CONTACT_FRACTION of the vertex's mean edge length (a wall vertex right behind a trim
#: plate's edge, a floor vertex at a box's foot): their point value holds a shadow finer than their triangles
CONTACT_SHARE = 0.25
CONTACT_FRACTION = 0.05
#: validity rays per side and vertex (first-hit queries; the visibility itself uses ``rays``)
VALIDITY_RAYS = 32
_VALIDITY_CHUNK = 4096  # vertices per validity batch
#: sides whose baked visible fraction is at least this are not tested for burial (a buried side is more than
#: half blocked; 0.65 leaves a margin for the noise of both estimates)
SCREEN_VISIBLE = 0.65


def _face_normals(points, triangles):
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    e1 = p[t[:, 1]] - p[t[:, 0]]
    e2 = p[t[:, 2]] - p[t[:, 0]]
    cross = np.cross(e1, e2)
    length = np.linalg.norm(cross, axis=1)
    unit = cross / np.where(length > 0, length, np.inf)[:, None]
    return unit, length * 0.5, t


def _corner_angles(points, t):
    """``(T, 3)`` interior angle of each triangle corner."""
    p = np.asarray(points, dtype=np.float64)
    out = np.empty((len(t), 3))
    for c in range(3):
        a = p[t[:, (c + 1) % 3]] - p[t[:, c]]
        b = p[t[:, (c + 2) % 3]] - p[t[:, c]]
        na = np.linalg.norm(a, axis=1)
        nb = np.linalg.norm(b, axis=1)
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(na * nb, 1e-300)
        out[:, c] = np.arccos(np.clip(cos, -1.0, 1.0))
    return out


def consistent_orientation(points, triangles, max_rounds=100000, with_closed=False):
    """``(T,) bool`` faces to flip so that every connected, manifold-joined patch of the triangle list is
    consistently wound, whatever the winding it came with (``with_closed``: also ``(T,) bool``, the face
    belongs to a closed patch).

    Faces are joined across edges shared by exactly two faces (the two must traverse the edge in opposite
    directions to agree); each patch takes the orientation of its lowest face (label propagation with pointer
    jumping, parity along the way), then the sign that makes a closed patch's signed volume positive
    (outward normals), or, for an open patch, the sign most of its area already had.
    """
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    nt = len(t)
    if nt == 0:
        return (np.zeros(0, bool), np.zeros(0, bool)) if with_closed else np.zeros(0, bool)
    a, b = t.ravel(), t[:, [1, 2, 0]].ravel()
    face = np.repeat(np.arange(nt), 3)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    key = lo * (int(max(a.max(), b.max())) + 1) + hi
    order = np.argsort(key, kind="stable")
    ks = key[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[starts, len(ks)])
    pair = starts[counts == 2]
    e1, e2 = order[pair], order[pair + 1]
    f1, f2 = face[e1], face[e2]
    rel = (a[e1] < b[e1]) == (a[e2] < b[e2])            # same direction: the two disagree (flip one)
    src = np.concatenate([f1, f2])
    dst = np.concatenate([f2, f1])
    rel2 = np.concatenate([rel, rel])
    label = np.arange(nt, dtype=np.int32 if nt < 2 ** 31 else np.int64)
    par = np.zeros(nt, bool)
    src, dst = src.astype(label.dtype), dst.astype(label.dtype)
    if len(dst):
        by_dst = np.argsort(dst, kind="stable")       # edges grouped by target face: minimum.reduceat per group
        src, dst, rel2 = src[by_dst], dst[by_dst], rel2[by_dst]
        seg = np.flatnonzero(np.r_[True, dst[1:] != dst[:-1]])
        targets = dst[seg]
    for _ in range(int(max_rounds) if len(dst) else 0):
        cand = label[src]
        low = np.minimum.reduceat(cand, seg)
        better_t = low < label[targets]
        if not better_t.any():
            break
        new = label.copy()
        new[targets[better_t]] = low[better_t]
        par_new = par.copy()
        m = (cand == new[dst]) & (new[dst] < label[dst])            # an edge that gave its target the minimum
        par_new[dst[m]] = par[src[m]] ^ rel2[m]
        # pointer jumping until every face points at a face that points at itself (parity composed on the way)
        while True:
            up = new[new]
            if np.array_equal(up, new):
                break
            par_new = par_new ^ par_new[new]
            new = up
        label, par = new, par_new
    # sign of each patch: closed (every edge of it shared by two of its faces) -> outward; open -> majority
    p = np.asarray(points, dtype=np.float64)
    fn = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
    sign = np.where(par, -1.0, 1.0)
    vol = np.einsum("ij,ij->i", p[t[:, 0]], fn) * sign            # 6 x signed volume share, as oriented
    area = np.linalg.norm(fn, axis=1) * sign
    open_face = np.zeros(nt, bool)
    open_face[face[order[starts[counts != 2]]]] = True
    open_patch = np.bincount(label, weights=open_face, minlength=nt) > 0
    vsum = np.bincount(label, weights=vol, minlength=nt)
    asum = np.bincount(label, weights=area, minlength=nt)
    flip_patch = np.where(open_patch, asum < 0.0, vsum < 0.0)
    flip = par ^ flip_patch[label]
    return (flip, ~open_patch[label]) if with_closed else flip


def oriented_triangles(points, triangles):
    """``(triangles (T, 3), closed (T,) bool)``: the list with the faces :func:`consistent_orientation` flips
    reversed (closed patches outward), and which faces belong to closed patches (solids: only their back
    faces mean "inside geometry"; an open patch has no inside, whatever its winding)."""
    t = np.array(triangles, dtype=np.int64).reshape(-1, 3)
    flip, closed = consistent_orientation(points, t, with_closed=True)
    t[flip] = t[flip][:, ::-1]
    return t, closed


def vertex_axes(points, triangles, normals=None, with_inside=False, orientation=None):
    """``(V, 3)`` unit bake axis of each vertex, independent of the face winding (up to its sign).

    The angle-weighted sum of the incident face normals after :func:`consistent_orientation` (Blender's
    vertex normal on a consistently wound mesh), signed to agree with ``normals`` (the stored vertex
    normals) where given. Vertices without faces keep ``normals`` (or zero). ``with_inside``: also
    ``inside (2, V) bool``: the side (front = along the axis, back) that looks into the closed patch every
    incident face of the vertex belongs to (the inside of a solid; such a side is buried by definition).
    ``orientation``: ``(flip, closed)`` of these triangles from :func:`consistent_orientation` when the caller
    has it (a scene bake orients the whole caster soup once; patches never span two objects).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    nv = len(p)
    fn, _area, t = _face_normals(p, triangles)
    flip, closed = consistent_orientation(p, t, with_closed=True) if orientation is None else orientation
    oriented = np.where(np.asarray(flip, bool)[:, None], -fn, fn)
    closed = np.asarray(closed, bool)
    angles = _corner_angles(p, t)                                              # (T, 3)
    corner_w = (oriented[:, None, :] * angles[:, :, None]).reshape(-1, 3)       # (3T, 3) per corner
    acc = np.stack([np.bincount(t.ravel(), weights=corner_w[:, j], minlength=nv) for j in range(3)], axis=1)
    length = np.linalg.norm(acc, axis=1)
    axes = acc / np.where(length > 1e-12, length, np.inf)[:, None]
    outward = axes.copy()                                   # closed patches are wound outward
    if normals is not None:
        ref = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        axes[np.einsum("ij,ij->i", axes, ref) < 0.0] *= -1.0
        none = length <= 1e-12
        axes[none] = ref[none]
    if not with_inside:
        return axes
    open_corners = np.bincount(t.ravel(), weights=np.repeat(~closed, 3), minlength=nv)
    used = np.bincount(t.ravel(), minlength=nv) > 0
    on_closed = (open_corners == 0) & used & (length > 1e-12)
    along = np.einsum("ij,ij->i", axes, outward) > 0.0
    inside = np.stack([on_closed & ~along, on_closed & along])   # the side opposite the outward normal
    return axes, inside


def mesh_edges(triangles, n_vertices):
    """``(E, 2)`` unique undirected edges of a triangle list (the neighbours used by the fill)."""
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    e.sort(axis=1)
    key = np.unique(e[:, 0] * int(n_vertices) + e[:, 1])
    return np.stack([key // int(n_vertices), key % int(n_vertices)], axis=1)


def side_validity(ray_scene, points, axes, rays=VALIDITY_RAYS, threshold=BACKFACE_THRESHOLD, closed=None,
                  candidates=None, contact_distance=None):
    """``(front_ok (V,) bool, back_ok (V,) bool, front_back_fraction, back_back_fraction)``; with
    ``contact_distance (V,)`` also ``contact (2, V)``: the fraction of each side's rays whose first hit is
    nearer than that distance (0 for sides not traced).

    ``rays`` Fibonacci directions over each hemisphere (turned per vertex by a golden-angle twist so that
    neighbours do not share them) from ``p +- a eps``; a side is invalid when more than ``threshold`` of
    them first hit a back face. ``closed (F,) bool`` over the ray scene's input faces: only back faces of
    closed patches count (:func:`oriented_triangles`); None: every back face counts. ``candidates (2, V)
    bool``: only these sides are traced (the others are valid, fraction 0); None: all.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    a = np.asarray(axes, dtype=np.float64).reshape(-1, 3)
    nv = len(p)
    local = hemisphere_local(rays)
    frac = np.zeros((2, nv))
    near = np.zeros((2, nv))
    reach = None if contact_distance is None else np.asarray(contact_distance, dtype=np.float64).reshape(nv)
    cand = np.ones((2, nv), bool) if candidates is None else np.asarray(candidates, bool).reshape(2, nv)
    closed_faces = None if closed is None else np.asarray(closed, bool)[ray_scene.face_index]   # Embree's faces

    def work(k, idx):
        back, close = side_fractions(ray_scene, p, a, idx, 1.0 if k == 0 else -1.0, local, closed_faces, reach)
        return k, idx, back, close

    jobs = []
    for k in (0, 1):
        todo = np.flatnonzero(cand[k])
        jobs += [thread_pool().submit(work, k, todo[i:i + _VALIDITY_CHUNK]) for i in range(0, len(todo), _VALIDITY_CHUNK)]
    for f in jobs:
        k, idx, out, close = f.result()
        frac[k, idx] = out
        if close is not None:
            near[k, idx] = close
    ok_axis = np.linalg.norm(a, axis=1) > 0.5
    out = (frac[0] <= threshold) & ok_axis, (frac[1] <= threshold) & ok_axis, frac[0], frac[1]
    return out if reach is None else out + (near,)


def contact_distances(points, edges, fraction):
    """``(V,)`` ``fraction`` of the mean length of each vertex's edges (0 for vertices without edges)."""
    p = np.asarray(points, dtype=np.float64)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    length = np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1)
    total = np.bincount(e.ravel(), weights=np.repeat(length, 2), minlength=len(p))
    count = np.bincount(e.ravel(), minlength=len(p))
    return fraction * total / np.maximum(count, 1)


def fill_invalid_sides(front, back, front_ok, back_ok, axes, edges, max_rings=64):
    """Replace every invalid side by the mean of the same side of its valid neighbours, ring by ring.

    ``front``/``back (V, K)`` (modified copies are returned), ``front_ok``/``back_ok (V,)``, ``axes (V, 3)``,
    ``edges (E, 2)``. A neighbour whose axis points the other way (``a_u . a_v < 0``) gives its other side.
    Returns ``(front, back, filled (2, V) bool)``; sides with no valid side reachable stay as baked.
    """
    sides = np.stack([np.array(front, dtype=np.float64), np.array(back, dtype=np.float64)])   # (2, V, K)
    ok = np.stack([np.asarray(front_ok, bool).copy(), np.asarray(back_ok, bool).copy()])
    filled = np.zeros_like(ok)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if len(e) == 0 or ok.all():
        return sides[0].astype(np.float32), sides[1].astype(np.float32), filled
    a = np.asarray(axes, dtype=np.float64)
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    same = np.einsum("ij,ij->i", a[src], a[dst]) >= 0.0
    k = sides.shape[2]
    nv = sides.shape[1]
    for _ in range(int(max_rings)):
        if ok.all():
            break
        progressed = False
        new_ok = ok.copy()
        for side in (0, 1):
            other = np.where(same, side, 1 - side)              # the neighbour's matching side per edge
            use = (~ok[side][dst]) & ok[other, src]
            if not use.any():
                continue
            acc = np.zeros((nv, k))
            cnt = np.zeros(nv)
            np.add.at(acc, dst[use], sides[other[use], src[use]])
            np.add.at(cnt, dst[use], 1.0)
            got = cnt > 0
            sides[side][got] = acc[got] / cnt[got, None]
            new_ok[side][got] = True
            filled[side][got] = True
            progressed = True
        ok = new_ok
        if not progressed:
            break
    return sides[0].astype(np.float32), sides[1].astype(np.float32), filled


def surface_points(ray_scene, points, axes, side_ok, edges, side_sign, back_off=0.01):
    """Sample points on the visible surface for the invalid sides next to valid ones: ``(index (N,), q (N, 3))``.

    For each edge from a vertex ``u`` whose side is valid to a vertex ``v`` whose side is not, a ray runs from
    ``u`` (lifted by ``eps`` along the side, ``side_sign * a_u``) towards ``v``; where it hits geometry before
    reaching ``v`` (the face the vertex is buried behind), the point ``back_off`` of the edge before the hit
    is a candidate; each such ``v`` takes its candidate nearest to it.
    """
    p = np.asarray(points, dtype=np.float64)
    a = np.asarray(axes, dtype=np.float64)
    ok = np.asarray(side_ok, bool)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    use = ok[src] & ~ok[dst]
    src, dst = src[use], dst[use]
    if len(src) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    origin = p[src] + side_sign * a[src] * ray_scene.ray_epsilon()
    span = p[dst] + side_sign * a[dst] * ray_scene.ray_epsilon() - origin
    length = np.linalg.norm(span, axis=1)
    good = length > 0
    src, dst, origin, span, length = src[good], dst[good], origin[good], span[good], length[good]
    d = span / length[:, None]
    _, t, _ = ray_scene.intersect(origin, d)
    hit = np.isfinite(t) & (t < length)
    if not hit.any():
        return np.zeros(0, np.int64), np.zeros((0, 3))
    q = origin[hit] + d[hit] * np.maximum(t[hit] - back_off * length[hit], 0.0)[:, None]
    dist = np.linalg.norm(q - p[dst[hit]], axis=1)
    v = dst[hit]
    order = np.lexsort((dist, v))                     # per vertex, the nearest candidate first
    v, q = v[order], q[order]
    first = np.r_[True, v[1:] != v[:-1]]
    return v[first], q[first] - side_sign * a[v[first]] * ray_scene.ray_epsilon()


def edge_samples(ray_scene, points, axes, side_ok, edges, side, samples=3, back_off=0.01, targets=None):
    """Sample points on the visible part of every edge from a valid side to a buried one (the FIT mode):
    ``(src (N,), dst (N,), tau (N,), q (N, 3), direction (N, 3), src_side (N,))``.

    ``side_ok (2, V) bool`` (row 0: the side around the axis, row 1 the other); ``side`` 0 or 1: the side of
    the destinations sampled. The side of ``u`` facing the same way as ``v``'s ``side`` is ``src_side``: the
    same index where the axes agree (``a_u . a_v >= 0``), the other one where they point apart, so the samples
    do not depend on the face winding that chose each axis's sign. As :func:`surface_points`, a ray runs from
    the valid vertex ``u`` (lifted by ``eps`` along its side) towards the buried ``v``; where it hits
    geometry at the edge fraction ``tau_hit < 1`` the edge is visible on ``[0, tau_hit]``, else on all of it,
    and it gets ``samples`` points at the midpoints ``tau = tau_hit (k + 1/2) / samples`` (at most
    ``tau_hit - back_off``). ``direction``: the ends' side directions interpolated (unit): the hemisphere
    each sample bakes. ``targets (2, V) bool``: the sides to sample towards (default: ``~side_ok``).
    """
    p = np.asarray(points, dtype=np.float64)
    a = np.asarray(axes, dtype=np.float64)
    ok = np.asarray(side_ok, bool).reshape(2, -1)
    tgt = ~ok if targets is None else np.asarray(targets, bool).reshape(2, -1)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    agree = np.einsum("ij,ij->i", a[src], a[dst]) >= 0.0
    src_side = np.where(agree, side, 1 - side)
    use = ok[src_side, src] & tgt[side, dst]
    src, dst, src_side = src[use], dst[use], src_side[use]
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)),
             np.zeros(0, np.int64))
    if len(src) == 0:
        return empty
    eps = ray_scene.ray_epsilon()
    d_src = np.where((src_side == 0)[:, None], a[src], -a[src])          # the sides' outward directions
    d_dst = a[dst] if side == 0 else -a[dst]
    origin = p[src] + d_src * eps
    span = p[dst] + d_dst * eps - origin
    length = np.linalg.norm(span, axis=1)
    good = length > 0
    src, dst, src_side, origin, span, length = src[good], dst[good], src_side[good], origin[good], span[good], length[good]
    d_src, d_dst = d_src[good], d_dst[good]
    _, t, _ = ray_scene.intersect(origin, span / length[:, None])
    tau_hit = np.where(np.isfinite(t) & (t < length), t / length, 1.0)
    k = (np.arange(int(samples)) + 0.5) / int(samples)
    tau = np.minimum(tau_hit[:, None] * k[None, :], tau_hit[:, None] - back_off).ravel()
    rep = np.repeat(np.arange(len(src)), len(k))
    keep = tau > 0.0
    rep, tau = rep[keep], tau[keep]
    src, dst, src_side = src[rep], dst[rep], src_side[rep]
    q = p[src] + tau[:, None] * (p[dst] - p[src])
    ax = (1.0 - tau)[:, None] * d_src[rep] + tau[:, None] * d_dst[rep]
    ax /= np.maximum(np.linalg.norm(ax, axis=1, keepdims=True), 1e-300)
    return src, dst, tau, q, ax, src_side


def fit_buried(values, src, dst, tau, sampled, prior_weight=FIT_PRIOR, src_values=None):
    """Least-squares values of buried vertices from samples on their edges' visible parts.

    The renderer interpolates linearly along an edge ``u -> v``: at fraction ``tau`` it shows
    ``(1 - tau) x_u + tau x_v``. With ``x_u = values[src]`` fixed (valid) and the baked visibility
    ``sampled (N, K)`` at those fractions, each buried ``v`` takes the ``x_v`` minimising
    ``sum (tau (x_v) + (1 - tau) x_u - s)^2 + w |x_v - f_v|^2`` over its samples, ``f_v`` the mean of its
    samples nearest the foot (the MOVE value) and ``w = prior_weight`` (keeps a vertex whose visible parts are
    all slivers from extrapolating far). ``src_values (N, K)``: the ends' values per sample (default
    ``values[src]``; the side of ``u`` facing as ``v``'s, :func:`edge_samples`). Returns ``(index (M,), x (M, K))``.
    """
    values = np.asarray(values, dtype=np.float64)
    sampled = np.asarray(sampled, dtype=np.float64)
    if len(dst) == 0:
        return np.zeros(0, np.int64), np.zeros((0, values.shape[1]))
    nv, k = values.shape
    fixed = values[src] if src_values is None else np.asarray(src_values, dtype=np.float64)
    resid = sampled - (1.0 - tau)[:, None] * fixed
    num = np.zeros((nv, k))
    np.add.at(num, dst, tau[:, None] * resid)
    den = np.bincount(dst, weights=tau * tau, minlength=nv)
    # the prior: per buried vertex, the mean sample at the largest tau of each of its edges (the foot)
    order = np.lexsort((-tau, src, dst))
    first = np.r_[True, (dst[order][1:] != dst[order][:-1]) | (src[order][1:] != src[order][:-1])]
    foot = order[first]
    fsum = np.zeros((nv, k))
    np.add.at(fsum, dst[foot], sampled[foot])
    fcnt = np.bincount(dst[foot], minlength=nv)
    idx = np.flatnonzero(fcnt > 0)
    prior = fsum[idx] / fcnt[idx, None]
    x = (num[idx] + prior_weight * prior) / (den[idx] + prior_weight)[:, None]
    return idx, x


class TwoSidedBake:
    """Both hemispheres of every vertex, plus the buried-side fill; generator :meth:`steps` like
    :class:`.visibility_bake.VisibilityBake` (the fraction done in [0, 1]).

    ``points (V, 3)``, ``axes (V, 3)`` (:func:`vertex_axes`), ``edges (E, 2)`` the mesh neighbours (None: no
    fill), ``pool`` a shared :class:`~.visibility_bake.DirectionPool`. After the run: ``front``/``back (V, K)
    float32``, ``front_ok``/``back_ok`` (validity as traced), ``filled (2, V)``, ``rays_traced`` (the
    visibility rays of both sides), ``validity_rays`` (first-hit rays of the buried test).
    """

    def __init__(self, ray_scene, points, axes, order, rays, seed=0, edges=None, pool=None,
                 pool_size=POOL_SIZE, validity_rays=VALIDITY_RAYS, threshold=BACKFACE_THRESHOLD, closed=None,
                 buried="FIT", inside=None, contact_share=CONTACT_SHARE, contact_reach=None):
        if buried not in BURIED_MODES:
            raise ValueError("buried must be one of %s, got %r" % (", ".join(BURIED_MODES), buried))
        self.buried = buried
        #: FIT: the share of near hits that makes a side a contact side (None: buried sides only)
        self.contact_share = None if contact_share is None else float(contact_share)
        #: (V,) the near-hit distance of the contact test (default: CONTACT_FRACTION of the mean edge length;
        #: given, it also finds the contact sides of points without edges, which are reported, not refitted)
        self.contact_reach = None if contact_reach is None else np.asarray(contact_reach, np.float64).reshape(-1)
        a = np.asarray(axes, dtype=np.float64).reshape(-1, 3)
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if p.shape != a.shape:
            raise InvalidGeometryError("points %s and axes %s differ in shape" % (p.shape, a.shape))
        self.scene, self.points, self.axes, self.edges = ray_scene, p, a, edges
        self.validity_rays, self.threshold = int(validity_rays), float(threshold)
        self.closed = None if closed is None else np.asarray(closed, bool)
        #: (2, V) sides known to look into their own closed patch (``vertex_axes(with_inside=True)``):
        #: invalid without tracing
        self.inside = None if inside is None else np.asarray(inside, bool).reshape(2, -1)
        self.sides = [VisibilityBake(ray_scene, p, a, order, rays, seed, pool_size=pool_size, pool=pool)]
        self.sides.append(VisibilityBake(ray_scene, p, -a, order, rays, seed, pool_size=pool_size,
                                         pool=self.sides[0].pool))
        self.K = self.sides[0].K
        self.invalid_normals = self.sides[0].invalid_normals
        self.front = self.back = None
        self.front_ok = self.back_ok = None
        self.contact = None             # (2, V) valid sides refitted as contacts (FIT), after the run
        self.filled = None
        self.rays_traced = 0
        self.validity_traced = 0
        self.fit_points = 0             # FIT: edge sample points baked (one hemisphere each), in rays_traced
        self.finished = False

    def steps(self):
        n_sides = len(self.sides)
        for i, bake in enumerate(self.sides):
            gen = bake.steps()
            try:
                for frac in gen:
                    yield (i + frac) / (n_sides + 0.25)
            finally:
                gen.close()
            if not bake.finished:
                return
        self.rays_traced = sum(b.rays_traced for b in self.sides)
        front, back = self.sides[0].coeffs, self.sides[1].coeffs
        if self.validity_rays > 0:
            # a buried side has more than ``threshold`` of its rays blocked: only sides whose baked visible
            # fraction (DC / sqrt(pi)) is below SCREEN_VISIBLE are tested (noise margin over 1 - threshold)
            dc = np.stack([front[:, 0], back[:, 0]]) / np.sqrt(pi)
            candidates = dc < SCREEN_VISIBLE
            if self.inside is not None:
                candidates &= ~self.inside
            reach = None
            if self.buried == "FIT" and self.contact_share is not None:
                reach = self.contact_reach
                if reach is None and self.edges is not None:
                    reach = contact_distances(self.points, self.edges, CONTACT_FRACTION)
            found = side_validity(self.scene, self.points, self.axes, self.validity_rays, self.threshold,
                                  self.closed, candidates, contact_distance=reach)
            f_ok, b_ok = found[0], found[1]
            if reach is not None:
                self.contact = found[4] > self.contact_share
            if self.inside is not None:
                f_ok, b_ok = f_ok & ~self.inside[0], b_ok & ~self.inside[1]
            self.validity_traced = int(candidates.sum()) * self.validity_rays
        else:
            f_ok = b_ok = np.ones(len(self.points), bool)
        self.front_ok, self.back_ok = f_ok, b_ok
        if self.contact is not None:
            self.contact &= np.stack([f_ok, b_ok])
        self.moved = np.zeros((2, len(self.points)), bool)
        refit = not (f_ok.all() and b_ok.all()) or (self.contact is not None and self.contact.any())
        if self.edges is not None and self.buried == "FIT" and refit:
            # the invalid sides next to valid ones: the least-squares fit of the visibility baked along the
            # visible parts of their edges (what the renderer's interpolation shows there)
            ok = [f_ok.copy(), b_ok.copy()]
            sets = [front.copy(), back.copy()]
            baked = np.stack([front, back]).astype(np.float64)       # the sources: as baked, on either side
            contact = np.zeros((2, len(self.points)), bool) if self.contact is None else self.contact
            valid, targets = np.stack([f_ok, b_ok]) & ~contact, ~np.stack([f_ok, b_ok]) | contact
            for k in (0, 1):
                src, dst, tau, q, ax, src_side = edge_samples(self.scene, self.points, self.axes, valid, self.edges,
                                                              k, FIT_SAMPLES, targets=targets)
                if len(dst) == 0:
                    continue
                again = VisibilityBake(self.scene, q, ax, self.sides[0].order, self.sides[0].rays,
                                       self.sides[0].pool.seed, pool=self.sides[0].pool)
                sampled = again.run()
                self.rays_traced += again.rays_traced
                self.fit_points += len(q)
                idx, x = fit_buried(sets[k], src, dst, tau, sampled, src_values=baked[src_side, src])
                sets[k][idx] = x
                buried_k = ~ok[k][idx]                  # (the contact sides refitted are reported in ``contact``)
                ok[k][idx] = True
                self.moved[k][idx[buried_k]] = True
            front, back = sets
            f_fill, b_fill = ok
        elif self.edges is not None and self.buried == "MOVE" and not (f_ok.all() and b_ok.all()):
            # the invalid sides next to valid ones are re-baked at the visible surface point nearest them
            ok = [f_ok.copy(), b_ok.copy()]
            sets = [front.copy(), back.copy()]
            for k, sign in enumerate((1.0, -1.0)):
                idx, q = surface_points(self.scene, self.points, self.axes, ok[k], self.edges, sign)
                if len(idx) == 0:
                    continue
                again = VisibilityBake(self.scene, q, sign * self.axes[idx], self.sides[0].order,
                                       self.sides[0].rays, self.sides[0].pool.seed, pool=self.sides[0].pool)
                sets[k][idx] = again.run()
                self.rays_traced += again.rays_traced
                ok[k][idx] = True
                self.moved[k][idx] = True
            front, back = sets
            f_fill, b_fill = ok
        else:
            f_fill, b_fill = f_ok, b_ok
        if self.edges is not None:
            front, back, self.filled = fill_invalid_sides(front, back, f_fill, b_fill, self.axes, self.edges)
            self.filled |= self.moved
        else:
            self.filled = np.zeros((2, len(self.points)), bool)
        self.front, self.back = front, back
        self.finished = True
        yield 1.0

    def run(self, progress=None):
        """Run to the end (``progress`` as :func:`.visibility_bake.run_steps`): ``(front, back)``."""
        run_steps(self.steps(), progress)
        return self.front, self.back
