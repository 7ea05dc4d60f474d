"""Per-frame culling of sphere blockers against spatial clusters of receiver triangles (numpy only).

Why: a large floor under a crowd must not loop over every sphere at every pixel. Receivers are split
once into clusters of triangles (a grid over triangle centroids, size based, split by normal class);
per frame each cluster gets a bounding sphere (centre, radius from its current vertices), a normal
cone and its extent along the cone axis, and is drawn with its own sphere list.

The live viewport uses ``cull_frame`` (one ``(C_total, S)`` numpy pass over all clusters of all
receivers): a sphere is kept where its influence region (angular radius >= theta_min) reaches the
cluster; on flat clusters the others are folded into the cluster's lighting (their log-SH seen from
the cluster centre, exponentiated and multiplied into the light), spheres below every tangent plane
are dropped and those straddling one are kept; curved clusters keep every sphere. theta_min = 3
degrees and 1 m cells were chosen by measurement (culled vs unculled < 1% of the unoccluded value,
tests and bench_viewport). A strictly conservative alternative (a first-order Bernstein bound of each
sphere's effect per cluster, spent against a 0.5% budget, no folding) was built first and removed: its
bound was 7-17x looser than the measured error and it kept ~all 256 spheres under a crowd (git history).

Geometry (all world space, metres). A sphere ``(c_j, r_j)`` seen from any point of a cluster
``(C_c, rho_c)`` has angular radius at most ``alpha_cj = asin(min(1, r_j / (|c_j - C_c| - rho_c)))``
(the closest a cluster point can be); the influence distance of a sphere for an angular threshold
theta_min is ``r_j / sin(theta_min)`` (``influence_distance``, ``within_influence``).
"""
from dataclasses import dataclass
from math import pi, sqrt

import numpy as np

from ..errors import InvalidGeometryError
from ..small_linalg import inv4
from ..sh.basis import band_of_index, check_order, eval_basis, eval_basis_rows, sh_count
from ..sh.zonal import clamped_cosine_zonal

#: Most clusters one receiver is split into (each is one draw call with its own UBOs).
MAX_CLUSTERS = 256


@dataclass
class ReceiverClusters:
    """Clusters of one receiver mesh (topology only; positions are passed per frame).

    ``triangle_order`` (T,) triangle indices grouped by cluster, ``triangle_offsets`` (C+1,);
    ``vertex_index`` (M,) the vertices used by each cluster (unique within a cluster), grouped the same
    way with ``vertex_offsets`` (C+1,); ``vertex_cluster`` (M,) the cluster of each entry.
    """

    triangle_order: np.ndarray
    triangle_offsets: np.ndarray
    vertex_index: np.ndarray
    vertex_offsets: np.ndarray
    vertex_cluster: np.ndarray
    vertex_count: int

    def __len__(self):
        return len(self.triangle_offsets) - 1

    def triangles_of(self, c):
        """Triangle indices ``(T_c,)`` of cluster ``c``."""
        return self.triangle_order[self.triangle_offsets[c]:self.triangle_offsets[c + 1]]

    def bounds(self, vertices):
        """Bounding spheres ``centres (C, 3), radii (C,)`` of the clusters for positions ``(V, 3)``.

        Centre = mean of the cluster's vertices, radius = farthest vertex: the ball contains every
        vertex, hence (being convex) every triangle of the cluster.
        """
        return self._bounds(self._gather(vertices))[:2]

    def _gather(self, vertices):
        """``(M, 3)`` float64 positions of each cluster's vertices (``vertex_index`` order)."""
        return np.take(_check_positions(vertices, self.vertex_count), self.vertex_index, axis=0)

    def _bounds(self, pos):
        """``(centres, radii, offsets (M, 3) of each gathered vertex from its cluster's centre)``."""
        starts = self.vertex_offsets[:-1]
        counts = np.diff(self.vertex_offsets)
        centres = np.add.reduceat(pos, starts, axis=0) / counts[:, None]
        off = pos - np.take(centres, self.vertex_cluster, axis=0)
        dist = np.sqrt(np.einsum("ij,ij->i", off, off))
        radii = np.maximum.reduceat(dist, starts) * (1.0 + 1e-9) + 1e-12
        return centres, radii, off

    def frame_geometry(self, vertices, corner_normals, rotation=None, margin=0.0):
        """``(centres, radii, axes, half_angles, slabs)`` of ``bounds``, ``corner_cones`` and ``slabs`` in one
        pass (the vertices gathered once): what the viewport needs of a deforming receiver per frame.
        ``rotation`` (3, 3) orthogonal: ``corner_normals`` are in object space and the world normals are
        ``rotation @ n`` up to a positive scale (a similarity): the cones are made there and turned (their
        angles are the same), half-angles widened by ``margin`` (radians) for the rounding of ``rotation``."""
        centres, radii, off = self._bounds(self._gather(vertices))
        axes, half = self.corner_cones(corner_normals)
        if rotation is not None:
            axes = np.einsum("ck,jk->cj", axes, np.asarray(rotation, float))
            axes /= np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-300)
            half = np.minimum(half + float(margin), pi)
        return (centres, radii, axes, half, self._slabs(off, axes))

    def _slabs(self, off, axes):
        t = np.einsum("mk,mk->m", off, np.take(axes, self.vertex_cluster, axis=0))
        starts = self.vertex_offsets[:-1]
        eps = 1e-9 * (1.0 + np.abs(t).max(initial=0.0))
        return np.stack([np.minimum.reduceat(t, starts) - eps, np.maximum.reduceat(t, starts) + eps], axis=1)

    def normal_cones(self, normals):
        """Normal cones ``axes (C, 3), half_angles (C,)`` (radians) from vertex normals ``(V, 3)``.

        Axis = normalised mean normal; half-angle = largest angle to any vertex normal (pi when the
        normals cancel). Interpolated normals lie inside the cone of the vertex normals.
        """
        nrm = _check_positions(normals, self.vertex_count)[self.vertex_index]
        starts = self.vertex_offsets[:-1]
        mean = np.add.reduceat(nrm, starts, axis=0)
        length = np.linalg.norm(mean, axis=1)
        axes = np.divide(mean, length[:, None], out=np.tile([0.0, 0.0, 1.0], (len(mean), 1)),
                         where=length[:, None] > 1e-9)
        unit = np.linalg.norm(nrm, axis=1)
        cosang = np.sum(nrm * axes[self.vertex_cluster], axis=1) / np.maximum(unit, 1e-12)
        min_cos = np.minimum.reduceat(np.clip(cosang, -1.0, 1.0), starts)
        half = np.arccos(min_cos)
        half[length <= 1e-9] = pi
        return axes, half


    def slabs(self, vertices, centres, axes):
        """``(C, 2)`` min and max of ``(p - centre) . axis`` over each cluster's vertices ``(V, 3)``."""
        off = self._gather(vertices) - np.take(np.asarray(centres, float), self.vertex_cluster, axis=0)
        return self._slabs(off, np.asarray(axes, float))

    def normal_cones_with_faces(self, vertices, triangles, normals, only_below=None):
        """Cones ``axes (C, 3), half_angles (C,)`` containing both the vertex normals ``(V, 3)`` and the
        face normals of the cluster's triangles at positions ``vertices (V, 3)`` (flat shading draws
        face normals; interpolated smooth normals stay inside the cone of the corner normals).
        ``only_below`` (radians): clusters whose vertex-normal cone is already wider keep that cone
        (the face pass is skipped for them; callers that only ask "is it narrower than x" lose nothing)."""
        axes, half = self.normal_cones(normals)
        if only_below is not None:          # clusters already wider than this need no face pass
            pick = np.flatnonzero(half <= only_below)
        else:
            pick = np.arange(len(self))
        if pick.size == 0:
            return axes, half
        v = _check_positions(vertices, self.vertex_count)
        counts = np.diff(self.triangle_offsets)[pick]
        sel = np.repeat(self.triangle_offsets[pick] - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
        sel = sel + np.arange(int(counts.sum()))
        t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)[self.triangle_order[sel]]
        fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        length = np.linalg.norm(fn, axis=1)
        cl = np.repeat(pick, counts)
        cosang = np.sum(fn * axes[cl], axis=1) / np.maximum(length, 1e-300)
        cosang = np.where(length > 0.0, cosang, 1.0)           # degenerate faces have no normal
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        face_half = np.arccos(np.clip(np.minimum.reduceat(cosang, starts), -1.0, 1.0))
        half = half.copy()
        half[pick] = np.maximum(half[pick], face_half)
        return axes, half


    def corner_cones(self, corner_normals):
        """Cones ``axes (C, 3), half_angles (C,)`` (radians) containing every corner normal of every
        triangle of each cluster: ``corner_normals (3T, 3)`` world space in the draw module's corner
        layout (corner ``3 t + k`` of triangle t, the split / custom normals the shader interpolates).
        A pixel's normal is a normalised convex combination of its triangle's corner normals, so it lies
        in the cone whenever the cone is narrower than 90 degrees (pi when the normals cancel)."""
        T = len(self.triangle_order)
        cn = np.asarray(corner_normals, dtype=np.float64)
        if cn.shape != (3 * T, 3):
            raise InvalidGeometryError("expected %d x 3 corner normals, got shape %s" % (3 * T, cn.shape))
        if not np.all(np.isfinite(cn)):
            raise InvalidGeometryError("corner normals contain NaN or infinite values")
        length = np.sqrt(np.einsum("ij,ij->i", cn, cn))
        unit = cn * (1.0 / np.maximum(length, 1e-300))[:, None]      # zero vectors stay zero
        per = unit.reshape(T, 9)
        u0, u1, u2 = per[:, 0:3], per[:, 3:6], per[:, 6:9]            # (T, 3) corners of each triangle
        order = self.triangle_order
        starts = self.triangle_offsets[:-1]
        counts = np.diff(self.triangle_offsets)
        live = counts > 0
        C = len(self)
        mean = np.zeros((C, 3))
        mean[live] = np.add.reduceat(np.take(u0 + u1 + u2, order, axis=0), starts[live], axis=0)
        mlen = np.linalg.norm(mean, axis=1)
        axes = np.divide(mean, mlen[:, None], out=np.tile([0.0, 0.0, 1.0], (C, 1)), where=mlen[:, None] > 1e-9)
        ax = np.take(axes, self.triangle_cluster(), axis=0)           # (T, 3) in triangle order
        cosang = np.minimum(np.minimum(np.einsum("ij,ij->i", u0, ax), np.einsum("ij,ij->i", u1, ax)),
                            np.einsum("ij,ij->i", u2, ax))
        lt = length.reshape(T, 3)
        cosang = np.where(np.minimum(np.minimum(lt[:, 0], lt[:, 1]), lt[:, 2]) > 1e-300, cosang, -1.0)
        min_cos = np.ones(C)
        min_cos[live] = np.minimum.reduceat(np.take(cosang, order), starts[live])
        half = np.arccos(np.clip(min_cos, -1.0, 1.0))
        half[mlen <= 1e-9] = pi
        return axes, half

    def triangle_cluster(self):
        """``(T,)`` cluster of each triangle (cached)."""
        tc = getattr(self, "_triangle_cluster", None)
        if tc is None:
            tc = np.empty(len(self.triangle_order), np.int64)
            tc[self.triangle_order] = np.repeat(np.arange(len(self)), np.diff(self.triangle_offsets))
            self._triangle_cluster = tc
        return tc


def normal_class_directions(n):
    """``(n, 3)`` unit directions the normal classes of ``cluster_receivers`` are built around: 6 the
    +-axes, 14 axes + cube corners, 26 axes + corners + edge midpoints, otherwise a spherical Fibonacci
    set. A class holds the triangles whose normal is closest to its direction."""
    n = int(n)
    if n < 2:
        raise ValueError("need at least 2 normal classes, got %r" % (n,))
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    g = np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij")).reshape(3, -1).T
    nz = np.count_nonzero(g, axis=1)
    if n == 6:
        d = axes
    elif n == 14:
        d = np.concatenate([axes, g[nz == 3]])
    elif n == 26:
        d = g[nz > 0].astype(np.float64)
    else:
        from ..sh.sampling import fibonacci_sphere
        d = fibonacci_sphere(n)
    d = np.asarray(d, dtype=np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _check_positions(arr, count):
    a = np.asarray(arr, dtype=np.float64)
    if a.shape != (count, 3):
        raise InvalidGeometryError("expected %d x 3 positions, got shape %s" % (count, a.shape))
    if not np.all(np.isfinite(a)):
        raise InvalidGeometryError("positions or normals contain NaN or infinite values")
    return a


def size_based_cluster_count(vertices, cell_size, max_clusters=MAX_CLUSTERS):
    """Number of clusters for a receiver of this size: the cells of side ``cell_size`` (m) its bounding
    box spans (``prod(ceil(extent / cell))`` over the axes it extends along), clamped to
    ``[1, max_clusters]``. A walker (0.6 x 0.4 x 1.8 m) gets 2 with 1 m cells, a 15 m floor 225."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if float(cell_size) <= 0.0 or not np.isfinite(float(cell_size)):
        raise ValueError("cell_size must be positive, got %r" % (cell_size,))
    if len(v) == 0 or not np.all(np.isfinite(v)):
        return 1
    ext = v.max(axis=0) - v.min(axis=0)
    cells = np.ceil(np.maximum(ext, 1e-12) / float(cell_size))
    return int(np.clip(np.prod(np.maximum(cells, 1.0)), 1, max(1, int(max_clusters))))


def cluster_receivers(vertices, triangles, target_clusters=64, cell_size=None, max_clusters=MAX_CLUSTERS,
                      split_normals=False, normals=None, separate=None):
    """Split a triangle mesh into about ``target_clusters`` (at most) spatial clusters.

    vertices ``(V, 3)`` world or object space (only their layout matters), triangles ``(T, 3)`` int.
    With ``cell_size`` (m) the target is size based (``size_based_cluster_count``): small receivers get
    few clusters, large floors many. A uniform grid over triangle centroids: the cell size is adjusted
    (a few passes) until the number of occupied cells is as large as possible without exceeding the
    target. Large triangles stay whole, so the granularity of the culling is limited by the mesh's own
    tessellation. ``split_normals`` further splits every cell by the class of its faces' normals: True
    = the dominant axis (6 classes), an int n = the nearest of ``normal_class_directions(n)`` (finer
    classes give curved receivers narrow normal cones, so the horizon test and folding apply to them);
    ``normals`` optional ``(T, 3)`` per-triangle normals to classify by (e.g. the mean corner normal;
    default the geometric face normals); ``separate`` optional ``(T,)`` bool: those triangles get a class
    of their own in each cell (so a few strongly curved triangles do not widen every cone). A flat floor
    stays as it is.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if len(t) == 0:
        raise InvalidGeometryError("the receiver has no faces to cluster")
    if not np.all(np.isfinite(v)):
        raise InvalidGeometryError("the receiver has NaN or infinite coordinates")
    if t.min() < 0 or t.max() >= len(v):
        raise InvalidGeometryError("triangle indices out of range")
    if cell_size is not None:
        target_clusters = size_based_cluster_count(v[np.unique(t)], cell_size, max_clusters)
    target = max(1, int(target_clusters))
    labels = _grid_labels(v, t, target)
    if split_normals:
        # split each cell by the dominant axis of the face normal (6 classes): the normal cones of a
        # curved receiver (a body) get at most ~55 degrees wide, so the horizon test can decide
        if normals is not None:
            fn = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
            if len(fn) != len(t) or not np.all(np.isfinite(fn)):
                raise InvalidGeometryError("expected %d finite triangle normals, got shape %s" % (len(t), fn.shape))
        else:
            fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        if split_normals is True:
            axis = np.argmax(np.abs(fn), axis=1)
            cls, n_cls = 2 * axis + (fn[np.arange(len(fn)), axis] < 0), 6
        else:
            dirs = normal_class_directions(int(split_normals))
            cls, n_cls = np.argmax(_times3(fn, dirs.T), axis=1), len(dirs)
        if separate is not None:         # e.g. triangles whose own corner normals spread widely
            cls = np.where(np.asarray(separate, bool).reshape(-1), n_cls, cls)
            n_cls += 1
        _, labels = np.unique(labels * n_cls + cls, return_inverse=True)
        labels = labels.reshape(-1)
    return _build_clusters(labels, t, len(v))


def _times3(a, m):
    """``a @ m`` for ``a (N, 3)`` without BLAS (its thread pool stalls next to llvmpipe)."""
    return a[:, 0:1] * m[0] + a[:, 1:2] * m[1] + a[:, 2:3] * m[2]


def _grid_labels(v, t, target):
    cent = v[t].mean(axis=1)
    lo = cent.min(axis=0)
    ext = cent.max(axis=0) - lo
    live = ext > 1e-9 * max(1.0, float(ext.max()))
    if not np.any(live) or target == 1:
        labels = np.zeros(len(t), dtype=np.int64)
    else:
        dims = int(live.sum())
        lo_cell, hi_cell = float(ext.max()) * 1e-4, float(ext.max()) * 2.0
        best = None
        for _ in range(24):  # bisection on log(cell size): most occupied cells <= target
            cell = sqrt(lo_cell * hi_cell)
            keys = np.floor((cent - lo) / cell).astype(np.int64)
            keys[:, ~live] = 0
            _, inv = np.unique(keys, axis=0, return_inverse=True)
            count = int(inv.max()) + 1
            if count <= target:
                hi_cell = cell
                if best is None or count > best[0]:
                    best = (count, inv.reshape(-1))
                if count == target:
                    break
            else:
                lo_cell = cell
        del dims
        labels = best[1] if best is not None else np.zeros(len(t), dtype=np.int64)
    return labels


def clusters_from_labels(labels, triangles, vertex_count):
    """``ReceiverClusters`` from a cluster label ``(T,)`` per triangle (labels need not be contiguous)."""
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    _, inv = np.unique(np.asarray(labels).reshape(-1), return_inverse=True)
    return _build_clusters(inv.reshape(-1), t, int(vertex_count))


def _build_clusters(labels, t, nverts):
    order = np.argsort(labels, kind="stable")
    n_clusters = int(labels.max()) + 1
    tri_counts = np.bincount(labels, minlength=n_clusters)
    tri_offsets = np.concatenate([[0], np.cumsum(tri_counts)])
    # unique (cluster, vertex) pairs, grouped by cluster
    pair = np.unique(labels[:, None] * nverts + t, axis=None)
    vcl = pair // nverts
    vidx = pair % nverts
    v_offsets = np.concatenate([[0], np.cumsum(np.bincount(vcl, minlength=n_clusters))])
    return ReceiverClusters(order, tri_offsets, vidx, v_offsets, vcl, nverts)


# ---------------------------------------------------------------- geometry

def influence_distance(radii, theta_min):
    """Distance ``r / sin(theta_min)`` beyond which a sphere's angular radius is below theta_min."""
    s = sin_checked(theta_min)
    return np.asarray(radii, dtype=np.float64) / s


def sin_checked(theta_min):
    if not (0.0 < float(theta_min) <= pi / 2):
        raise ValueError("theta_min must be in (0, pi/2], got %r" % (theta_min,))
    return np.sin(float(theta_min))


def max_angular_radius(cluster_centres, cluster_radii, sphere_centres, sphere_radii):
    """Upper bound ``(C, S)`` (radians) of the angular radius of each sphere seen from any point of
    each cluster ball: ``asin(min(1, r / (d - rho)))`` (pi/2 when the ball reaches the sphere)."""
    d = _distances(cluster_centres, sphere_centres)
    gap = d - np.asarray(cluster_radii, float)[:, None]
    r = np.asarray(sphere_radii, float)[None, :]
    s = np.where(gap > r, r / np.maximum(gap, 1e-300), 1.0)
    return np.arcsin(np.clip(s, 0.0, 1.0))


def within_influence(cluster_centres, cluster_radii, sphere_centres, sphere_radii, theta_min):
    """``(C, S)`` bool: True where some point of the cluster ball is within the sphere's influence
    distance ``r / sin(theta_min)`` (conservative for the cluster's own points)."""
    d = _distances(cluster_centres, sphere_centres)
    reach = influence_distance(sphere_radii, theta_min)[None, :]
    return d - np.asarray(cluster_radii, float)[:, None] <= reach


def _distances(a, b):
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)


# ---------------------------------------------------------------- per-cluster sphere lists

@dataclass
class SphereLists:
    """Kept spheres per cluster: ``flat`` (N,) int32 sphere indices grouped by cluster (within a cluster
    the ones marked in ``sun`` first, then the others, each part ascending), ``offsets`` (C+1,), ``kept``
    (C, S) bool, ``bound`` (C, S) the error bound of each pair (fraction of the unoccluded value),
    ``dropped_bound`` (C,) summed bound of what was cut."""

    flat: np.ndarray
    offsets: np.ndarray
    kept: np.ndarray
    bound: np.ndarray
    dropped_bound: np.ndarray
    #: ``(C, K, 3)`` distant RGB SH each cluster is lit with (far spheres folded in, ``cull_frame``) or None
    lighting: np.ndarray = None
    #: ``(C, K)`` summed log-SH of the folded far spheres seen from each cluster centre, or None
    far_log: np.ndarray = None
    #: ``SphereProxies`` whose nodes are the columns ``S..S+G-1`` of ``kept`` (``cull_frame(proxies=)``), or None
    proxies: object = None
    #: ``(C, S)`` bool: kept spheres that may overlap a cap sun's cap from some point of the cluster (listed
    #: first; the shader's sun loop tests only those, ``sun_counts``), or None: every kept sphere may
    sun: np.ndarray = None
    #: ``(C, K)`` summed log-SH of the far spheres of curved clusters seen from each cluster centre
    #: (``cull_frame(log_fold=True)``): the shader starts each pixel's log sum with it (its lighting stays the
    #: scene's own), or None
    pixel_log: np.ndarray = None

    def of(self, c):
        return self.flat[self.offsets[c]:self.offsets[c + 1]]

    def rows(self, start, stop):
        """The lists of clusters ``start:stop`` (one receiver's slice of a frame-wide cull)."""
        sub = self.kept[start:stop]
        pick = (lambda a: None if a is None else a[start:stop])
        o0, o1 = int(self.offsets[start]), int(self.offsets[stop])     # the lists are grouped by cluster
        return SphereLists(self.flat[o0:o1], self.offsets[start:stop + 1] - o0, sub, self.bound[start:stop],
                           self.dropped_bound[start:stop], pick(self.lighting), pick(self.far_log), self.proxies,
                           pick(self.sun), pick(self.pixel_log))

    @property
    def counts(self):
        return np.diff(self.offsets)

    @property
    def sun_counts(self):
        """``(C,)`` how many of each list's first spheres the cap suns test (all kept when ``sun`` is None)."""
        if self.sun is None:
            return self.counts
        return np.count_nonzero(self.kept & self.sun, axis=1)


def ordered_lists(kept, sun=None):
    """``(flat (N,) int32, offsets (C+1,) int64)`` of a ``(C, S)`` kept mask: each cluster's kept columns,
    those also marked in ``sun`` first (each part ascending)."""
    kept = np.asarray(kept, bool)
    C = len(kept)
    if sun is None:
        rows, cols = np.nonzero(kept)
    else:
        sun = np.asarray(sun, bool) & kept
        r1, c1 = np.nonzero(sun)
        r2, c2 = np.nonzero(kept & ~sun)
        rows, cols = np.concatenate([r1, r2]), np.concatenate([c1, c2])
        o = np.argsort(rows, kind="stable")          # within a cluster: its sun part came first
        rows, cols = rows[o], cols[o]
    offsets = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=C))]).astype(np.int64)
    return cols.astype(np.int32), offsets


def sun_reach(cc, rho, kept, centres, radii, sun_cones, margin=1e-6):
    """``(C, S)`` bool: the kept balls (``centres (S, 3)``, ``radii (S,)``) whose cap may overlap the cap of
    some sun (``sun_cones (dirs (L, 3) towards the suns, half-angles (L,))``) seen from some point of the
    cluster ball (``cc (C, 3)``, ``rho (C,)``): angle(sphere, sun) <= ``_cone_angle`` + half-angle. The
    others are rejected at every pixel of the cluster by the shader's exact test (angle from the pixel >=
    sun half-angle + the sphere's angular radius there), so testing only these gives the same image."""
    kept = np.asarray(kept, bool)
    out = np.zeros(kept.shape, bool)
    rows, cols = np.nonzero(kept)
    if rows.size == 0:
        return out
    sd = np.asarray(sun_cones[0], float).reshape(-1, 3)
    sd = sd / np.maximum(np.linalg.norm(sd, axis=1, keepdims=True), 1e-12)
    half = np.asarray(sun_cones[1], float).reshape(-1)
    v = np.asarray(centres, float).reshape(-1, 3)[cols] - np.asarray(cc, float).reshape(-1, 3)[rows]
    d = np.sqrt(np.einsum("nk,nk->n", v, v))
    out[rows, cols] = _cones_meet(v, d, np.asarray(radii, float).reshape(-1)[cols],
                                  np.asarray(rho, float).reshape(-1)[rows], sd, half, margin)
    return out


def _cones_meet(v, d, radius, rho, light_dirs, light_half, margin=0.0):
    """``(n,) bool``: the ball ``radius`` at ``v (n, 3)`` (``d (n,)`` its length) from a cluster centre may
    overlap, seen from some point of the cluster ball ``rho (n,)``, one of the light cones ``light_dirs``
    (unit, ``(L, 3)`` shared or ``(n, L, 3)`` per pair) of half-angles ``light_half`` (``(L,)`` or ``(n, L)``):
    angle(ball, light) <= ``_cone_angle`` + the light's half-angle (+ ``margin``)."""
    u = v / np.maximum(d, 1e-12)[:, None]
    cosang = (np.einsum("nk,pk->np", u, light_dirs) if light_dirs.ndim == 2         # (no BLAS: llvmpipe)
              else np.einsum("nk,npk->np", u, light_dirs))
    sep = np.arccos(np.clip(cosang, -1.0, 1.0))
    return np.any(sep <= _cone_angle(radius, d, rho)[:, None] + light_half + margin, axis=1)


def _root_of(proxies, S):
    """``(S,)`` the level-0 node (one per source: the ball holding all its spheres) of each sphere."""
    root = np.empty(S, np.int64)
    st = np.append(np.asarray(proxies.starts[0], np.int64), S)
    root[proxies.perm] = np.repeat(np.arange(len(st) - 1), np.diff(st))
    return root


def _root_balls_meet(proxies, S, cc, rho, cones, shared):
    """``(C, G0) bool``: ``_cones_meet`` of each source's root ball (``SphereProxies`` level 0: centre and
    ``extent``) from each cluster ball with the light cones (``light_cones``; ``shared``: the same for every
    cluster). False means no sphere of that source can meet a light's cone from that cluster."""
    a, b = proxies.level_offsets[0], proxies.level_offsets[1]
    gv = proxies.centres[a:b][None] - cc[:, None]                                   # (C, G0, 3)
    C, G0 = gv.shape[:2]
    gd = np.sqrt(np.einsum("cgk,cgk->cg", gv, gv))
    ext = np.broadcast_to(proxies.extent[a:b][None], (C, G0)).reshape(-1)
    r = np.broadcast_to(np.asarray(rho, float).reshape(-1, 1), (C, G0)).reshape(-1)
    if shared:
        return _cones_meet(gv.reshape(-1, 3), gd.reshape(-1), ext, r, cones[0][0], cones[1][0]).reshape(C, G0)
    rows = np.repeat(np.arange(C), G0)
    return _cones_meet(gv.reshape(-1, 3), gd.reshape(-1), ext, r, cones[0][rows], cones[1][rows]).reshape(C, G0)


def keep_all(n_clusters, n_spheres, exclude=None, sun=None):
    """``SphereLists`` that keep every sphere for every cluster (the unculled reference); ``sun (C, S)``
    optional (``sun_reach``): those spheres listed first for the cap suns' loop (the same image, exact)."""
    kept = np.ones((n_clusters, n_spheres), bool)
    if exclude is not None:
        kept &= ~np.asarray(exclude, bool)
    flat, offsets = ordered_lists(kept, sun)
    return SphereLists(flat, offsets, kept, np.full(kept.shape, np.inf), np.zeros(n_clusters),
                       sun=None if sun is None else np.asarray(sun, bool) & kept)


# ---------------------------------------------------------------- frame-wide cull with folding

#: Default angular-radius threshold of the influence region (radians), chosen by measurement (see
#: ``cull_frame``; blender_tests/test_viewport_*.py, benchmarks/bench_viewport.py).
DEFAULT_THETA_MIN = np.radians(3.0)
#: Widest normal cone (radians) on which far spheres are folded into the lighting (flat-ish receivers).
DEFAULT_FOLD_MAX_HALF = np.radians(20.0)
#: Default cluster cell size (m) for size-based clustering.
DEFAULT_CELL = 1.0
#: A cluster is planar (one tangent plane at all its pixels, ``cull_frame``) when its normal cone is at most
#: this wide (radians; float32 normals of a flat mesh) and its vertices lie within this thickness (m).
PLANAR_HALF = np.radians(0.1)
PLANAR_THICKNESS = 1e-3


#: Most the fold share widens theta_min by (``fold_threshold``): spheres up to 3x the angular radius may be
#: folded where the light they can still occlude is a small share of the value (a floor under a sun).
FOLD_SHARE_MAX_FACTOR = 3.0


def fold_threshold(theta_min, share, max_factor=FOLD_SHARE_MAX_FACTOR):
    """Per-cluster angular threshold (radians, ``(C,)``) for spheres folded into a light that is at most
    ``share (C,)`` (in [0, 1]) of each cluster's unoccluded value: ``theta_min * share**(-1/3)``, at most
    ``max_factor * theta_min``. Why the cube root: folding a sphere of radius r at distance d keeps its
    effect at the cluster centre; what is left is its parallax over the cluster ball (rho), about
    ``E_folded pi alpha^2 rho / d`` with ``alpha = r / d``, i.e. ``share * alpha^3 * rho / r`` relative to the
    unoccluded value, so the same relative error allows ``alpha^3`` to grow by ``1 / share``."""
    s = np.clip(np.asarray(share, float).reshape(-1), 0.0, 1.0)
    factor = np.minimum(np.cbrt(1.0 / np.maximum(s, 1e-300)), float(max_factor))
    return np.minimum(float(theta_min) * np.maximum(factor, 1.0), pi / 2 - 1e-6)


def fold_shares(cone_axes, cone_half_angles, sun_caps, world_cells, free=None):
    """``(C,)`` upper bound, over the normals of each cluster's cone, of the share the world has of the
    unoccluded value under the cap model, ``E_w(n) / (E_w(n) + E_sun(n))`` (largest over RGB); with the
    suns and lamps guarded (``cull_frame(sun_cones=, light_spheres=)``) the world is all a folded sphere
    can occlude. ``sun_caps``: ``lighting.sun_caps`` list (direction, half-angle, radiance (3,));
    ``world_cells``: ``lighting.WorldCells`` or None (no world: share 0); ``free (C,)`` bool: clusters
    whose receiver has no static visibility (no PRT, no volume), where the shader lights a sun cap at its
    full horizon-clipped irradiance; elsewhere static occlusion may remove the sun, so the share is 1.
    Cones of 90 degrees or more (normals unknown) get 1.

    Bounds (exact, not sampled): the sun's cap irradiance ``cap_irradiance`` falls with the angle to the
    normal, so its least over the cone is at ``angle(axis, sun) + half``; the world, lit as cells
    ``pi sum_j L_j w_j max(0, n.d_j) / sum_j w_j max(0, n.d_j)`` (the shader's quadrature corrected to pi), is
    at most ``pi`` times the brightest cell some normal of the cone faces, and at most ``pi sum_j L_j w_j
    cos+(angle(axis, d_j) - half) / sum_j w_j cos+(angle(axis, d_j) + half)``."""
    from .lighting import cap_irradiance
    a = np.asarray(cone_axes, float).reshape(-1, 3)
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-300)
    h = np.asarray(cone_half_angles, float).reshape(-1)
    C = len(a)
    ok = (h < pi / 2) if free is None else ((h < pi / 2) & np.asarray(free, bool).reshape(-1))
    if world_cells is None or len(world_cells.dirs) == 0:
        e_w = np.zeros((C, 3))
    else:
        d = np.asarray(world_cells.dirs, float).reshape(-1, 3)
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        w = np.asarray(world_cells.solid, float).reshape(-1)
        rad = np.maximum(np.asarray(world_cells.radiance, float).reshape(-1, 3), 0.0)
        ca = a[:, 0:1] * d[:, 0] + a[:, 1:2] * d[:, 1] + a[:, 2:3] * d[:, 2]        # (C, M) cos(axis, d_j)
        sa = np.sqrt(np.maximum(1.0 - ca * ca, 0.0))
        ch, sh = np.cos(h)[:, None], np.sin(h)[:, None]
        hi = np.where(ca >= ch, 1.0, np.maximum(ca * ch + sa * sh, 0.0))    # max over the cone of n.d_j
        lo = np.maximum(ca * ch - sa * sh, 0.0)                              # min over the cone of n.d_j (>= 0)
        facing = hi > 0.0
        peak = pi * np.stack([np.where(facing, rad[:, k], 0.0).max(axis=1) for k in range(3)], axis=1)
        hw, lw = hi * w, lo * w
        ratio = pi * np.stack([(hw * rad[:, k]).sum(axis=1) for k in range(3)], axis=1) \
            / np.maximum(lw.sum(axis=1), 1e-300)[:, None]
        e_w = np.minimum(peak, ratio)
    e_s = np.zeros((C, 3))
    for sd, half, radiance in sun_caps:
        sd = np.asarray(sd, float) / max(np.linalg.norm(sd), 1e-300)
        worst = np.minimum(np.arccos(np.clip(a[:, 0] * sd[0] + a[:, 1] * sd[1] + a[:, 2] * sd[2], -1.0, 1.0)) + h, pi)
        e_s += cap_irradiance(np.cos(worst), half)[:, None] * np.maximum(np.asarray(radiance, float), 0.0)[None]
    tot = e_w + e_s
    share = np.where(tot > 0.0, e_w / np.where(tot > 0.0, tot, 1.0), 1.0).max(axis=1)
    return np.where(ok & np.isfinite(share), share, 1.0)         # NaN / inf light: no relaxation


class FacePlanes:
    """The plane of every triangle of a receiver (world): ``normal (T, 3)`` by winding (unnormalised, the side
    OpenGL calls front), ``offset (T,)`` = normal . first vertex, ``length (T,)`` |normal| and ``reach`` the
    largest |vertex| (for the tolerance of ``facing_clusters``). Static receivers keep theirs across frames."""

    __slots__ = ("normal", "offset", "length", "reach")

    def __init__(self, vertices, triangles):
        v = np.asarray(vertices, float)
        t = np.asarray(triangles, np.int64).reshape(-1, 3)
        v0 = np.take(v, t[:, 0], axis=0)
        self.normal = np.cross(np.take(v, t[:, 1], axis=0) - v0, np.take(v, t[:, 2], axis=0) - v0)
        self.offset = np.einsum("ij,ij->i", self.normal, v0)
        self.length = np.sqrt(np.einsum("ij,ij->i", self.normal, self.normal))
        self.reach = float(np.abs(v).max(initial=0.0)) * sqrt(3.0)


def facing_clusters(planes, clusters, eye=None, towards=None, rel_tol=1e-6, back=False):
    """``(C,) bool``: the camera is strictly on the front side of every triangle of the cluster (``FacePlanes``),
    so the rasteriser calls every one of its pixels front facing: perspective ``n . eye - offset > tol``,
    orthographic ``n . towards > tol`` (``towards`` unit, to the camera), ``tol = rel_tol |n| (|eye| + reach)``;
    degenerate triangles (no pixels) count as facing. ``back``: strictly on the back side of every triangle
    instead (every pixel back facing; the shader flips its normal). Without a camera: none."""
    C = len(clusters)
    if eye is None and towards is None:
        return np.zeros(C, bool)
    n = planes.normal
    if eye is not None:
        e = np.asarray(eye, float).reshape(3)
        side = n[:, 0] * e[0] + n[:, 1] * e[1] + n[:, 2] * e[2] - planes.offset
        tol = rel_tol * planes.length * (float(np.linalg.norm(e)) + planes.reach)
    else:
        d = np.asarray(towards, float).reshape(3)
        side = n[:, 0] * d[0] + n[:, 1] * d[1] + n[:, 2] * d[2]
        tol = rel_tol * planes.length
    bad = ((-side if back else side) <= tol) & (planes.length > 0.0)
    return np.bincount(clusters.triangle_cluster()[bad], minlength=C) == 0


def cluster_sides(planes, clusters, eye=None, towards=None):
    """``(front (C,) bool, back (C,) bool)`` of ``facing_clusters``: the clusters whose every triangle faces
    the camera, and those it sees only from behind (every pixel back facing). Without a camera: neither."""
    front = facing_clusters(planes, clusters, eye, towards)
    return front, facing_clusters(planes, clusters, eye, towards, back=True) & ~front


def front_clusters(exact, cull_back, n_clusters, facing=None):
    """``(C,) bool``: clusters all of whose drawn pixels face front with a normal inside the cluster's exact
    corner cone (``exact``; the shader flips a back face's normal, which would leave the cone): all of them
    when the receiver culls back faces, else those ``facing`` the camera this frame (``facing_clusters``)."""
    if not exact:
        return np.zeros(n_clusters, bool)
    if cull_back:
        return np.ones(n_clusters, bool)
    return np.zeros(n_clusters, bool) if facing is None else np.asarray(facing, bool)


def camera_side(view_matrix, projection_matrix):
    """``(eye (3,) or None, towards (3,) or None)``: the camera position (perspective) or the unit direction
    towards it (orthographic, ``proj[3] == (0, 0, 0, 1)``) for ``facing_clusters``."""
    inv = inv4(view_matrix)                    # (not LAPACK: small_linalg)
    proj = np.asarray(projection_matrix, np.float64)
    if abs(proj[3, 3] - 1.0) < 1e-9 and np.allclose(proj[3, :3], 0.0):
        return None, inv[:3, 2] / np.linalg.norm(inv[:3, 2])
    return inv[:3, 3], None


#: Largest angle (radians) a proxy node's extent may subtend from a cluster (``cull_frame(proxy_angle=)``):
#: measured on the 16-walker crowd (bench_viewport scene, GPU, frames 1/9/17, max over walker pixels of
#: |culled - unculled| / unoccluded): 4 deg 0.27%, 6 deg 0.44%, 8 deg 0.75% (22-34 spheres per walker pixel
#: at 8 deg, 32-60 at 6 deg, 232 without proxies); CPU reference: 12 deg already 1.15%.
DEFAULT_PROXY_ANGLE = np.radians(6.0)
#: Levels of the proxy tree per source object (1, 2, 4, 8 nodes).
DEFAULT_PROXY_LEVELS = 4


@dataclass
class SphereProxies:
    """A binary tree of merged spheres per source object (``sphere_proxies``), level by level.

    ``centres (G, 3)``, ``radii (G,)``, ``opacity (G,)``, ``extent (G,)`` (the largest ``|c_j - c_g| + r_j``
    over the members: the node's spheres lie in that ball), ``source (G,)`` the source label of each
    node; ``perm (S,)`` the spheres sorted by source and position along the source's principal axis;
    per level ``L``: nodes ``level_offsets[L]:level_offsets[L+1]``, their first entries in ``perm``
    ``starts[L]`` and their parents ``parents[L]`` (indices into level ``L-1``'s nodes, level 0: -1)."""

    centres: np.ndarray
    radii: np.ndarray
    opacity: np.ndarray
    extent: np.ndarray
    source: np.ndarray
    perm: np.ndarray
    level_offsets: np.ndarray
    starts: list
    parents: list

    def __len__(self):
        return len(self.radii)


def sphere_proxies(centres, radii, opacity, source, levels=DEFAULT_PROXY_LEVELS):
    """Merged proxy spheres of each source object's spheres, ``SphereProxies`` (vectorised).

    The spheres of one source (labels ``source (S,)``, e.g. the walker each belongs to) are ranked along
    the principal axis of their centres; node ``i`` of level ``L`` holds ranks ``k`` with
    ``floor(k 2^L / n) = i`` (nested halves). A node's sphere has the total ``o r^2`` of its members
    (their summed small-cap log-SH, which is linear in solid angle, seen from afar), opacity the largest
    member's and centre the ``o r^2``-weighted mean of theirs."""
    c = np.asarray(centres, float).reshape(-1, 3)
    r = np.asarray(radii, float).reshape(-1)
    o = np.clip(np.asarray(opacity, float).reshape(-1), 0.0, 1.0)
    S = len(r)
    labels, sid = np.unique(np.asarray(source).astype(str), return_inverse=True)
    sid = sid.reshape(-1)
    n_src = np.bincount(sid, minlength=len(labels))
    w = o * r * r
    mean = np.stack([np.bincount(sid, weights=c[:, k], minlength=len(labels)) for k in range(3)], 1)
    mean /= np.maximum(n_src, 1)[:, None]
    d = c - mean[sid]
    cov = np.zeros((len(labels), 3, 3))
    np.add.at(cov, sid, d[:, :, None] * d[:, None, :])
    axis = np.linalg.eigh(cov)[1][:, :, 2]                      # largest principal axis per source
    proj = np.einsum("sk,sk->s", d, axis[sid])
    perm = np.lexsort((proj, sid))
    rank = np.empty(S, np.int64)
    first = np.concatenate([[0], np.cumsum(n_src)[:-1]])
    rank[perm] = np.arange(S) - first[sid[perm]]
    cen, rad, opa, ext, src, starts, parents, offsets = [], [], [], [], [], [], [], [0]
    prev_key = None
    for L in range(int(levels)):
        node = (rank * (1 << L)) // np.maximum(n_src[sid], 1)
        key = sid * (1 << L) + node
        ukey, inv = np.unique(key, return_inverse=True)
        inv = inv.reshape(-1)
        G = len(ukey)
        wg = np.maximum(np.bincount(inv, weights=w, minlength=G), 1e-300)
        cg = np.stack([np.bincount(inv, weights=w * c[:, k], minlength=G) for k in range(3)], 1) / wg[:, None]
        og = np.zeros(G)
        np.maximum.at(og, inv, o)
        eg = np.zeros(G)
        np.maximum.at(eg, inv, np.linalg.norm(c - cg[inv], axis=1) + r)
        cen.append(cg)
        rad.append(np.sqrt(wg / np.maximum(og, 1e-300)))
        opa.append(og)
        ext.append(eg)
        src.append(labels[ukey >> L])
        starts.append(np.searchsorted(key[perm], ukey))          # key is sorted along perm
        if prev_key is None:
            parents.append(np.full(G, -1, np.int64))
        else:
            parent_key = (ukey >> L) * (1 << (L - 1)) + ((ukey & ((1 << L) - 1)) >> 1)
            parents.append(np.searchsorted(prev_key, parent_key))
        prev_key = ukey
        offsets.append(offsets[-1] + G)
    return SphereProxies(np.concatenate(cen), np.concatenate(rad), np.concatenate(opa), np.concatenate(ext),
                         np.concatenate(src).astype(object), perm, np.array(offsets), starts, parents)


def proxy_cut(proxies, cc, rho, replaceable, usable_count, angle, cones=None):
    """``(used (C, G) bool, replaced (C, S) bool)``: per cluster the coarsest proxy nodes that may stand
    for their members: the node's extent subtends at most ``angle`` from every point of the cluster ball
    (``(|C - c_g| - rho) tan(angle) >= extent_g``), every member is ``replaceable (C, S)`` (kept although
    beyond its influence distance, or not live) and at least two are ``usable_count`` (kept); a node
    whose ancestor is used is not. ``replaced`` marks the members of used nodes.

    ``cones`` ``(dirs (C, P, 3), half-angles (C, P))`` of the lights the shader occludes sphere by sphere
    (``light_cones``: local lights seen from each cluster ball, cap suns): a node whose cone from the
    cluster ball (its extent plus the parallax ``asin(rho / d)``) may overlap a light's cone is not used
    there, because the shader occludes such a light by the exact overlap of each sphere with the light's
    cap (a merged sphere would blur that sharp shadow)."""
    C, S = replaceable.shape
    used = np.zeros((C, len(proxies)), bool)
    replaced = np.zeros((C, S), bool)
    rows = np.flatnonzero(np.count_nonzero(usable_count, axis=1) >= 2)   # only these can use a node
    if rows.size == 0:
        return used, replaced
    if rows.size < C:
        u, r = proxy_cut(proxies, np.asarray(cc)[rows], np.asarray(rho)[rows], replaceable[rows],
                         usable_count[rows], angle, None if cones is None else (cones[0][rows], cones[1][rows]))
        used[rows], replaced[rows] = u, r
        return used, replaced
    pm = proxies.perm
    # members of a node are a contiguous run of the permuted columns: per-node sums from one running sum
    zero = np.zeros((C, 1), np.int32)
    bad = np.concatenate([zero, np.cumsum(~replaceable[:, pm], axis=1, dtype=np.int32)], axis=1)
    cnt = np.concatenate([zero, np.cumsum(usable_count[:, pm], axis=1, dtype=np.int32)], axis=1)
    used_levels = []
    replaced_sorted = np.zeros((C, S), bool)
    covered = None
    tan = np.tan(float(angle))
    light_dir, light_cone = (None, None) if cones is None else cones
    for L, st in enumerate(proxies.starts):
        a, b = proxies.level_offsets[L], proxies.level_offsets[L + 1]
        gv = proxies.centres[a:b][None] - cc[:, None]                                 # (C, G_L, 3)
        gd = np.sqrt(np.einsum("cgk,cgk->cg", gv, gv))
        gap = gd - rho[:, None]
        end = np.append(st[1:], S)
        ok = ((gap * tan >= proxies.extent[a:b][None]) & (bad[:, end] == bad[:, st])
              & (cnt[:, end] - cnt[:, st] >= 2))
        if light_dir is not None:
            cosang = np.einsum("cgk,cpk->cgp", gv / np.maximum(gd, 1e-12)[..., None], light_dir)
            sep = np.arccos(np.clip(cosang, -1.0, 1.0))
            reach = _cone_angle(proxies.extent[a:b][None], gd, rho)[..., None] + light_cone[:, None, :]
            ok &= ~np.any(sep <= reach, axis=2)
        if covered is not None:
            ok &= ~covered[:, proxies.parents[L]]
            covered = covered[:, proxies.parents[L]] | ok
        else:
            covered = ok.copy()
        used_levels.append(ok)
        lengths = np.diff(np.concatenate([st, [S]]))
        replaced_sorted |= np.repeat(ok, lengths, axis=1)
    replaced = np.zeros((C, S), bool)
    replaced[:, pm] = replaced_sorted
    return np.concatenate(used_levels, axis=1), replaced


#: Smallest angular radius the shader gives a point light's cap (``shader_source.defines``, SHD_MIN_CAP).
LIGHT_MIN_CAP = np.radians(0.5)


def light_cones(cc, rho, light_spheres=None, sun_cones=None):
    """``(dirs (C, P, 3), half-angles (C, P))``: the cones, seen from each cluster ball (centres ``cc (C, 3)``,
    radii ``rho (C,)``), of the lights the shader occludes by each sphere's exact cap overlap, or None:
    ``light_spheres (centres (P, 3), radii (P,))`` local lights (their cone contains the light from any
    point of the ball, ``_cone_angle``; at least ``LIGHT_MIN_CAP``) and ``sun_cones (dirs (L, 3), half-angles
    (L,))`` distant caps lit per pixel (the cap model's suns: the same from every point)."""
    cc = np.asarray(cc, float).reshape(-1, 3)
    dirs, halves = [], []
    if light_spheres is not None and len(light_spheres[1]):
        lv = np.asarray(light_spheres[0], float).reshape(-1, 3)[None] - cc[:, None]   # (C, P, 3)
        ld = np.linalg.norm(lv, axis=2)
        dirs.append(lv / np.maximum(ld, 1e-12)[..., None])
        halves.append(_cone_angle(np.asarray(light_spheres[1], float)[None], ld, rho, LIGHT_MIN_CAP))
    if sun_cones is not None and len(sun_cones[1]):
        sd = np.asarray(sun_cones[0], float).reshape(-1, 3)
        sd = sd / np.maximum(np.linalg.norm(sd, axis=1, keepdims=True), 1e-12)
        dirs.append(np.broadcast_to(sd[None], (len(cc),) + sd.shape))
        halves.append(np.broadcast_to(np.asarray(sun_cones[1], float).reshape(1, -1), (len(cc), len(sd))))
    if not dirs:
        return None
    return np.concatenate(dirs, axis=1), np.concatenate(halves, axis=1)


def _cone_angle(radius, dist, rho, min_angle=0.0):
    """Half-angle (radians) of a cone around the direction from a cluster centre to a ball (``radius``,
    ``dist`` away; ``rho (C,)`` broadcast along the first axis) that contains the ball seen from any
    point of the cluster ball: ``max(asin(radius / (dist - rho)), min_angle) + asin(rho / dist)`` (pi when
    they touch)."""
    rho = np.asarray(rho, float).reshape((-1,) + (1,) * (np.ndim(dist) - 1))
    gap = dist - rho
    size = np.maximum(np.arcsin(np.clip(radius / np.maximum(gap, 1e-12), 0.0, 1.0)), min_angle)
    par = np.arcsin(np.clip(rho / np.maximum(dist, 1e-12), 0.0, 1.0))
    return np.where(gap > radius, size + par, pi)


def horizon_classes(rho, axes, half, slab, v, sr):
    """``(below, above)`` ``(C, S)`` bool: the sphere lies entirely below / above the tangent plane of
    every point ``p`` of the cluster for every normal ``n`` of its cone (axis ``a``, half-angle ``b``).

    v ``(C, S, 3)`` cluster centre -> sphere centre; ``slab (C, 2)`` the min / max of ``(p - C) . a``
    over the cluster's vertices; rho the ball radius. With ``w = c - p``: ``w . a`` lies in
    ``[v.a - slab_max, v.a - slab_min]`` and ``|w_perp| <= |v_perp| + rho``, so
    ``h = w . n >= lo' - |w_perp| sin b`` (``lo' = lo cos b`` when lo >= 0, else lo) and symmetrically
    for the upper bound; above iff ``h_min >= r``, below iff ``h_max <= -r``. Cones of 90 degrees or
    more decide nothing.
    """
    va = np.einsum("csk,ck->cs", v, axes)
    perp = np.sqrt(np.maximum(np.einsum("csk,csk->cs", v, v) - va * va, 0.0)) + rho[:, None]
    cb, sb = np.cos(half)[:, None], np.sin(half)[:, None]
    lo = va - slab[:, 1:2]
    hi = va - slab[:, 0:1]
    h_min = np.where(lo >= 0.0, lo * cb, lo) - perp * sb
    h_max = np.where(hi <= 0.0, hi * cb, hi) + perp * sb
    ok = (half < pi / 2)[:, None]
    r = sr[None, :]
    return ok & (h_max <= -r), ok & (h_min >= r)


def planar_clip(v, sr, axes, slab, rho, pick):
    """``(ok (C, S) bool, centre (C, S, 3), radius (C, S))``: the sphere the shader's tangent-plane clip
    (``shader_source.shd_clip_sphere``, ``reference.clip_spheres``) makes of each picked straddling
    sphere on a planar cluster (normal ``axes``, plane ``(p - C) . a = slab``; centre relative to the
    cluster centre, like ``v (C, S, 3)``). With ``h`` the height of the sphere centre above the plane:
    centre ``c + (r - h) a / 2``, radius ``(r + h) / 2``; for ``h <= 0`` the shader also shrinks the
    radius by ``clamp((|p - foot| - d) / d, 0, 1)`` (``d`` the radius of the intersection circle), 1 at
    every point of the cluster when its ball stays ``2 d`` from the foot: only then is ``ok`` True."""
    C, S = pick.shape
    ok = np.zeros((C, S), bool)
    cen = np.zeros((C, S, 3))
    rad = np.zeros((C, S))
    pr, pc = np.nonzero(pick)
    if pr.size == 0:
        return ok, cen, rad
    a = axes[pr]
    vv = v[pr, pc]
    r = sr[pc]
    h = np.einsum("nk,nk->n", vv, a) - 0.5 * (slab[pr, 0] + slab[pr, 1])
    foot = vv - h[:, None] * a
    d = np.sqrt(np.maximum(r * r - h * h, 0.0))
    good = (np.abs(h) < r) & ((h > 0.0) | (np.linalg.norm(foot, axis=1) - rho[pr] >= 2.0 * d))
    ok[pr, pc] = good
    cen[pr, pc] = vv + (0.5 * (r - h))[:, None] * a
    rad[pr, pc] = 0.5 * (r + h)
    ok &= rad > 0.0
    return ok, cen, rad


def cull_frame(cluster_centres, cluster_radii, sphere_centres, sphere_radii, sphere_opacity,
               theta_min=DEFAULT_THETA_MIN, exclude=None, distant_sh=None, local_sh=None, order=4,
               fold=True, table=None, cone_axes=None, cone_half_angles=None, slabs=None,
               fold_max_half=None, fold_min_e0=0.0, exact_cones=False, planar_half=PLANAR_HALF,
               planar_thickness=PLANAR_THICKNESS, sphere_source=None, proxy_angle=None,
               proxy_levels=DEFAULT_PROXY_LEVELS, light_spheres=None, sun_cones=None, fold_share=None,
               log_fold=False, proxies=None):
    """Sphere lists of every cluster of every receiver in one ``(C, S)`` pass (``SphereLists``).

    cluster_centres ``(C, 3)``, cluster_radii ``(C,)`` (bounding balls, world, m); spheres ``(S, 3)``,
    ``(S,)``, opacity ``(S,)``; ``exclude (C, S)`` bool marks pairs the shader skips (a receiver's own
    spheres). A sphere is kept for a cluster when some point of the cluster ball is within its influence
    distance ``r / sin(theta_min)`` (its angular radius can reach theta_min there, ``within_influence``).

    Folding (``fold``, needs ``distant_sh``): the dropped ("far") spheres are not simply forgotten. Their
    log-SH seen from the cluster centre, ``f_far = sum_j log(1 - o_j cap(asin(r_j/d_j)))`` rotated to
    the sphere's direction (the table the shader uses), is exponentiated (HDE) to ``V_far`` and multiplied
    into the cluster's lighting: ``L_c = L + P_n((L + L_local(centre)) * (V_far - 1))`` with the projected
    triple product, where ``distant_sh (K', 3)`` is the world + suns and ``local_sh (C, K', 3)`` the point
    and area lights seen from each cluster centre (or None). The shader then integrates
    ``L_c V_static V_near H``; what remains of the culling error is the parallax of the far caps across
    the cluster (their direction and size change by about ``rho / d``) and the order of SH truncations.
    With the normal cones (``cone_axes (C, 3)``, ``cone_half_angles (C,)``, and ``slabs (C, 2)`` the
    extent of each cluster along its axis, ``ReceiverClusters.slabs``; default +-rho; see
    ``horizon_classes``) the
    shader's tangent-plane clipping is respected: spheres entirely below every tangent plane of the
    cluster are dropped (the shader skips them there), far spheres that straddle some tangent plane are
    kept (the shader clips them per pixel), and only far spheres entirely above are folded, and only on
    clusters whose normal cone is at most ``fold_max_half`` wide (default ``DEFAULT_FOLD_MAX_HALF``):
    on curved receivers (a body) the unoccluded value of the pixels facing down is a small difference of
    SH ringing terms, and the parallax of folded caps measured there reached 1.7% of it; the pixels'
    normals (custom split normals of imported bodies) can also leave the cone of the vertex and face
    normals (dropping "below" spheres measured 0.6% there). So curved clusters keep every sphere (the
    shader's own tangent-plane test skips the ones below at little cost). Without
    cones every far sphere is folded (right for flat, upward receivers like a floor).

    ``exact_cones`` (bool, or ``(C,)`` per cluster): the cones contain every normal the shader uses
    (``ReceiverClusters.corner_cones`` of the split normals): spheres below every tangent plane are then
    dropped on every cluster whose cone is narrower than 90 degrees (exact: the shader skips them at each of
    its pixels), not only on flat ones. ``fold_min_e0`` (fraction, needs ``distant_sh``): a cluster folds only where the
    unoccluded value at every sampled normal of its cone (``cone_e0_range``) is at least this fraction
    of the largest over all directions: on dim pixels (a body's underside, where the value is a small
    difference of SH ringing terms) the parallax of folded caps is large relative to the value, so those
    clusters keep their far spheres.
    Planar clusters (cone at most ``planar_half`` wide and slab at most ``planar_thickness`` thick, a
    floor): every pixel has the same tangent plane, so the shader clips a straddling sphere to the same
    smaller sphere at each of them (``planar_clip``); far straddlers are folded as that clipped sphere
    (a walker's feet in the floor no longer cost every floor cluster).
    Proxies (``proxy_angle`` radians and ``sphere_source (S,)`` labels, e.g. the walker each sphere is
    fitted to): far spheres that stay kept (straddling, or on curved clusters, where nothing is folded)
    are replaced per cluster by the coarsest merged spheres of their source (``sphere_proxies``,
    ``proxy_cut``) whose extent subtends at most ``proxy_angle`` from the cluster; the shader clips a
    proxy per pixel like any sphere. The result's ``kept`` then has ``S + G`` columns, the lists index
    spheres then proxy nodes, and ``proxies`` holds the nodes (low-poly bodies in a crowd, whose wide
    normal cones fold nothing, loop over ~32 instead of ~232 spheres). ``light_spheres`` ``(centres,
    radii)`` of the local lights (point lights, area lights' discs): a far sphere or a proxy node that may
    overlap a light's cap seen from the cluster is kept as it is (the shader occludes local lights by each
    sphere's exact cap overlap: folding or merging such spheres blurred a lamp's shadow by up to 65% of the
    unoccluded value on small body clusters next to a lamp, test_viewport_culling). ``sun_cones`` ``(dirs
    (L, 3) towards the suns, half-angles (L,))``: the cap model's suns, guarded the same way (the shader
    lights them as caps occluded sphere by sphere; ``distant_sh`` must then not contain them); each list
    then starts with the spheres that may overlap a sun's cap (``sun_reach``, the result's ``sun`` and
    ``sun_counts``): the shader's sun loop tests only those (a floor under a crowd: ~2 of ~21).
    ``fold_share (C,)`` (with folding and the light guard, ``fold_shares``): an upper bound of the share of
    each cluster's unoccluded value that comes from the light folded spheres can still occlude (the cap
    model's world when its suns and every lamp are guarded); the cluster's influence threshold becomes
    ``fold_threshold(theta_min, share)`` (a floor under a sun: the world is ~11% of the value, so spheres are
    folded from ~6.3 degrees instead of 3; spheres that may cover a sun or lamp stay kept by the guard).
    ``log_fold`` (with folding): curved clusters (the ones not folded into their lighting) take their far
    spheres out of the lists into ``pixel_log`` instead (the shader starts each pixel's log sum with it).
    Every output row depends only on its own cluster's inputs, so blocks of rows culled apart give the rows of
    one cull (``proxies``: the ``SphereProxies`` another block of the same spheres made, reused).
    ``lighting (C, K, 3)`` and ``far_log (C, K)`` are set on the result.
    """
    order = check_order(order)
    K = sh_count(order)
    cc = np.asarray(cluster_centres, float).reshape(-1, 3)
    rho = np.asarray(cluster_radii, float).reshape(-1)
    sc = np.asarray(sphere_centres, float).reshape(-1, 3)
    sr = np.asarray(sphere_radii, float).reshape(-1)
    so = np.clip(np.asarray(sphere_opacity, float).reshape(-1), 0.0, 1.0)
    C, S = len(cc), len(sc)
    if not (np.all(np.isfinite(cc)) and np.all(np.isfinite(rho)) and np.all(np.isfinite(sc))
            and np.all(np.isfinite(sr))):
        raise InvalidGeometryError("cluster or sphere data contains NaN or infinite values")
    if len(rho) != C or len(sr) != S or len(so) != S:
        raise InvalidGeometryError("cluster / sphere arrays have inconsistent lengths")
    s_min = sin_checked(theta_min)
    fold_max_half = DEFAULT_FOLD_MAX_HALF if fold_max_half is None else float(fold_max_half)
    live = np.broadcast_to(so[None, :] > 0.0, (C, S))
    if exclude is not None:
        live = live & ~np.asarray(exclude, bool).reshape(C, S)
    v = sc[None, :, :] - cc[:, None, :]                          # (C, S, 3)
    d = np.sqrt(np.einsum("csk,csk->cs", v, v))
    guarded = light_spheres is not None and len(light_spheres[1]) > 0 and fold and distant_sh is not None
    cones = light_cones(cc, rho, light_spheres, sun_cones) if (fold and distant_sh is not None) else None
    reach = np.full((C, 1), 1.0 / s_min)
    if fold_share is not None and cones is not None:   # the guard keeps what may cover a sun or lamp
        share = np.asarray(fold_share, float).reshape(-1)
        if len(share) != C or not np.all(np.isfinite(share)):
            raise InvalidGeometryError("fold_share needs one finite value per cluster")
        reach = 1.0 / np.sin(fold_threshold(theta_min, share))[:, None]
    kept = live & (d - rho[:, None] <= sr[None, :] * reach)
    far = live & ~kept
    beyond = far.copy()                  # beyond the influence distance (whatever happens to them below)
    clip = None
    logfar = None                        # (C, S) far spheres of curved clusters folded into the pixels' log
    if cone_axes is not None:
        axes = np.asarray(cone_axes, float).reshape(-1, 3)
        slab = (np.tile([-1.0, 1.0], (C, 1)) * rho[:, None] if slabs is None
                else np.asarray(slabs, float).reshape(-1, 2))
        below, above = horizon_classes(rho, axes, np.asarray(cone_half_angles, float).reshape(-1), slab, v, sr)
        half = np.asarray(cone_half_angles, float).reshape(-1)
        flat = half <= fold_max_half
        if fold_min_e0 > 0.0 and distant_sh is not None:
            # with the light guard only the distant light is folded: gate on its own unoccluded value
            rows = np.flatnonzero(flat)              # only the clusters narrow enough to fold at all
            if rows.size:
                loc = None if (guarded or local_sh is None) else np.asarray(local_sh)[rows]
                lo, hi = cone_e0_range(distant_sh, loc, axes[rows], half[rows], order)
                flat[rows] = np.all(lo >= float(fold_min_e0) * hi, axis=1)
        exact_rows = np.broadcast_to(np.asarray(exact_cones, bool).reshape(-1), (C,))
        if not exact_rows.all():             # (per cluster: its receiver's cones hold every normal, or not)
            below &= (flat | exact_rows)[:, None]
        above &= flat[:, None]
        kept &= ~below                       # the shader skips them at every pixel of the cluster: exact
        straddle = far & ~below & ~above
        if log_fold and fold and distant_sh is not None:
            # curved clusters: the far spheres' log-SH seen from the cluster centre starts each pixel's log
            # sum (``SphereLists.pixel_log``) instead of a folded lighting or a proxy per pixel
            logfar = straddle & ~flat[:, None]
            straddle &= ~logfar
        if fold and distant_sh is not None:  # planar clusters: the shader's clip is the same at each pixel
            planar = flat & (half <= planar_half) & (slab[:, 1] - slab[:, 0] <= planar_thickness)
            clip = planar_clip(v, sr, axes, slab, rho, straddle & planar[:, None])
            straddle &= ~clip[0]
        kept |= straddle                     # far but straddling some tangent plane (the shader clips
        far &= above                         # them) or on a curved cluster; folded: entirely above
        if clip is not None:
            far |= clip[0]                   # ... or straddling a planar cluster's one plane: clipped
    if proxy_angle is None or sphere_source is None or not S:
        proxies = None
    elif proxies is None:              # (given: another block of rows of this frame's cull made them)
        proxies = sphere_proxies(sc, sr, so, sphere_source, proxy_levels)
    if cones is not None:
        # the shader occludes a local light (or a cap sun) by each sphere's exact overlap with its cap: a
        # far sphere that may cover a light's cap from the cluster is kept, not smeared into the folded light
        fr, fc = np.nonzero(far if logfar is None else (far | logfar))
        shared = light_spheres is None or not len(light_spheres[1])     # suns only: the same cones everywhere
        if fr.size and proxies is not None:
            # a sphere can only meet a light's cone where its source's root ball (which holds it) can
            cand = _root_balls_meet(proxies, S, cc, rho, cones, shared)[fr, _root_of(proxies, S)[fc]]
            fr, fc = fr[cand], fc[cand]
        if fr.size:
            if shared:
                hit = _cones_meet(v[fr, fc], d[fr, fc], sr[fc], rho[fr], cones[0][0], cones[1][0])
            else:
                hit = _cones_meet(v[fr, fc], d[fr, fc], sr[fc], rho[fr], cones[0][fr], cones[1][fr])
            kept[fr[hit], fc[hit]] = True
            far[fr[hit], fc[hit]] = False
            if logfar is not None:
                logfar[fr[hit], fc[hit]] = False
    if proxies is not None:
        used, replaced = proxy_cut(proxies, cc, rho, (kept & beyond) | ~live, kept & beyond, proxy_angle,
                                   cones if cones is not None else light_cones(cc, rho, light_spheres, sun_cones))
        kept = np.concatenate([kept & ~replaced, used], axis=1)
    sun = None
    if sun_cones is not None and len(sun_cones[1]):
        ec, er = (sc, sr) if proxies is None else (np.concatenate([sc, proxies.centres]),
                                                   np.concatenate([sr, proxies.radii]))
        sun = sun_reach(cc, rho, kept, ec, er, sun_cones)
    flat, offsets = ordered_lists(kept, sun)
    zero = np.zeros(kept.shape)
    lists = SphereLists(flat, offsets, kept, zero, np.zeros(C), proxies=proxies, sun=sun)
    if not fold or distant_sh is None:
        return lists
    f_far = np.zeros((C, K))
    fr, fc = np.nonzero(far if logfar is None else (far | logfar))
    if fr.size:
        if table is None:
            from ..sh.tables import blocker_log_table
            table = blocker_log_table(order)
        vec = v[fr, fc]
        rad = sr[fc]
        if clip is not None and clip[0].any():
            # planar straddlers: the clipped sphere (centre c2, radius r2) the shader uses at every pixel
            sel = clip[0][fr, fc]
            vec = vec.copy()
            rad = rad.copy()
            vec[sel] = clip[1][fr[sel], fc[sel]]
            rad[sel] = clip[2][fr[sel], fc[sel]]
        dist = np.sqrt(np.einsum("nk,nk->n", vec, vec))
        alpha = np.arcsin(np.clip(rad / dist, 0.0, 1.0))
        # (K, n) rows: the rotated zonal log of each far pair, summed per cluster
        f = eval_basis_rows(vec / dist[:, None], order)
        zonal = np.asarray(table.lookup_rows(alpha, so[fc]), dtype=np.float64)         # (order, n)
        for l in range(order):
            f[l * l:(l + 1) * (l + 1)] *= zonal[l] * sqrt(4.0 * pi / (2 * l + 1))
        starts = np.flatnonzero(np.r_[True, fr[1:] != fr[:-1]])     # fr is sorted (row-major nonzero)
        f_far[fr[starts]] = np.add.reduceat(f, starts, axis=1).T
    if logfar is not None:
        curved = np.any(logfar, axis=1)
        lists.pixel_log = np.where(curved[:, None], f_far, 0.0)
        f_far = np.where(curved[:, None], 0.0, f_far)
    lists.far_log = f_far
    # with the light guard no folded sphere can overlap a local light's cap at any pixel of its cluster,
    # so the local lights are exactly unoccluded by them: fold them into the distant light only (folding
    # their SH as well spread each lamp's occlusion over its blurred order-n lobe)
    lists.lighting = fold_lighting(f_far, distant_sh, None if guarded else local_sh, order)
    return lists


_E0_CACHE = {}          # cone_e0_range results of recent inputs (a static floor under a steady light)


def cone_e0_range(distant_sh, local_sh, axes, half, order, rings=2, per_ring=8, n_sphere=64):
    """``(lo (C, 3), hi (C, 3))``: the smallest unoccluded value ``E0(n) = <L, H_n(n)>`` (RGB) over sampled
    normals of each cone (axis ``axes (C, 3)``, half-angle ``half (C,)``: the axis and ``rings`` rings of
    ``per_ring`` normals out to the half-angle, capped at pi) and the largest over ``n_sphere``
    directions of the whole sphere. ``distant_sh (K', 3)``, ``local_sh (C, K', 3)`` or None."""
    key = None
    if local_sh is None:        # same lighting and cones as a recent frame: the same answer
        key = (np.shape(distant_sh), np.asarray(distant_sh, float).tobytes(), np.asarray(axes, float).tobytes(),
               np.asarray(half, float).tobytes(), int(order), rings, per_ring, n_sphere)
        hit = _E0_CACHE.get(key)
        if hit is not None:
            return hit[0].copy(), hit[1].copy()
    lo, hi = _cone_e0_range(distant_sh, local_sh, axes, half, order, rings, per_ring, n_sphere)
    if key is not None:
        if len(_E0_CACHE) >= 8:
            _E0_CACHE.clear()
        _E0_CACHE[key] = (lo.copy(), hi.copy())
    return lo, hi


def _cone_e0_range(distant_sh, local_sh, axes, half, order, rings, per_ring, n_sphere):
    K = sh_count(order)
    axes = np.asarray(axes, float).reshape(-1, 3)
    C = len(axes)
    half = np.minimum(np.asarray(half, float).reshape(-1), pi)
    band = band_of_index(order)
    hz = np.sqrt(4.0 * pi / (2 * band + 1)) * clamped_cosine_zonal(order)[band]      # (K,)
    base = np.zeros((K, 3))
    src = np.asarray(distant_sh, float).reshape(-1, 3)
    base[:min(K, len(src))] = src[:K]
    # orthonormal frames around the axes
    helper = np.where(np.abs(axes[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(axes, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(axes, e1)
    phi = np.arange(per_ring) * (2.0 * pi / per_ring)
    frac = np.arange(1, rings + 1) / rings
    t = half[:, None, None] * frac[None, :, None]                                    # (C, R, 1)
    ring = (np.cos(t)[..., None] * axes[:, None, None]
            + np.sin(t)[..., None] * (np.cos(phi)[None, None, :, None] * e1[:, None, None]
                                      + np.sin(phi)[None, None, :, None] * e2[:, None, None]))
    normals = np.concatenate([axes[:, None], ring.reshape(C, -1, 3)], axis=1)       # (C, N, 3)
    y = eval_basis(normals.reshape(-1, 3), order).reshape(C, -1, K) * hz
    from ..sh.sampling import fibonacci_sphere
    ys = eval_basis(fibonacci_sphere(n_sphere), order) * hz                          # (M, K)
    lo = np.einsum("cnk,kh->cnh", y, base)
    hi = np.repeat((ys @ base).max(axis=0)[None], C, axis=0)
    if local_sh is not None:
        loc = np.zeros((C, K, 3))
        src = np.asarray(local_sh, float)
        k = min(K, src.shape[1])
        loc[:, :k] = src[:, :k, :3]
        lo = lo + np.einsum("cnk,ckh->cnh", y, loc)
        hi = np.einsum("mk,ckh->cmh", ys, base[None] + loc).max(axis=1)
    return lo.min(axis=1), hi


def fold_lighting(far_log, distant_sh, local_sh, order):
    """Per-cluster distant lighting ``(C, K, 3)`` with far spheres folded in (see ``cull_frame``).

    far_log ``(C, K)``; distant_sh ``(K', 3)`` RGB radiance SH (truncated / zero padded to ``order``);
    local_sh ``(C, K', 3)`` or None. Rows with no far sphere return ``distant_sh`` exactly.
    """
    from ..sh.logexp import exp_hde
    from ..sh.products import triple_product
    K = sh_count(order)
    f = np.asarray(far_log, float).reshape(-1, K)
    C = len(f)
    base = np.zeros((K, 3))
    src = np.asarray(distant_sh, float).reshape(-1, 3)
    base[:min(K, len(src))] = src[:K]
    out = np.repeat(base[None], C, axis=0)
    rows = np.flatnonzero(np.any(f != 0.0, axis=1))
    if rows.size == 0:
        return out
    v1 = exp_hde(f[rows])
    v1[:, 0] -= sqrt(4.0 * pi)                                     # V_far - 1
    total = np.repeat(base[None], rows.size, axis=0)
    if local_sh is not None:
        loc = np.asarray(local_sh, float)
        k = min(K, loc.shape[1])
        total[:, :k] += loc[rows, :k, :3]
    if not np.all(np.isfinite(total)):
        raise ValueError("lighting SH contains NaN or infinite values")
    for ch in range(3):
        out[rows, :, ch] += triple_product(v1, total[:, :, ch])
    return out
