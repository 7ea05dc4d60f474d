"""Irradiance-volume probes: grids of full-sphere SH visibility, baked with the shared ray engine.

A volume is a box: ``matrix (4, 4)`` maps the box ``[-1, 1]^3`` (a Blender cube empty of display size 1)
to world space. Probes sit on the cell corners, ``resolution = (nx, ny, nz)`` per axis (each >= 2),
first and last on the box faces; array index ``[i, j, k]`` follows the box x, y, z axes.

Each probe holds the SH projection of its visibility V(w) (1 = the ray escapes, 0 = it hits a Static
caster; no cosine), ``K = order**2`` coefficients in the index order of :mod:`..sh.basis`. A probe is
*invalid* (inside a wall or a closed object) when more than ``backface_threshold`` of its rays hit back
faces. Lookups (:func:`sample_volumes`) interpolate trilinearly over the valid corners of a cell only;
a cell with no valid corner uses, per corner, the nearest valid probe (:func:`nearest_valid_index`).

Ray directions: one spherical Fibonacci set of ``rays`` directions, rotated by a random rotation drawn
from ``seed``, shared by every probe of a bake (so the projection is one matrix product); each direction
weighs ``4 pi / rays``.
"""
import threading
from collections import deque
from dataclasses import dataclass, field
from math import pi

import numpy as np

from ..errors import BakeDataError, CancelledError, InvalidGeometryError, InvalidSettingsError
from ..sh.basis import SQRT_4PI, check_order, eval_basis, sh_count
from ..sh.sampling import fibonacci_sphere, random_rotations
from .ray_engine import thread_count, thread_pool

#: probes per axis above this are refused (128^3 probes at order 4 is already 134 MB of float32)
MAX_RESOLUTION = 128
#: default fraction of back-face hits above which a probe counts as inside geometry
BACKFACE_THRESHOLD = 0.5
#: points this close outside a box (in box units, where the box is [-1, 1]) still count as inside
INSIDE_EPS = 1e-6


@dataclass
class ProbeGrid:
    """One baked volume.

    matrix: ``(4, 4)`` box-to-world (box = ``[-1, 1]^3``); resolution: ``(3,)`` probes per axis;
    order: SH order; coeffs: ``(nx, ny, nz, K) float32`` visibility SH; valid: ``(nx, ny, nz) bool``.
    """

    matrix: np.ndarray
    resolution: np.ndarray
    order: int
    coeffs: np.ndarray
    valid: np.ndarray
    name: str = ""
    #: optional ``(P,) int`` flat index of each probe's nearest valid probe (:func:`nearest_valid_index`),
    #: stored with a bake so lookups need not recompute it
    fill_index: np.ndarray = field(default=None, repr=False, compare=False)
    _filled: np.ndarray = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        self.matrix = np.asarray(self.matrix, dtype=np.float64).reshape(4, 4)
        self.resolution = np.asarray(self.resolution, dtype=np.int64).reshape(3)
        self.order = check_order(self.order)
        k = sh_count(self.order)
        shape = tuple(int(n) for n in self.resolution)
        self.coeffs = np.asarray(self.coeffs, dtype=np.float32)
        self.valid = np.asarray(self.valid, dtype=bool)
        if self.coeffs.size != int(np.prod(shape)) * k or self.valid.size != int(np.prod(shape)):
            raise BakeDataError("volume %s: %d coefficients and %d validity flags do not fit a %dx%dx%d grid "
                                "of order %d" % (self.name or "?", self.coeffs.size, self.valid.size,
                                                 shape[0], shape[1], shape[2], self.order))
        self.coeffs = self.coeffs.reshape(shape + (k,))
        self.valid = self.valid.reshape(shape)

    @property
    def box_volume(self):
        """World-space volume of the box (m^3): ``8 |det(matrix[:3, :3])|``."""
        return 8.0 * abs(float(np.linalg.det(self.matrix[:3, :3])))

    def positions(self):
        """Probe positions ``(nx, ny, nz, 3)`` in world space."""
        return probe_positions(self.matrix, self.resolution)

    def nearest_valid(self):
        """``(P,) int64`` flat index of each probe's nearest valid probe (stored ``fill_index`` or computed)."""
        if self.fill_index is None or np.asarray(self.fill_index).size != self.valid.size:
            self.fill_index = nearest_valid_index(self.valid, self.positions())
        fill = np.asarray(self.fill_index, dtype=np.int64).reshape(-1)
        if fill.min() < 0 or fill.max() >= self.valid.size or not self.valid.reshape(-1)[fill].all():
            raise BakeDataError("volume %s: damaged fallback index" % (self.name or "?"))
        return fill

    def filled_coeffs(self):
        """``(nx, ny, nz, K) float32``: coefficients with every invalid probe replaced by its nearest valid one.

        All-invalid grids raise :class:`BakeDataError`. Cached on the grid.
        """
        if self._filled is None:
            if not self.valid.any():
                raise BakeDataError("volume %s has no valid probe" % (self.name or "?"))
            src = self.nearest_valid()
            k = self.coeffs.shape[-1]
            self._filled = self.coeffs.reshape(-1, k)[src].reshape(self.coeffs.shape)
        return self._filled


# -- layout -----------------------------------------------------------------------------------------

def check_resolution(resolution, order=4):
    """Validate probes per axis: ``(3,)`` ints in [2, MAX_RESOLUTION]; raises :class:`InvalidSettingsError`."""
    res = np.asarray(resolution).reshape(-1)
    if res.size != 3 or not np.all(np.isfinite(res.astype(float))):
        raise InvalidSettingsError("volume resolution must be 3 finite numbers, got %r" % (resolution,))
    res = res.astype(np.int64)
    if res.max() > MAX_RESOLUTION:
        k = sh_count(order)
        mb = float(np.prod(res.astype(np.float64))) * (k + 1) * 4 / 2 ** 20
        raise InvalidSettingsError(
            "volume resolution %dx%dx%d is over the limit of %d probes per axis: it would need %.0f MB of "
            "probe data (plus the same again on the GPU); use fewer probes or a larger spacing"
            % (res[0], res[1], res[2], MAX_RESOLUTION, mb))
    if res.min() < 2:
        raise InvalidSettingsError("volume resolution needs at least 2 probes per axis, got %dx%dx%d" % tuple(res))
    return res


def check_matrix(matrix):
    """Validate a box-to-world matrix: finite with a non-degenerate 3x3 part; raises :class:`InvalidGeometryError`."""
    m = np.asarray(matrix, dtype=np.float64).reshape(4, 4)
    if not np.all(np.isfinite(m)):
        raise InvalidGeometryError("the volume's transform has NaN or infinite values")
    axes = np.linalg.norm(m[:3, :3], axis=0)
    if axes.min() <= 1e-9 * max(axes.max(), 1e-30) or axes.max() <= 0.0 or \
            abs(np.linalg.det(m[:3, :3])) <= 1e-12 * axes.prod():
        raise InvalidGeometryError("the volume box has zero size along an axis (scale %.3g, %.3g, %.3g)"
                                   % tuple(axes))
    return m


def probe_positions(matrix, resolution):
    """World positions ``(nx, ny, nz, 3) float64`` of the probes of a box-to-world ``matrix (4, 4)``.

    Probe ``[i, j, k]`` sits at box coordinates ``(-1 + 2 i / (nx - 1), ...)``: corners of the cells,
    first and last on the box faces.
    """
    m = check_matrix(matrix)
    res = check_resolution(resolution)
    axes = [np.linspace(-1.0, 1.0, int(n)) for n in res]
    local = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    return local @ m[:3, :3].T + m[:3, 3]


def resolution_from_spacing(matrix, spacing):
    """Probes per axis ``(3,) int`` so that neighbours are at most ``spacing`` world units apart (>= 2 each)."""
    m = check_matrix(matrix)
    spacing = float(spacing)
    if not np.isfinite(spacing) or spacing <= 0.0:
        raise InvalidSettingsError("probe spacing must be a positive length, got %r" % spacing)
    extent = 2.0 * np.linalg.norm(m[:3, :3], axis=0)
    return np.maximum(2, np.ceil(extent / spacing - 1e-9).astype(np.int64) + 1)


# -- bake -------------------------------------------------------------------------------------------

def probe_directions(rays, seed=0):
    """The bake's shared ray set: ``(rays, 3)`` unit directions (Fibonacci set under a seeded random rotation)."""
    rays = int(rays)
    if rays < 1:
        raise InvalidSettingsError("a probe needs at least one ray, got %d" % rays)
    rot = random_rotations(1, np.random.default_rng(seed))[0]
    return fibonacci_sphere(rays) @ rot.T


def bake_probes_steps(ray_scene, positions, order, rays, seed=0, backface_threshold=BACKFACE_THRESHOLD):
    """Generator form of :func:`bake_probes` for jobs: yields progress in [0, 1], *returns* the result.

    Use ``coeffs, valid, backface = yield from bake_probes_steps(...)`` inside ``Job.steps``.
    Closing the generator between yields leaves nothing half-done (results only exist when it returns).
    """
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if pos.shape[0] == 0:
        raise InvalidSettingsError("no probe positions to bake")
    if not np.all(np.isfinite(pos)):
        raise InvalidGeometryError("%d probe positions are NaN or infinite"
                                   % int((~np.isfinite(pos).all(axis=1)).sum()))
    order = check_order(order)
    dirs = probe_directions(rays, seed)
    n_rays = dirs.shape[0]
    # projection weights: (N, K), quadrature weight 4 pi / N folded in
    weights = (eval_basis(dirs, order) * (4.0 * pi / n_rays)).astype(np.float32)
    n_probes = pos.shape[0]
    per_task = max(1, int(ray_scene.batch) // n_rays)
    dirs_tiled = np.ascontiguousarray(np.tile(dirs.astype(np.float32), (per_task, 1)))
    pos32 = pos.astype(np.float32)
    coeffs = np.empty((n_probes, sh_count(order)), dtype=np.float32)
    backface = np.empty(n_probes, dtype=np.float64)

    local = threading.local()  # one origin buffer per worker thread, reused chunk after chunk

    def task(start):
        stop = min(start + per_task, n_probes)
        count = stop - start
        buf = getattr(local, "origins", None)
        if buf is None:
            buf = local.origins = np.empty((per_task, n_rays, 3), dtype=np.float32)
        origins = buf[:count]
        for c in range(3):  # per-component fill: 4x faster than np.repeat into fresh memory
            origins[:, :, c] = pos32[start:stop, c:c + 1]
        hit, back = ray_scene.hit_backface_batch(origins.reshape(-1, 3), dirs_tiled[:count * n_rays])
        np.logical_not(hit, out=hit)
        coeffs[start:stop] = hit.reshape(count, n_rays).view(np.uint8).astype(np.float32) @ weights
        backface[start:stop] = np.count_nonzero(back.reshape(count, n_rays), axis=1) / n_rays

    starts = list(range(0, n_probes, per_task))
    window = 2 * thread_count()  # tasks in flight: keeps every worker busy, no barrier between chunks
    pool = thread_pool()
    pending = deque()
    yield 0.0
    try:
        for start in starts[:window]:
            pending.append(pool.submit(task, start))
        submitted = len(pending)
        finished = 0
        while pending:
            pending.popleft().result()
            finished += 1
            if submitted < len(starts):
                pending.append(pool.submit(task, starts[submitted]))
                submitted += 1
            yield finished / len(starts)
    finally:  # closed early (cancel): drop queued chunks, let running ones end before the arrays go
        for fut in pending:
            fut.cancel()
        for fut in pending:
            if not fut.cancelled():
                fut.exception()
    valid = backface <= float(backface_threshold)
    return coeffs, valid, backface


def bake_probes(ray_scene, positions, order, rays, seed=0, backface_threshold=BACKFACE_THRESHOLD,
                progress=None):
    """Bake full-sphere SH visibility at probe points.

    ray_scene: a :class:`..bake.ray_engine.RayScene` of the Static casters (world space);
    positions: ``(P, 3)`` world points (any leading shape, flattened); order: SH order; rays: rays per probe.
    ``progress(fraction)`` is called between chunks; returning True cancels (:class:`CancelledError`).
    Returns ``(coeffs (P, K) float32, valid (P,) bool, backface_fraction (P,) float64)``.
    """
    gen = bake_probes_steps(ray_scene, positions, order, rays, seed, backface_threshold)
    try:
        while True:
            frac = next(gen)
            if progress is not None and progress(frac):
                raise CancelledError("probe bake cancelled")
    except StopIteration as stop:
        return stop.value
    finally:
        gen.close()


# -- lookup -----------------------------------------------------------------------------------------

_NEIGHBOURS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                        if (a, b, c) != (0, 0, 0)], dtype=np.int64)


def nearest_valid_index(valid, positions):
    """For every probe, the flat index of the nearest valid probe (world distance; itself when valid).

    valid: ``(nx, ny, nz) bool``; positions ``(nx, ny, nz, 3)``. Returns ``(nx*ny*nz,) int64``.
    Vector propagation over the 26-neighbourhood (as in distance transforms), on the invalid probes only:
    each round every invalid probe takes the closest source among its neighbours' sources, until nothing
    changes (rounds ~ the largest gap in cells).
    """
    valid = np.asarray(valid, dtype=bool)
    shape = valid.shape
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    n = valid.size
    if not valid.any():
        raise BakeDataError("no valid probe to fall back to")
    src = np.where(valid.reshape(-1), np.arange(n), -1)
    todo = np.nonzero(~valid.reshape(-1))[0]
    if todo.size == 0:
        return src
    idx = np.stack(np.unravel_index(todo, shape), axis=1)           # (I, 3)
    nb = idx[:, None, :] + _NEIGHBOURS[None]                         # (I, 26, 3)
    inside = np.all((nb >= 0) & (nb < np.array(shape)), axis=2)
    nb_flat = np.where(inside, np.ravel_multi_index(tuple(np.clip(nb, 0, np.array(shape) - 1).transpose(2, 0, 1)),
                                                     shape), -1)
    mine = pos[todo]
    best = np.full(todo.size, np.inf)
    while True:
        cand = np.where(nb_flat >= 0, src[np.maximum(nb_flat, 0)], -1)   # (I, 26) neighbours' sources
        d = np.linalg.norm(pos[np.maximum(cand, 0)] - mine[:, None, :], axis=2)
        d[cand < 0] = np.inf
        pick = np.argmin(d, axis=1)
        dmin = d[np.arange(todo.size), pick]
        better = dmin < best - 1e-12
        if not better.any():
            return src
        src[todo[better]] = cand[better, pick[better]]
        best[better] = dmin[better]


def unshadowed(order):
    """Visibility SH of an unoccluded point: ``(K,)`` with ``sqrt(4 pi)`` in the DC slot."""
    v = np.zeros(sh_count(order), dtype=np.float32)
    v[0] = SQRT_4PI
    return v


def _grid_lookup(grid, local):
    """Trilinear lookup in one grid at box coordinates ``local (M, 3)`` (inside the box). Returns ``(M, K)``."""
    res = grid.resolution
    u = (np.clip(local, -1.0, 1.0) + 1.0) * 0.5 * (res - 1)
    i0 = np.clip(np.floor(u).astype(np.int64), 0, res - 2)
    f = u - i0
    k = grid.coeffs.shape[-1]
    raw = grid.coeffs.reshape(-1, k)
    filled = grid.filled_coeffs().reshape(-1, k)
    valid = grid.valid.reshape(-1)
    m = local.shape[0]
    acc = np.zeros((m, k), dtype=np.float64)
    acc_fill = np.zeros((m, k), dtype=np.float64)
    wsum = np.zeros(m, dtype=np.float64)
    for corner in range(8):
        bits = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        w = np.prod(np.where(bits, f, 1.0 - f), axis=1)
        flat = np.ravel_multi_index((i0 + bits).T, tuple(res))
        wv = w * valid[flat]
        acc += wv[:, None] * raw[flat]
        acc_fill += w[:, None] * filled[flat]
        wsum += wv
    has = wsum > 1e-6
    out = np.where(has[:, None], acc / np.where(has, wsum, 1.0)[:, None], acc_fill)
    return out


def world_to_box(matrix, points):
    """Box coordinates ``(N, 3)`` of world ``points (N, 3)`` for a box-to-world ``matrix (4, 4)``."""
    inv = np.linalg.inv(np.asarray(matrix, dtype=np.float64))
    return points @ inv[:3, :3].T + inv[:3, 3]


def sample_volumes(grids, points, order=None):
    """Visibility SH at world points from several volumes.

    grids: list of :class:`ProbeGrid`; points ``(N, 3)`` world. The smallest (by world volume) box that
    contains a point is used; inside it the value is trilinear over the valid cell corners with the weights
    renormalised; a cell with no valid corner interpolates the corners' nearest valid probes. Points outside
    every volume get the unshadowed vector. Grids with no valid probe are skipped.
    ``order``: output order (default the largest grid order; lower-order grids are zero-padded, higher
    ones truncated). Returns ``(coeffs (N, K) float32, inside (N,) bool)``.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    grids = [g for g in grids if g.valid.any()]
    if order is None:
        order = max([g.order for g in grids], default=4)
    order = check_order(order)
    k = sh_count(order)
    out = np.tile(unshadowed(order), (pts.shape[0], 1))
    inside = np.zeros(pts.shape[0], dtype=bool)
    finite = np.all(np.isfinite(pts), axis=1)
    for grid in sorted(grids, key=lambda g: g.box_volume):
        todo = np.nonzero(~inside & finite)[0]
        if todo.size == 0:
            break
        local = world_to_box(grid.matrix, pts[todo])
        hit = np.all(np.abs(local) <= 1.0 + INSIDE_EPS, axis=1)
        if not hit.any():
            continue
        rows = todo[hit]
        vals = _grid_lookup(grid, local[hit])
        kk = min(k, vals.shape[1])
        out[rows] = 0.0
        out[rows, :kk] = vals[:, :kk]
        inside[rows] = True
    return out.astype(np.float32), inside
