"""Solids from triangle meshes: inside/outside voxel grids, interior and surface samples, hole closing.

Shapes: ``vertices (V, 3) float64``, ``triangles (T, 3) int64`` (counter-clockwise seen from outside),
points ``(N, 3) float64``; all in one space (the caller's: world or object) and its length unit.

Two interior tests, so meshes with holes or several shells still give a usable solid:

* ``"ray_vote"`` (default with embreex): from each point, rays along ``2k+1`` fixed directions; a ray whose
  first hit is a back face votes "inside", a miss or a front-face hit votes "outside"; the majority wins.
  A small hole lets a few rays escape but cannot flip the majority.
* ``"winding"``: the generalised winding number (Jacobson et al. 2013), the sum of the signed solid
  angles of all triangles over 4 pi, thresholded at 1/2. Exact for closed meshes, graceful for holes,
  O(points x triangles): the fallback when embreex is missing.

The independent evaluator (``sphere_metrics``) uses a third test (ray parity) and random samples.
"""
from dataclasses import dataclass
from math import pi

import numpy as np

from ..errors import InvalidGeometryError, MissingDependencyError

#: fixed, well-spread directions for the ray vote (unit, no two parallel to an axis)
_VOTE_DIRS = np.array([
    [0.5773, 0.5774, 0.5773], [-0.6301, 0.5124, -0.5834], [0.1147, -0.9371, 0.3297],
    [-0.4082, -0.4082, 0.8165], [0.9129, 0.1826, -0.3651], [-0.8018, 0.2673, 0.5345],
    [0.2182, 0.4364, -0.8729],
])
_VOTE_DIRS = _VOTE_DIRS / np.linalg.norm(_VOTE_DIRS, axis=1, keepdims=True)


@dataclass
class Solid:
    """An inside/outside voxel grid of a mesh and the samples a sphere set must cover.

    ``occupancy (nx, ny, nz) bool`` (cell ``(i, j, k)`` has centre ``origin + (ijk + 0.5) * h``);
    ``interior (N, 3)`` the centres of the inside cells; ``surface (M, 3)`` points on the triangles;
    ``volume`` = inside cells x h^3; ``method`` is ``"ray_vote"`` or ``"winding"``.
    """

    occupancy: np.ndarray
    origin: np.ndarray
    h: float
    interior: np.ndarray
    surface: np.ndarray
    volume: float
    method: str
    size: float  # bounding-box diagonal of the mesh

    def inside(self, points, occupancy=None):
        """``(N,) bool``: the grid's verdict for arbitrary points (outside the grid = outside)."""
        occ = self.occupancy if occupancy is None else occupancy
        idx = np.floor((np.asarray(points, float) - self.origin) / self.h).astype(np.int64)
        shape = np.array(occ.shape)
        ok = np.all((idx >= 0) & (idx < shape), axis=1)
        out = np.zeros(len(idx), dtype=bool)
        i = idx[ok]
        out[ok] = occ[i[:, 0], i[:, 1], i[:, 2]]
        return out


def check_mesh(vertices, triangles, what="mesh"):
    """Validate arrays; returns ``(vertices float64, triangles int64)`` without zero-area triangles."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if t.shape[0] == 0:
        raise InvalidGeometryError("%s has no faces" % what)
    if not np.all(np.isfinite(v)):
        raise InvalidGeometryError("%s has NaN or infinite vertex coordinates" % what)
    if t.min() < 0 or t.max() >= len(v):
        raise InvalidGeometryError("%s has face indices outside its vertex list" % what)
    area2 = np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
    size = float(np.linalg.norm(np.ptp(v[np.unique(t)], axis=0)))
    keep = area2 > 1e-14 * max(size, 1e-30) ** 2
    if not keep.any():
        raise InvalidGeometryError("%s has only zero-area faces" % what)
    return v, t[keep]


def signed_volume(vertices, triangles):
    """Divergence-theorem volume (exact for a closed, outward-oriented mesh)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def triangle_areas(vertices, triangles):
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(vertices, triangles, n, rng):
    """``n`` area-uniform random points on the triangles: ``(points (n, 3), triangle index (n,))``."""
    area = triangle_areas(vertices, triangles)
    cdf = np.cumsum(area)
    tri = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(triangles) - 1)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    a, b, c = (vertices[triangles[tri, k]] for k in range(3))
    return a + u[:, None] * (b - a) + v[:, None] * (c - a), tri


def weld_vertices(vertices, triangles, tol=1e-7):
    """Merge vertices closer than ``tol x size`` (UV seams split them): ``(vertices, triangles)``."""
    size = float(np.linalg.norm(np.ptp(vertices, axis=0))) or 1.0
    key = np.round((vertices - vertices.min(axis=0)) / (tol * size)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    t = inverse.reshape(-1)[triangles]
    keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])
    return vertices[first], t[keep]


def boundary_loops(triangles):
    """Closed chains of boundary edges (directed as in their triangle): list of vertex-index arrays."""
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    border = e[cnt[inv.reshape(-1)] == 1]
    if len(border) == 0:
        return []
    nxt = {}
    for a, b in border.tolist():  # boundary edges only (a small set), not a per-vertex loop
        nxt.setdefault(a, []).append(b)
    loops, seen = [], set()
    for start in list(nxt):
        if start in seen or not nxt.get(start):
            continue
        loop, cur = [start], start
        while True:
            outs = nxt.get(cur)
            if not outs:
                break
            cur = outs.pop()
            if cur == start:
                loops.append(np.array(loop))
                break
            if cur in seen or len(loop) > len(border):
                break
            loop.append(cur)
        seen.update(loop)
    return loops


def close_holes(vertices, triangles):
    """Close every boundary loop with a fan to its centroid (the "holes closed by fans" of the bunny).

    Returns ``(vertices (V + L, 3), triangles)``; the fans are oriented consistently with the loops.
    """
    v, t = np.asarray(vertices, float), np.asarray(triangles, np.int64)
    loops = boundary_loops(t)
    new_v, new_t = [v], [t]
    nxt = len(v)
    for loop in loops:
        centre = v[loop].mean(axis=0)
        new_v.append(centre[None])
        # boundary edge a->b belongs to a triangle; the fan triangle must use b->a
        a, b = loop, np.roll(loop, -1)
        new_t.append(np.stack([b, a, np.full(len(loop), nxt)], axis=1))
        nxt += 1
    return np.concatenate(new_v), np.concatenate(new_t)


# -- interior tests ---------------------------------------------------------------------------------
def winding_numbers(vertices, triangles, points, chunk=2_000_000):
    """Generalised winding number of each point ``(N,)`` (1 inside a closed outward mesh, 0 outside)."""
    a0, b0, c0 = (vertices[triangles[:, k]] for k in range(3))
    out = np.zeros(len(points))
    per = max(1, chunk // max(1, len(triangles)))
    for s in range(0, len(points), per):
        p = points[s:s + per, None, :]
        a, b, c = a0[None] - p, b0[None] - p, c0[None] - p
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        num = np.einsum("ijk,ijk->ij", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ijk,ijk->ij", a, b) * lc + np.einsum("ijk,ijk->ij", b, c) * la
               + np.einsum("ijk,ijk->ij", c, a) * lb)
        out[s:s + per] = 2.0 * np.arctan2(num, den).sum(axis=1) / (4.0 * pi)
    return out


def inside_ray_vote(scene, points):
    """``(N,) bool`` majority of first-hit-is-back-face votes over 7 directions (``scene``: RayScene)."""
    votes = np.zeros(len(points), dtype=np.int64)
    for d in _VOTE_DIRS:
        dirs = np.broadcast_to(d, points.shape)
        prim, _, back = scene.intersect(points, dirs)
        votes += (prim >= 0) & back
    return votes * 2 > len(_VOTE_DIRS)


def _ray_scene(vertices, triangles):
    try:
        from ..bake.ray_engine import RayScene
        return RayScene(vertices, triangles)
    except MissingDependencyError:
        return None


def build_solid(vertices, triangles, target_cells=20000, n_surface=6000, seed=0, method="auto",
                max_cells=4_000_000, what="mesh"):
    """Voxelise a mesh into a :class:`Solid` with about ``target_cells`` inside cells.

    ``method``: ``"auto"`` (ray vote with embreex, else winding number), ``"ray_vote"`` or ``"winding"``.
    Raises :class:`InvalidGeometryError` for meshes that enclose no volume (a plane).
    """
    v, t = check_mesh(vertices, triangles, what)
    used = v[np.unique(t)]
    lo, hi = used.min(axis=0), used.max(axis=0)
    ext = hi - lo
    size = float(np.linalg.norm(ext))
    if size <= 0.0:
        raise InvalidGeometryError("%s is a single point" % what)
    vol = abs(signed_volume(v, t))
    box = float(np.prod(np.maximum(ext, 1e-9 * size)))
    est = vol if vol > 1e-6 * box else box
    h = (est / float(target_cells)) ** (1.0 / 3.0)
    h = max(h, (box / max_cells) ** (1.0 / 3.0), 1e-4 * size)
    if ext.min() < 1e-6 * size:
        raise InvalidGeometryError("%s is flat (no thickness): it encloses no volume to fit spheres to" % what)
    shape = np.maximum(1, np.ceil(ext / h).astype(np.int64) + 2)
    # an irrational-ish offset: no axis-aligned face sits exactly half a cell from the centres
    origin = lo - 0.5 * (shape * h - ext) + np.array([0.31, 0.43, 0.17]) * h
    axes = [origin[k] + (np.arange(shape[k]) + 0.5) * h for k in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    scene = None
    if method in ("auto", "ray_vote"):
        scene = _ray_scene(v, t)
        if scene is None and method == "ray_vote":
            raise MissingDependencyError("the ray-vote interior test needs embreex")
    if scene is not None:
        inside, used_method = inside_ray_vote(scene, centres), "ray_vote"
    else:
        inside, used_method = winding_numbers(v, t, centres) > 0.5, "winding"
    n_in = int(inside.sum())
    if n_in < 8:
        raise InvalidGeometryError("%s encloses (almost) no volume: nothing inside it to fit spheres to "
                                   "(is it a plane or an open sheet?)" % what)
    rng = np.random.default_rng(seed)
    surface, _ = sample_surface(v, t, int(n_surface), rng)
    return Solid(inside.reshape(tuple(shape)), origin, float(h), centres[inside], surface,
                 n_in * h ** 3, used_method, size)
