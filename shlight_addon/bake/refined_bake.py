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

Execution (what runs where; it changes no ray): the vertices' :class:`.two_sided.TwoSidedBake` is driven on a
thread of its own while the caller's thread drives the first level (both feed the one ray-worker queue), and
every level chunk's buried-side test is a ray-worker task (:mod:`.validity_rays`).

Pure numpy + embreex (no bpy); :meth:`RefinedTwoSidedBake.steps` yields the fraction done, like
:class:`.two_sided.TwoSidedBake`, so a job shows progress and Esc closes it.
"""
import threading
from concurrent.futures import wait
from math import pi

import numpy as np

from ..sh.sampling import hemisphere_local
from .refine import RefineOptions, first_points, refine_steps
from .ray_engine import thread_pool
from .two_sided import (BACKFACE_THRESHOLD, CONTACT_FRACTION, CONTACT_SHARE, SCREEN_VISIBLE, VALIDITY_RAYS,
                        TwoSidedBake, mesh_edges, vertex_axes)
from .validity_rays import side_fractions
from .visibility_bake import POOL_SIZE, VisibilityBake


class _Background:
    """Drive a bake generator to its end on a thread of its own, so that its work between tracing (a
    :class:`.two_sided.TwoSidedBake`'s buried-side test and fit, which do not yield) runs while the caller's
    bake keeps the worker queue full. ``frac``: the fraction it last yielded. :meth:`close` stops it at its
    next step (the generator is closed there, cancelling its pending chunks) and waits; an exception it
    raised is re-raised by :meth:`result`."""

    def __init__(self, gen):
        self.gen, self.frac, self.error = gen, 0.0, None
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="shlight-refine-base", daemon=True)
        self.thread.start()

    def _run(self):
        try:
            for frac in self.gen:
                self.frac = frac
                if self._stop.is_set():
                    break
        except BaseException as exc:        # handed to the caller's thread by result()
            self.error = exc
        finally:
            self.gen.close()

    def running(self):
        return self.thread.is_alive()

    def close(self):
        self._stop.set()
        self.thread.join()

    def result(self):
        self.thread.join()
        if self.error is not None:
            raise self.error


def _alongside(gen, background):
    """Step ``gen`` (None: nothing) on this thread while ``background`` (:class:`_Background`) runs; yields the
    mean fraction of the two until both are done (waiting in 50 ms steps, so that a caller can still cancel).
    Closing stops both."""
    try:
        done = 0.0 if gen is not None else None
        if gen is not None:
            for done in gen:
                yield 0.5 * (done + background.frac)
            done = 1.0
        while background.running():
            background.thread.join(0.05)
            yield background.frac if done is None else 0.5 * (1.0 + background.frac)
    finally:
        if gen is not None:
            gen.close()
        background.close()
    background.result()


class _LevelBake:
    """Both sides of one level's new points in one visibility pipeline (rows ``0..n-1`` the side around the axis,
    ``offset..offset+n-1`` the other), with the buried-side test of each finished chunk's screened sides
    (:func:`.two_sided.side_validity`'s test, the :class:`.two_sided.TwoSidedBake` screen ``DC < SCREEN_VISIBLE``)
    one ray-worker task per chunk while later chunks trace: no wait between the sides, nor between tracing and
    the test.
    After :meth:`steps`: ``front``/``back (n, K)``, ``front_ok``/``back_ok (n,)``, ``rays_traced``,
    ``validity_traced``, ``finished``."""

    def __init__(self, owner, points, axes, contact_reach=None):
        self.owner = owner
        self.points = np.asarray(points, np.float64)
        self.axes = np.asarray(axes, np.float64)
        n = len(self.points)
        # the other side's rows start at a multiple of the pool size, so both sides of a point use one direction
        # set (split by the axis, as TwoSidedBake's sides do); the rows between have no normal and trace nothing
        size = owner.pool.size if owner.pool is not None else POOL_SIZE
        self.offset = -(-n // size) * size
        gap = np.zeros((self.offset - n, 3))
        self.vis = VisibilityBake(owner.scene, np.vstack([self.points, gap, self.points]),
                                  np.vstack([self.axes, gap, -self.axes]), owner.order, owner.rays, owner.seed,
                                  pool=owner.pool)
        self.ok = np.ones(self.offset + n, bool)
        #: (n,) near-hit distance of the contact test (None: buried sides only); ``contact (2, n)`` after the run
        self.reach = None if contact_reach is None else np.asarray(contact_reach, np.float64).reshape(n)
        self.near = np.zeros(self.offset + n, bool)
        self.contact = None
        self.rays_traced = self.validity_traced = 0
        self.front = self.back = self.front_ok = self.back_ok = None
        self.finished = False

    def _test(self, rows):
        """The buried-side (and contact) test of ``rows``, on a ray worker: what :func:`.two_sided.side_validity`
        does for these sides alone (the twist of each side's directions by its place among ``rows``)."""
        sign = np.where(rows < self.offset, 1.0, -1.0)[:, None]
        idx = np.where(rows < self.offset, rows, rows - self.offset)
        axes = sign * self.axes[idx]
        reach = None if self.reach is None else self.reach[idx]
        back, close = side_fractions(self.owner.scene, self.points[idx], axes, np.arange(len(rows)), 1.0,
                                     self.owner.validity_local, self.owner.closed_faces, reach)
        ok = (back <= BACKFACE_THRESHOLD) & (np.linalg.norm(axes, axis=1) > 0.5)
        near = close > CONTACT_SHARE if reach is not None else np.zeros(len(rows), bool)
        return rows, ok, near

    def steps(self):
        jobs = []

        def screen(start, stop):
            dc = self.vis.coeffs[start:stop, 0] / np.sqrt(pi)
            rows = start + np.flatnonzero(dc < SCREEN_VISIBLE)
            rows = rows[(rows < len(self.points)) | (rows >= self.offset)]     # not the gap
            if len(rows):
                self.validity_traced += len(rows) * VALIDITY_RAYS
                jobs.append(thread_pool().submit(self._test, rows))

        gen = self.vis.steps(on_chunk=screen)
        try:
            for frac in gen:
                yield 0.95 * frac
        finally:
            gen.close()
            if not self.vis.finished:
                for job in jobs:
                    job.cancel()
            wait(jobs)
        if not self.vis.finished:
            return
        for job in jobs:
            rows, ok, near = job.result()
            self.ok[rows] = ok
            self.near[rows] = near & ok
        n, o = len(self.points), self.offset
        c = self.vis.coeffs
        self.front, self.back = c[:n], c[o:]
        self.front_ok, self.back_ok = self.ok[:n], self.ok[o:]
        if self.reach is not None:
            self.contact = np.stack([self.near[:n], self.near[o:]])
        self.rays_traced = self.vis.rays_traced
        self.finished = True
        yield 1.0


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
                 options=RefineOptions(), seeds=None):
        self.scene = ray_scene
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self.normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        self.triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        self.order, self.rays, self.seed, self.pool, self.closed = int(order), int(rays), int(seed), pool, closed
        self.options = options
        #: the buried-side test's directions about +Z, and ``closed`` over the ray scene's Embree faces
        self.validity_local = hemisphere_local(VALIDITY_RAYS)
        self.closed_faces = None if closed is None else np.asarray(closed, bool)[ray_scene.face_index]
        #: (V,) bool or None: refine only from these vertices' edges (``refine.refine_steps``' seeds: contacts)
        self.seeds = None if seeds is None else np.asarray(seeds, bool).reshape(len(self.points))
        self.result = self.front = self.back = self.axes = None
        self.rays_traced = 0
        self.first_hit_traced = 0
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
        self.pool = base.sides[0].pool          # the levels reuse the direction pool
        share = 0.35            # of the progress bar: the input vertices and the first level's points
        # the first level's points (every long edge's midpoint) do not depend on the vertices' bake: they are
        # traced alongside it, in the same worker queue, so neither waits for the other's last chunks
        first = first_points(self.points, axes, self.triangles, self.options, self.seeds)
        # a new point at a contact (a wall's edge just under the floor, behind a trim plate) would put its point
        # value on both halves of its edge: it takes its ends' mean, as a buried one does
        reach = CONTACT_FRACTION * self.options.min_edge
        early = (_LevelBake(self, *first, contact_reach=np.full(len(first[0]), reach)) if len(first[0]) else None)
        # the vertices' bake on a thread of its own: its buried-side test and fit run while the first level traces
        for frac in _alongside(early.steps() if early is not None else None, _Background(base.steps())):
            yield share * frac
        if not base.finished or (early is not None and not early.finished):
            return
        self.rays_traced = base.rays_traced
        self.first_hit_traced = base.validity_traced
        self.fit_points = base.fit_points
        self.invalid_normals = base.invalid_normals
        found = int((~base.front_ok).sum() + (~base.back_ok).sum())
        fixed = int(base.filled.sum() + base.moved.sum())
        k = base.K
        refine = refine_steps(self.points, axes, self.triangles, np.hstack([base.front, base.back]),
                              self.options, with_ends=True, seeds=self.seeds)
        levels = max(1, int(self.options.max_levels))
        try:
            request = next(refine)
            while True:
                level, pts, nrm, end_mean = request
                if early is not None and np.array_equal(pts, early.points) and np.array_equal(nrm, early.axes):
                    mid, early = early, None        # baked already, alongside the vertices
                else:
                    mid = _LevelBake(self, pts, nrm, contact_reach=np.full(len(pts), reach))
                    gen = mid.steps()
                    try:
                        for frac in gen:
                            yield share + (1.0 - share) * min(1.0, (level + frac) / levels)
                    finally:
                        gen.close()
                    if not mid.finished:
                        return
                self.rays_traced += mid.rays_traced
                self.first_hit_traced += mid.validity_traced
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
