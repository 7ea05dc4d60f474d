"""Two-sided PRT bake of a refined copy: :mod:`.two_sided` at a mesh's (corner-split) vertices, then
:func:`.refine.refine_steps` adding vertices where that bake varies inside faces, each level's new points
baked by the same two-sided code path.

* The refinement's error measure sees both sides: it runs on ``front | back`` (``(V, 2K)``), so a shadow on
  either side of a face splits it (``RefineOptions.open_norm`` stays one side's open norm: an error on one
  side counts in full).
* Axes of new points: the unit mean of their edge ends' axes (the refinement's "normals").
* Buried sides: the vertices of the input mesh get :class:`.two_sided.TwoSidedBake`'s full handling (moved to
  the visible surface or filled along the mesh edges); a new point's side found buried takes the mean of its
  edge ends' same side (the fill rule over its two neighbours).

Pure numpy + embreex (no bpy); :meth:`RefinedTwoSidedBake.steps` yields the fraction done, like
:class:`.two_sided.TwoSidedBake`, so a job shows progress and Esc closes it.
"""
import numpy as np

from .refine import RefineOptions, refine_steps
from .two_sided import CONTACT_FRACTION, TwoSidedBake, mesh_edges, vertex_axes


def forced_split_estimate(points, triangles, max_edge):
    """``(vertices, triangles)`` after splitting every edge longer than ``max_edge`` uniformly into pieces of at
    most ``max_edge`` (the cost before any tolerance split: an estimate shown before baking)."""
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if not len(t):
        return len(p), 0
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    e.sort(axis=1)
    key = np.unique(e[:, 0] * (len(p) + 1) + e[:, 1])
    a, b = key // (len(p) + 1), key % (len(p) + 1)
    length = np.linalg.norm(p[a] - p[b], axis=1)
    # pieces per edge: the smallest power of two (each level halves) that brings the edge to max_edge
    pieces = np.ones(len(length))
    big = length > max_edge
    pieces[big] = 2.0 ** np.ceil(np.log2(length[big] / max_edge))
    # per triangle: split uniformly by the largest piece count of its edges (k^2 triangles, interior vertices)
    tri_keys = np.sort(np.stack([t, np.roll(t, -1, axis=1)], axis=2), axis=2)
    tk = tri_keys[:, :, 0] * (len(p) + 1) + tri_keys[:, :, 1]
    k = pieces[np.searchsorted(key, tk)].max(axis=1)
    edge_vertices = float((pieces - 1.0).sum())
    interior = float(((k - 1.0) * (k - 2.0) / 2.0).clip(min=0.0).sum())
    return int(len(p) + edge_vertices + interior), int((k * k).sum())


class RefinedTwoSidedBake:
    """Bake ``points``/``normals (V, 3)`` over ``triangles (T, 3)`` two-sided, then refine.

    After :meth:`steps`: ``result`` (:class:`.refine.RefinedMesh`, its ``coeffs`` ``front | back``), ``front``,
    ``back (V', K)``, ``axes (V', 3)``, ``rays_traced``, ``buried`` (sides found buried, of which filled or
    moved), ``invalid_normals``, ``finished``.
    """

    def __init__(self, ray_scene, points, normals, triangles, order, rays, seed=0, pool=None, closed=None,
                 options=RefineOptions()):
        self.scene = ray_scene
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self.normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        self.triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        self.order, self.rays, self.seed, self.pool, self.closed = int(order), int(rays), int(seed), pool, closed
        self.options = options
        self.result = self.front = self.back = self.axes = None
        self.rays_traced = 0
        self.fit_points = 0
        self.buried = (0, 0)
        self.invalid_normals = 0
        self.finished = False

    def _side_bake(self, points, axes, edges=None, inside=None, contact_reach=None):
        return TwoSidedBake(self.scene, points, axes, self.order, self.rays, self.seed, edges=edges,
                            pool=self.pool, closed=self.closed, inside=inside, contact_reach=contact_reach)

    def steps(self):
        axes, inside = vertex_axes(self.points, self.triangles, self.normals, with_inside=True)
        base = self._side_bake(self.points, axes, mesh_edges(self.triangles, len(self.points)), inside)
        share = 0.35            # of the progress bar: the input vertices (the levels share the rest)
        gen = base.steps()
        try:
            for frac in gen:
                yield share * frac
        finally:
            gen.close()
        if not base.finished:
            return
        self.rays_traced = base.rays_traced
        self.fit_points = base.fit_points
        self.invalid_normals = base.invalid_normals
        found = int((~base.front_ok).sum() + (~base.back_ok).sum())
        fixed = int(base.filled.sum() + base.moved.sum())
        k = base.K
        refine = refine_steps(self.points, axes, self.triangles, np.hstack([base.front, base.back]),
                              self.options, with_ends=True)
        levels = max(1, int(self.options.max_levels))
        try:
            request = next(refine)
            while True:
                level, pts, nrm, end_mean = request
                # a new point at a contact (a wall's edge just under the floor, behind a trim plate) would put
                # its point value on both halves of its edge: it takes its ends' mean, as a buried one does
                reach = np.full(len(pts), CONTACT_FRACTION * self.options.min_edge)
                mid = self._side_bake(pts, nrm, contact_reach=reach)
                gen = mid.steps()
                try:
                    for frac in gen:
                        yield share + (1.0 - share) * min(1.0, (level + frac) / levels)
                finally:
                    gen.close()
                if not mid.finished:
                    return
                self.rays_traced += mid.rays_traced
                front, back = mid.front.astype(np.float64), mid.back.astype(np.float64)
                bad_f, bad_b = ~mid.front_ok, ~mid.back_ok
                found += int(bad_f.sum() + bad_b.sum())
                fixed += int(bad_f.sum() + bad_b.sum())
                if mid.contact is not None:
                    bad_f, bad_b = bad_f | mid.contact[0], bad_b | mid.contact[1]
                front[bad_f] = end_mean[bad_f, :k]
                back[bad_b] = end_mean[bad_b, k:]
                request = refine.send(np.hstack([front, back]))
        except StopIteration as stop:
            self.result = stop.value
        finally:
            refine.close()
        r = self.result
        self.front = np.ascontiguousarray(r.coeffs[:, :k], np.float32)
        self.back = np.ascontiguousarray(r.coeffs[:, k:], np.float32)
        self.axes = r.normals
        self.buried = (found, fixed)
        self.finished = True
        yield 1.0
