"""Error measures of a sphere set against a solid mesh, numpy only.

Measures (all spheres ``centers (S, 3)``, ``radii (S,)`` in the mesh's space and unit):

* ``outside_volume``: Vol((union of spheres) minus mesh) / Vol(mesh)   (Wang's TOV, normalised);
* ``uncovered``: Vol(mesh minus union) / Vol(mesh);
* ``mean_protrusion`` / ``max_protrusion``: over points of the union's boundary that lie outside the
  mesh, their distance to the mesh surface (mean and max, mesh units);
* ``surface_uncovered`` (evaluator only): fraction of random surface samples outside every sphere.

Two estimators that share no samples:

* :func:`grid_errors` uses the fit's own voxel grid (cell centres, the fit's interior test);
* :func:`evaluate_spheres` is the **independent** Monte-Carlo evaluator: uniform random points in the
  bounding box of mesh and spheres, inside test by **ray parity** (crossing counts along 3 fixed
  directions, majority), random points on the sphere surfaces, a fresh set of surface samples.
"""
from math import pi

import numpy as np

from ..errors import InvalidGeometryError

_PARITY_DIRS = np.array([[0.2673, 0.5345, 0.8018], [-0.7071, 0.1, -0.7], [0.3, -0.9, 0.3162]])
_PARITY_DIRS = _PARITY_DIRS / np.linalg.norm(_PARITY_DIRS, axis=1, keepdims=True)


def in_union(points, centers, radii, chunk=4_000_000):
    """``(N,) bool``: point inside at least one sphere."""
    out = np.zeros(len(points), dtype=bool)
    per = max(1, chunk // max(1, len(centers)))
    r2 = radii ** 2
    for s in range(0, len(points), per):
        p = points[s:s + per]
        d = (p * p).sum(1)[:, None] + (centers * centers).sum(1)[None] - 2.0 * p @ centers.T
        out[s:s + per] = (d <= r2[None]).any(1)
    return out


def nearest_distance(points, targets, chunk=8_000_000):
    """``(N,)`` distance from each point to the nearest of ``targets (M, 3)`` (brute force, chunked)."""
    out = np.empty(len(points))
    per = max(1, chunk // max(1, len(targets)))
    tt = (targets * targets).sum(1)
    for s in range(0, len(points), per):
        p = points[s:s + per]
        d = (p * p).sum(1)[:, None] + tt[None] - 2.0 * p @ targets.T
        out[s:s + per] = np.sqrt(np.maximum(d.min(1), 0.0))
    return out


def nearest_index(points, targets, chunk=8_000_000):
    """``(N,) int``: index of the nearest of ``targets (M, 3)`` for each point (brute force, chunked)."""
    out = np.empty(len(points), dtype=np.int64)
    per = max(1, chunk // max(1, len(targets)))
    tt = (targets * targets).sum(1)
    for s in range(0, len(points), per):
        p = points[s:s + per]
        out[s:s + per] = np.argmin(tt[None] - 2.0 * p @ targets.T, axis=1)
    return out


def union_boundary_points(centers, radii, dirs_per_sphere):
    """Points on sphere surfaces not strictly inside another sphere: ``(points (N, 3), sphere (N,))``.

    ``dirs_per_sphere``: ``(D, 3)`` unit directions used for every sphere.
    """
    S, D = len(centers), len(dirs_per_sphere)
    pts = (centers[:, None, :] + radii[:, None, None] * dirs_per_sphere[None]).reshape(-1, 3)
    owner = np.repeat(np.arange(S), D)
    d2 = ((pts[:, None, :] - centers[None]) ** 2).sum(2)
    inner = d2 < (radii[None] * (1.0 - 1e-9)) ** 2
    inner[np.arange(len(pts)), owner] = False
    keep = ~inner.any(1) & (radii[owner] > 0)
    return pts[keep], owner[keep]


def _protrusion(boundary, outside_mask, surface):
    out = boundary[outside_mask]
    if len(out) == 0:
        return 0.0, 0.0
    dist = nearest_distance(out, surface)
    # protrusion averaged over the whole union boundary (parts inside the mesh protrude by 0)
    return float(dist.sum() / len(boundary)), float(dist.max())


def grid_errors(solid, centers, radii, dirs=None):
    """Errors from the fit's own grid (cell centres of the fit's grid, extended over the spheres)."""
    centers, radii = np.asarray(centers, float), np.asarray(radii, float)
    h = solid.h
    lo = np.minimum((centers - radii[:, None]).min(0), solid.origin)
    hi = np.maximum((centers + radii[:, None]).max(0), solid.origin + np.array(solid.occupancy.shape) * h)
    i0 = np.floor((lo - solid.origin) / h).astype(np.int64)
    i1 = np.ceil((hi - solid.origin) / h).astype(np.int64)
    axes = [solid.origin[k] + (np.arange(i0[k], i1[k]) + 0.5) * h for k in range(3)]
    n_in = len(solid.interior)
    covered_in = in_union(solid.interior, centers, radii)
    # outside cells inside the union: scan the extended lattice slab by slab (bounded memory)
    outside_in_union = 0
    yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), -1).reshape(-1, 2)
    step = max(1, 2_000_000 // max(1, len(yz)))
    for s in range(0, len(axes[0]), step):
        xs = axes[0][s:s + step]
        p = np.concatenate([np.repeat(xs, len(yz))[:, None], np.tile(yz, (len(xs), 1))], axis=1)
        near = np.all((p >= lo - h) & (p <= hi + h), axis=1)
        p = p[near]
        u = in_union(p, centers, radii)
        outside_in_union += int((u & ~solid.inside(p)).sum())
    if dirs is None:
        from ..sh.sampling import fibonacci_sphere
        dirs = fibonacci_sphere(96)
    boundary, _ = union_boundary_points(centers, radii, dirs)
    mean_p, max_p = _protrusion(boundary, ~solid.inside(boundary), solid.surface)
    return {
        "outside_volume": outside_in_union / n_in,
        "uncovered": float((~covered_in).sum() / n_in),
        "mean_protrusion": mean_p,
        "max_protrusion": max_p,
        "solid_method": solid.method,
        "estimator": "grid",
    }


def inside_parity(scene, points, max_crossings=256):
    """``(N,) bool`` by ray parity: odd number of surface crossings, majority over 3 directions."""
    votes = np.zeros(len(points), dtype=np.int64)
    eps = scene.ray_epsilon()
    for d in _PARITY_DIRS:
        count = np.zeros(len(points), dtype=np.int64)
        origin = np.array(points, dtype=np.float64)
        active = np.arange(len(points))
        for _ in range(max_crossings):
            if len(active) == 0:
                break
            o = origin[active]
            prim, t, _ = scene.intersect(o, np.broadcast_to(d, o.shape))
            hit = prim >= 0
            active = active[hit]
            count[active] += 1
            origin[active] = o[hit] + (t[hit] + eps)[:, None] * d
        votes += count % 2
    return votes * 2 > len(_PARITY_DIRS)


def evaluate_spheres(vertices, triangles, centers, radii, n_volume=200_000, n_surface=20_000,
                     n_sphere=128, seed=987654321):
    """Independent Monte-Carlo errors of a sphere set (see the module docstring): a dict.

    Needs embreex (ray parity). ``outside_volume`` and ``uncovered`` are relative to the MC volume of
    the mesh; their standard error is about ``sqrt(x / n_inside)``.
    """
    from ..bake.ray_engine import RayScene
    from .solid_sampling import check_mesh, sample_surface
    v, t = check_mesh(vertices, triangles)
    centers, radii = np.asarray(centers, float).reshape(-1, 3), np.asarray(radii, float).reshape(-1)
    rng = np.random.default_rng(seed)
    scene = RayScene(v, t)
    lo = np.minimum(v.min(0), (centers - radii[:, None]).min(0))
    hi = np.maximum(v.max(0), (centers + radii[:, None]).max(0))
    box = float(np.prod(hi - lo))
    p = lo + rng.random((int(n_volume), 3)) * (hi - lo)
    inside = inside_parity(scene, p)
    n_in = int(inside.sum())
    if n_in == 0:
        raise InvalidGeometryError("the mesh encloses no volume the evaluator could find")
    u = in_union(p, centers, radii)
    surface, _ = sample_surface(v, t, int(n_surface), rng)
    surface_cov = in_union(surface, centers, radii, chunk=4_000_000)
    z = rng.random((len(centers), int(n_sphere))) * 2.0 - 1.0
    phi = rng.random((len(centers), int(n_sphere))) * 2.0 * pi
    s = np.sqrt(1.0 - z * z)
    dirs = np.stack([s * np.cos(phi), s * np.sin(phi), z], -1)  # (S, D, 3) random per sphere
    pts = centers[:, None, :] + radii[:, None, None] * dirs
    owner = np.repeat(np.arange(len(centers)), int(n_sphere))
    pts = pts.reshape(-1, 3)
    d2 = ((pts[:, None, :] - centers[None]) ** 2).sum(2)
    inner = d2 < (radii[None] * (1.0 - 1e-9)) ** 2
    inner[np.arange(len(pts)), owner] = False
    boundary = pts[~inner.any(1)]
    mean_p, max_p = _protrusion(boundary, ~inside_parity(scene, boundary), surface)
    return {
        "outside_volume": float((u & ~inside).sum() / n_in),
        "uncovered": float((inside & ~u).sum() / n_in),
        "surface_uncovered": float((~surface_cov).mean()),
        "mean_protrusion": mean_p,
        "max_protrusion": max_p,
        "mesh_volume": box * n_in / len(p),
        "samples_inside": n_in,
        "estimator": "monte_carlo_parity",
    }
