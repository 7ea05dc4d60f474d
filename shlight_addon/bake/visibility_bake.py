"""Per-vertex PRT visibility: the SH projection of V(w) (1 = ray escapes, 0 = blocked; no cosine).

Method (one definition, used by the operator, the tests and the benchmark):

* A pool of ``M`` (``POOL_SIZE``) full-sphere direction sets: set ``m`` is ``fibonacci_sphere(2 R)`` turned
  by a random rotation (``random_rotations(M, default_rng(seed))``), with its basis matrix
  ``Y_m (2R, K)`` pre-scaled by the quadrature weight ``4 pi / (2R)`` computed once.
* Vertex ``v`` uses set ``v mod M`` (a different rotation for neighbouring vertices: no banding).
  Only the directions above its tangent plane (``dot(d, n) > 0``, about ``R``) are traced; the others
  count as blocked. So ``rays`` is the number of rays actually traced per vertex (on average).
* Ray origins are ``p + n * ray_scene.ray_epsilon()`` (scene-size relative offset, no acne).
* Projection: ``coeffs_v = vis_v (2R,) @ Y_m`` done as one grouped matmul per chunk, with the hemisphere
  quadrature weight ``2 pi / n_v`` for the ``n_v`` directions traced at v (so an open hemisphere projects
  exactly, whatever the per-vertex count).
* Ray generation, Embree occlusion and projection run per chunk inside the shared worker threads
  (numpy and embreex release the GIL), so the stages of different chunks overlap on all cores.
  Chunks bound the memory: ``chunk_vertices * 2R`` directions at a time.

Shapes: points/normals ``(V, 3)`` in the ray scene's space (world for scene bakes, object space for
self bakes); result ``(V, order**2) float32`` in the SH convention of :mod:`..sh.basis`.
Vertices whose normal has no length (only zero-area faces around them) get all-zero coefficients
(fully blocked) and are counted in :attr:`VisibilityBake.invalid_normals`.
"""
from collections import deque
from concurrent.futures import wait
from math import pi
from time import thread_time

import numpy as np

from ..errors import CancelledError, InvalidGeometryError
from ..sh.basis import check_order, eval_basis, sh_count
from ..sh.sampling import fibonacci_sphere, random_rotations
from .ray_engine import single_threaded_blas, thread_count, thread_pool

#: number of randomly rotated direction sets shared by the vertices (vertex v uses set v mod POOL_SIZE)
POOL_SIZE = 64
#: target number of traced rays per worker chunk (memory per chunk ~ 60 bytes x this)
CHUNK_RAYS = 1 << 18
MIN_RAYS, MAX_RAYS = 4, 65536


class VisibilityBake:
    """One receiver's per-vertex SH visibility bake, run as a generator (:meth:`steps`) or at once (:meth:`run`).

    ``ray_scene``: a :class:`~.ray_engine.RayScene` in the same space as ``points (V,3)`` and unit
    ``normals (V,3)``; ``order``: SH order (``K = order**2``); ``rays``: rays traced per vertex (those
    above the tangent plane); ``seed``: seed of the rotation pool (same seed, same result).
    After :meth:`steps` finishes, :attr:`coeffs` holds ``(V, K) float32`` and :attr:`rays_traced`
    the total number of rays traced.
    """

    def __init__(self, ray_scene, points, normals, order, rays, seed=0, pool_size=POOL_SIZE,
                 chunk_rays=CHUNK_RAYS):
        self.order = check_order(order)
        if int(rays) != rays or not (MIN_RAYS <= rays <= MAX_RAYS):
            raise ValueError("rays per vertex must be an integer in [%d, %d], got %r" % (MIN_RAYS, MAX_RAYS, rays))
        self.rays = int(rays)
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        if p.shape != n.shape:
            raise InvalidGeometryError("points %s and normals %s differ in shape" % (p.shape, n.shape))
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(n))):
            bad = int((~(np.isfinite(p).all(1) & np.isfinite(n).all(1))).sum())
            raise InvalidGeometryError("%d vertices have NaN or infinite positions or normals" % bad)
        length = np.linalg.norm(n, axis=1)
        valid = length > 0.5  # unit normals expected; zero ones come from zero-area faces only
        self.invalid_normals = int((~valid).sum())
        unit = np.zeros_like(n)
        unit[valid] = n[valid] / length[valid, None]
        self.scene = ray_scene
        self.n_vertices = p.shape[0]
        self.pool_size = int(pool_size)
        self.K = sh_count(self.order)
        self.n_dirs = 2 * self.rays  # full-sphere set size; about half lies above any tangent plane
        # float32 for Embree; the offset origin is computed in float64 first
        self.normals = unit.astype(np.float32)
        self.origins = (p + unit * ray_scene.ray_epsilon()).astype(np.float32)
        rng = np.random.default_rng(seed)
        base = fibonacci_sphere(self.n_dirs)
        rot = random_rotations(self.pool_size, rng)
        dirs = np.einsum("mij,nj->mni", rot, base)  # (M, 2R, 3)
        dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
        self.dirs = dirs.astype(np.float32)
        self._dirs_t = np.ascontiguousarray(self.dirs.transpose(0, 2, 1))  # (M, 3, 2R)
        # the same table as 12-byte records: one fast np.take per chunk instead of fancy row indexing
        self._dirs_rows = self.dirs.reshape(-1, 3).view(np.dtype((np.void, 12))).ravel()
        weight = 4.0 * pi / self.n_dirs
        basis = eval_basis(dirs.reshape(-1, 3), self.order) * weight  # one call for all sets
        self.basis = basis.reshape(self.pool_size, self.n_dirs, self.K).astype(np.float32)  # (M, 2R, K)
        group = max(1, int(chunk_rays) // self.rays // self.pool_size)
        self.chunk_vertices = group * self.pool_size  # a multiple of M: chunks start at a set boundary
        self.coeffs = np.zeros((self.n_vertices, self.K), dtype=np.float32)
        self.rays_traced = 0
        #: CPU seconds of the worker threads per stage (diagnostics: ray generation and projection vs Embree)
        self.cpu_seconds = {"generate": 0.0, "trace": 0.0, "project": 0.0}
        self.finished = False

    # -- per-chunk kernels (run in worker threads) -----------------------------------------------
    def chunks(self):
        """``[(start, stop), ...]`` vertex ranges of the worker chunks (``start`` a multiple of M)."""
        c = self.chunk_vertices
        return [(s, min(s + c, self.n_vertices)) for s in range(0, self.n_vertices, c)]

    def chunk_rays(self, start, stop):
        """Rays of vertices ``start:stop``: ``(origins (N,3) f32, dirs (N,3) f32, traced (N,) int64, counts)``.

        Rays are ordered by vertex, then by set direction; ``traced`` are their flat indices into the
        chunk's ``(G*M, 2R)`` direction table (row = vertex - start, padded to a multiple of M);
        ``counts (stop - start,)`` the number of rays of each vertex.
        """
        m_count, nd = self.pool_size, self.n_dirs
        count = stop - start
        groups = -(-count // m_count)
        nrm = np.zeros((groups * m_count, 3), dtype=np.float32)
        nrm[:count] = self.normals[start:stop]
        # (G, M, 1, 3) @ (M, 3, 2R) -> (G, M, 1, 2R): row v holds dot(n_v, set (v mod M)), vertex-major
        dots = np.matmul(nrm.reshape(groups, m_count, 1, 3), self._dirs_t)
        above = (dots[:, :, 0, :] > 0.0).reshape(groups * m_count, nd)
        traced = np.flatnonzero(above)
        # start is a multiple of M, so row r uses set r mod M and its flat index mod M*2R is the set entry
        period = m_count * nd
        entry = traced & (period - 1) if period & (period - 1) == 0 else traced % period
        dirs = np.take(self._dirs_rows, entry).view(np.float32).reshape(-1, 3)
        counts = np.count_nonzero(above[:count], axis=1)
        origins = np.repeat(self.origins[start:stop], counts, axis=0)
        return origins, dirs, traced, counts

    def project_chunk(self, hit, traced, counts, start, stop):
        """Project ``hit (N,) bool`` (True = blocked, :meth:`chunk_rays` order) into ``coeffs[start:stop]``."""
        m_count, nd = self.pool_size, self.n_dirs
        groups = -(-(stop - start) // m_count)
        rows = groups * m_count
        blocked = np.ones(rows * nd, dtype=bool)  # untraced (below the tangent plane) counts as blocked
        blocked[traced] = hit
        vis = (~blocked).view(np.uint8).astype(np.float32)
        # (M, G, 2R) @ (M, 2R, K) -> (M, G, K), back to vertex order (G, M, K)
        proj = np.matmul(vis.reshape(groups, m_count, nd).transpose(1, 0, 2), self.basis)
        proj = proj.transpose(1, 0, 2).reshape(rows, self.K)[:stop - start]
        # hemisphere quadrature: the n traced directions weigh 2 pi / n each (basis holds 4 pi / 2R)
        scale = np.divide(float(self.rays), counts, out=np.zeros(len(counts)), where=counts > 0)
        self.coeffs[start:stop] = proj * scale[:, None].astype(np.float32)

    def _work(self, start, stop):
        t0 = thread_time()
        origins, dirs, traced, counts = self.chunk_rays(start, stop)
        t1 = thread_time()
        hit = self.scene.occluded_batch(origins, dirs)
        t2 = thread_time()
        self.project_chunk(hit, traced, counts, start, stop)
        return stop - start, len(origins), (t1 - t0, t2 - t1, thread_time() - t2)

    def _collect(self, future):
        verts, traced, cpu = future.result()
        self.rays_traced += traced
        for key, seconds in zip(("generate", "trace", "project"), cpu):
            self.cpu_seconds[key] += seconds
        return verts

    # -- drivers ----------------------------------------------------------------------------------
    def steps(self):
        """Generator: runs the chunks on the worker threads, yields the finished fraction in [0, 1].

        Closing the generator early (cancel) drops the pending chunks and waits for the running ones;
        :attr:`coeffs` is then incomplete and :attr:`finished` False.
        """
        pool = thread_pool()
        in_flight = 2 * thread_count()
        pending = deque()
        done = 0
        total = max(1, self.n_vertices)
        with single_threaded_blas():  # the workers already use every core
            try:
                for start, stop in self.chunks():
                    pending.append(pool.submit(self._work, start, stop))
                    if len(pending) >= in_flight:
                        done += self._collect(pending.popleft())
                        yield done / total
                while pending:
                    done += self._collect(pending.popleft())
                    yield done / total
                self.finished = True
            finally:
                for fut in pending:
                    fut.cancel()
                wait(pending)

    def run(self, progress=None):
        """Run to the end; ``progress(fraction)`` may return True to cancel (raises :class:`CancelledError`)."""
        gen = self.steps()
        try:
            for frac in gen:
                if progress is not None and progress(frac):
                    raise CancelledError("visibility bake cancelled")
        finally:
            gen.close()
        return self.coeffs


def bake_vertex_visibility(ray_scene, points, normals, order, rays, seed=0, progress=None):
    """SH visibility of every vertex: ``(V, order**2) float32`` (1 escape, 0 hit, no cosine).

    ``points``/``normals`` ``(V, 3)`` in the ray scene's space; directions below a vertex's tangent plane
    count as blocked; ``rays`` rays are traced per vertex. ``progress(fraction) -> bool`` may cancel.
    See :class:`VisibilityBake` for the method (and the generator form used by jobs).
    """
    return VisibilityBake(ray_scene, points, normals, order, rays, seed).run(progress)


def snap_to_surface(ray_scene, points, normals, max_distance):
    """Move points onto a surface along their normal line: for original vertices of a mesh whose modifiers
    (subdivision) changed the vertex count, onto the evaluated surface.

    ``points``/``normals (V, 3)``, ``max_distance (V,)`` or scalar (same units). Casts along ``+n`` and
    ``-n`` (via :meth:`RayScene.intersect`) and takes the nearer hit within ``max_distance``.
    Returns ``(snapped (V, 3) float64, moved (V,) bool)``; points without a hit stay where they were.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    limit = np.broadcast_to(np.asarray(max_distance, dtype=np.float64), (p.shape[0],))
    _, t_up, _ = ray_scene.intersect(p, n)
    _, t_down, _ = ray_scene.intersect(p, -n)
    use_up = t_up <= t_down
    t = np.where(use_up, t_up, t_down)
    moved = np.isfinite(t) & (t <= limit) & (np.linalg.norm(n, axis=1) > 0.5)
    signed = np.where(moved, np.where(use_up, t, -t), 0.0)
    snapped = p + n * signed[:, None]
    return snapped, moved
