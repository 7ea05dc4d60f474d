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
  Chunks bound the memory: ``chunk_vertices * 2R`` directions at a time; ``CHUNK_RAYS`` (2^17 traced
  rays, ~4 MB of ray data) keeps a chunk's arrays in cache and out of fresh pages (2^18 page-faulted:
  ~3x the generation CPU time).
* Origins and directions are gathered as 16-byte records (float32 x, y, z, pad), which numpy's
  ``take``/``repeat`` copy on fast paths, and handed to Embree as strided ``(N, 3)`` float32 views.
* The direction pool (:class:`DirectionPool`) depends only on (rays, order, seed): the operator builds
  it once per bake while Embree commits the scene on a worker; a scene not yet committed is committed on
  a worker by :meth:`VisibilityBake.steps`, which prepares the first chunks' rays meanwhile.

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
CHUNK_RAYS = 1 << 17
MIN_RAYS, MAX_RAYS = 4, 65536


def _records(xyz):
    """``(N, 3)`` float vectors as ``(N,)`` 16-byte records (float32 x, y, z, 0).

    numpy copies 16-byte items on its fast paths (``take``, ``repeat``: 2-10x faster than 12-byte rows);
    :func:`_xyz` turns records back into the ``(N, 3)`` float32 view (16-byte row stride) Embree reads.
    """
    padded = np.zeros((len(xyz), 4), dtype=np.float32)
    padded[:, :3] = xyz
    return padded.view(np.complex128).ravel()


def _xyz(records):
    """``(N, 3)`` float32 view of 16-byte records (no copy)."""
    return records.view(np.float32).reshape(-1, 4)[:, :3]


class DirectionPool:
    """The ``M`` rotated direction sets of one (rays, order, seed) and their pre-weighted SH basis.

    ``dirs (M, 2R, 3) float32``: set ``m`` = ``fibonacci_sphere(2R)`` turned by rotation ``m`` of
    ``random_rotations(M, default_rng(seed))``; ``basis (M, 2R, K) float32`` = ``Y(dirs) * 4 pi / 2R``.
    Independent of the geometry, so one pool serves every receiver of a bake (and may be built while
    the ray scene is).
    """

    def __init__(self, rays, order, seed=0, pool_size=POOL_SIZE):
        self.order = check_order(order)
        self.rays = int(rays)
        self.seed = int(seed)
        self.size = int(pool_size)
        self.n_dirs = 2 * self.rays  # full-sphere set size; about half lies above any tangent plane
        self.K = sh_count(self.order)
        base = fibonacci_sphere(self.n_dirs)
        rot = random_rotations(self.size, np.random.default_rng(self.seed))
        dirs = np.einsum("mij,nj->mni", rot, base)  # (M, 2R, 3)
        dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
        self.dirs = dirs.astype(np.float32)
        self.dirs_t = np.ascontiguousarray(self.dirs.transpose(0, 2, 1))  # (M, 3, 2R)
        self.records = _records(self.dirs.reshape(-1, 3))  # (M * 2R,) 16-byte records
        weight = 4.0 * pi / self.n_dirs
        basis = eval_basis(dirs.reshape(-1, 3), self.order) * weight  # one call for all sets
        self.basis = basis.reshape(self.size, self.n_dirs, self.K).astype(np.float32)  # (M, 2R, K)

    def matches(self, rays, order, seed, pool_size):
        return (self.rays, self.order, self.seed, self.size) == (int(rays), int(order), int(seed), int(pool_size))


class VisibilityBake:
    """One receiver's per-vertex SH visibility bake, run as a generator (:meth:`steps`) or at once (:meth:`run`).

    ``ray_scene``: a :class:`~.ray_engine.RayScene` in the same space as ``points (V,3)`` and unit
    ``normals (V,3)``; ``order``: SH order (``K = order**2``); ``rays``: rays traced per vertex (those
    above the tangent plane); ``seed``: seed of the rotation pool (same seed, same result); ``pool``: a
    :class:`DirectionPool` of the same rays/order/seed/size to reuse (built here if None).
    After :meth:`steps` finishes, :attr:`coeffs` holds ``(V, K) float32`` and :attr:`rays_traced`
    the total number of rays traced.
    """

    def __init__(self, ray_scene, points, normals, order, rays, seed=0, pool_size=POOL_SIZE,
                 chunk_rays=CHUNK_RAYS, pool=None):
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
        length = np.sqrt(np.einsum("ij,ij->i", n, n))
        valid = length > 0.5  # unit normals expected; zero ones come from zero-area faces only
        self.invalid_normals = int((~valid).sum())
        unit = n / np.where(valid, length, np.inf)[:, None]  # invalid rows -> 0
        self.scene = ray_scene
        self.n_vertices = p.shape[0]
        self.pool_size = int(pool_size)
        if pool is None or not pool.matches(self.rays, self.order, seed, self.pool_size):
            pool = DirectionPool(self.rays, self.order, seed, self.pool_size)
        self.pool = pool
        self.K = pool.K
        self.n_dirs = pool.n_dirs
        self.dirs, self.basis = pool.dirs, pool.basis
        m_count = self.pool_size
        rows = -(-self.n_vertices // m_count) * m_count
        # normals padded to whole groups of M (zero rows trace nothing), float32 for the dot products
        self._normals = np.zeros((rows, 3), dtype=np.float32)
        self._normals[:self.n_vertices] = unit
        self.normals = self._normals[:self.n_vertices]
        # ray origins p + n eps (float64, then float32 records for Embree)
        self._origins = _records(p + unit * ray_scene.ray_epsilon())
        self.origins = _xyz(self._origins)
        group = max(1, int(chunk_rays) // self.rays // self.pool_size)
        self.chunk_vertices = group * self.pool_size  # a multiple of M: chunks start at a set boundary
        self.coeffs = np.zeros((self.n_vertices, self.K), dtype=np.float32)
        self.rays_traced = 0
        #: CPU seconds of the worker threads per stage (diagnostics: ray generation and projection vs Embree)
        self.cpu_seconds = {"generate": 0.0, "trace": 0.0, "project": 0.0}
        self.finished = False

    # -- per-chunk kernels (run in worker threads) -----------------------------------------------
    def chunks(self):
        """``[(start, stop), ...]`` vertex ranges of the worker chunks (``start`` a multiple of M).

        ``chunk_vertices`` each, except towards the end, where a chunk takes a ``1 / (2 threads)`` share
        of what is left (rounded up to whole groups of M): the cores then finish at about the same time
        instead of one waiting for the other's last full chunk.
        """
        c, m_count, n = self.chunk_vertices, self.pool_size, self.n_vertices
        share = 2 * thread_count()
        out, start = [], 0
        while start < n:
            part = -(-(n - start) // share)                     # ceil(left / share) vertices
            size = min(c, -(-part // m_count) * m_count)        # ... rounded up to whole groups
            out.append((start, min(start + size, n)))
            start += size
        return out

    def chunk_rays(self, start, stop):
        """Rays of vertices ``start:stop``: ``(origins (N,3) f32, dirs (N,3) f32, traced (N,) int64, counts)``.

        Rays are ordered by vertex, then by set direction; ``traced`` are their flat indices into the
        chunk's ``(G*M, 2R)`` direction table (row = vertex - start, padded to a multiple of M);
        ``counts (stop - start,)`` the number of rays of each vertex. ``origins``/``dirs`` are float32
        views with a 16-byte row stride (Embree reads any stride; ``np.ascontiguousarray`` packs them).
        """
        m_count, nd = self.pool_size, self.n_dirs
        count = stop - start
        groups = -(-count // m_count)
        rows = groups * m_count
        nrm = self._normals[start:start + rows]
        # (G, M, 1, 3) @ (M, 3, 2R) -> (G, M, 1, 2R): row v holds dot(n_v, set (v mod M)), vertex-major
        dots = np.matmul(nrm.reshape(groups, m_count, 1, 3), self.pool.dirs_t)
        traced = np.flatnonzero(dots > 0.0)  # padded rows have zero normals: no rays
        # start is a multiple of M, so row r uses set r mod M and its flat index mod M*2R is the set entry
        period = m_count * nd
        entry = traced & (period - 1) if period & (period - 1) == 0 else traced % period
        dirs = np.take(self.pool.records, entry)
        # rays per row from the sorted flat indices (no second pass over the mask)
        counts = np.diff(np.searchsorted(traced, np.arange(0, (count + 1) * nd, nd)))
        origins = np.repeat(self._origins[start:stop], counts)
        return _xyz(origins), _xyz(dirs), traced, counts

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

    def _work(self, start, stop, rays=None):
        t0 = thread_time()
        origins, dirs, traced, counts = self.chunk_rays(start, stop) if rays is None else rays
        t1 = thread_time()
        hit = self.scene.occluded_batch(origins, dirs)
        t2 = thread_time()
        self.project_chunk(hit, traced, counts, start, stop)
        return stop - start, len(origins), (t1 - t0, t2 - t1, thread_time() - t2)

    def _collect(self, future, span=None, on_chunk=None):
        verts, traced, cpu = future.result()
        self.rays_traced += traced
        for key, seconds in zip(("generate", "trace", "project"), cpu):
            self.cpu_seconds[key] += seconds
        if on_chunk is not None:
            on_chunk(*span)
        return verts

    # -- drivers ----------------------------------------------------------------------------------
    def steps(self, on_chunk=None):
        """Generator: runs the chunks on the worker threads, yields the finished fraction in [0, 1].

        Closing the generator early (cancel) drops the pending chunks and waits for the running ones;
        :attr:`coeffs` is then incomplete and :attr:`finished` False. ``on_chunk(start, stop)`` is called on
        this thread as each chunk's ``coeffs[start:stop]`` is ready (in chunk order), while later chunks trace.
        """
        pool = thread_pool()
        in_flight = 2 * thread_count()
        pending, spans = deque(), deque()
        done = 0
        total = max(1, self.n_vertices)
        chunks = self.chunks()
        with single_threaded_blas():  # the workers already use every core
            try:
                ahead = []
                if chunks and not self.scene.committed:
                    # Embree builds its BVH on one worker without the GIL: prepare the first chunks'
                    # rays on this thread meanwhile (the other core would otherwise wait)
                    commit = pool.submit(self.scene.commit)
                    while not commit.done() and len(ahead) < min(in_flight, len(chunks)):
                        t0 = thread_time()
                        ahead.append(self.chunk_rays(*chunks[len(ahead)]))
                        self.cpu_seconds["generate"] += thread_time() - t0
                for i, (start, stop) in enumerate(chunks):
                    pending.append(pool.submit(self._work, start, stop, ahead[i] if i < len(ahead) else None))
                    spans.append((start, stop))
                    if i < len(ahead):
                        ahead[i] = None  # the worker holds it now
                    if len(pending) >= in_flight:
                        done += self._collect(pending.popleft(), spans.popleft(), on_chunk)
                        yield done / total
                while pending:
                    done += self._collect(pending.popleft(), spans.popleft(), on_chunk)
                    yield done / total
                self.finished = True
            finally:
                for fut in pending:
                    fut.cancel()
                wait(pending)

    def run(self, progress=None):
        """Run to the end; ``progress(fraction)`` may return True to cancel (raises :class:`CancelledError`)."""
        run_steps(self.steps(), progress)
        return self.coeffs


def run_steps(gen, progress=None):
    """Drive a bake's ``steps()`` generator to the end; ``progress(fraction)`` may return True to cancel
    (raises :class:`CancelledError`; the generator is closed either way)."""
    try:
        for frac in gen:
            if progress is not None and progress(frac):
                raise CancelledError("visibility bake cancelled")
    finally:
        gen.close()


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
