"""Bake-time tessellation core (shlight_addon/bake/refine.py) against analytic fields, without Blender."""
import numpy as np
import pytest

from shlight_addon.bake.refine import RefineOptions, refine


def quad_floor(size=8.0):
    """One square of ``size`` metres as two triangles, normals up."""
    h = size / 2
    pts = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], float)
    return pts, np.tile([0.0, 0.0, 1.0], (4, 1)), np.array([[0, 1, 2], [0, 2, 3]])


def shadow_field(points, _normals=None):
    """A soft round shadow (radius 1 m, penumbra 0.3 m) centred off the quad's vertices and edges, as
    four 'coefficients' (the DC and three scaled copies), in open-hemisphere units (sqrt(2 pi))."""
    r = np.linalg.norm(points[:, :2] - np.array([0.9, -1.3]), axis=1)
    s = np.clip((r - 1.0) / 0.3, 0.0, 1.0)
    v = 0.2 + 0.8 * s * s * (3 - 2 * s)
    return np.sqrt(2 * np.pi) * np.stack([v, 0.5 * v, -0.25 * v, 0.1 * v], axis=1) / np.sqrt(1.3125)


def interpolate(mesh, samples_xy):
    """Barycentric interpolation of ``mesh.coeffs`` at floor points (each sample's containing triangle)."""
    p = mesh.points[:, :2]
    a, b, c = (p[mesh.triangles[:, k]] for k in range(3))
    out = np.full((len(samples_xy), mesh.coeffs.shape[1]), np.nan)
    den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    for i, s in enumerate(samples_xy):
        w0 = ((b[:, 1] - c[:, 1]) * (s[0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (s[1] - c[:, 1])) / den
        w1 = ((c[:, 1] - a[:, 1]) * (s[0] - c[:, 0]) + (a[:, 0] - c[:, 0]) * (s[1] - c[:, 1])) / den
        w2 = 1 - w0 - w1
        t = np.flatnonzero((w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9))[0]
        tri = mesh.triangles[t]
        out[i] = w0[t] * mesh.coeffs[tri[0]] + w1[t] * mesh.coeffs[tri[1]] + w2[t] * mesh.coeffs[tri[2]]
    return out


def directed_edges(tris):
    return np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])


def test_refined_copy_is_conforming_oriented_and_carries_barycentrics():
    pts, nrm, tris = quad_floor()
    m = refine(pts, nrm, tris, shadow_field, RefineOptions(tolerance=0.02, min_edge=0.1))
    assert m.levels >= 4 and len(m.triangles) > 50
    # orientation: every child faces up like its parent
    e1 = m.points[m.triangles[:, 1]] - m.points[m.triangles[:, 0]]
    e2 = m.points[m.triangles[:, 2]] - m.points[m.triangles[:, 0]]
    assert np.all(np.cross(e1, e2)[:, 2] > 0)
    # area kept, and no T-junctions: each interior edge appears once in each direction, and the
    # boundary (edges without a reverse twin) has the original perimeter
    assert np.isclose(0.5 * np.cross(e1, e2)[:, 2].sum(), 64.0)
    d = directed_edges(m.triangles)
    keys = set(map(tuple, d))
    assert len(keys) == len(d)
    boundary = np.array([k for k in keys if (k[1], k[0]) not in keys])
    assert np.isclose(np.linalg.norm(m.points[boundary[:, 0]] - m.points[boundary[:, 1]], axis=1).sum(), 32.0)
    # each corner's barycentrics in its parent give the corner's position
    corners = np.einsum("tkj,tjd->tkd", m.corner_bary, pts[tris[m.parent]])
    assert np.allclose(corners, m.points[m.triangles], atol=1e-12)
    # the bake was evaluated at the vertices themselves
    assert np.allclose(m.coeffs, shadow_field(m.points), atol=1e-6)


def test_refinement_matches_uniform_split_with_fewer_vertices():
    """Interpolated error inside the quad against the analytic field: the adaptive copy does about as
    well as splitting every edge to the same minimum length, with a fraction of the vertices."""
    pts, nrm, tris = quad_floor()
    opts = RefineOptions(tolerance=0.01, min_edge=0.13)
    adaptive = refine(pts, nrm, tris, shadow_field, opts)
    # uniform: split every edge, level by level, down to the same edge lengths (a zero tolerance)
    uniform = refine(pts, nrm, tris, shadow_field, RefineOptions(tolerance=-1.0, min_edge=opts.min_edge))
    rng = np.random.default_rng(3)
    xy = rng.uniform(-4, 4, (600, 2))
    truth = shadow_field(np.c_[xy, np.zeros(len(xy))])
    scale = np.sqrt(2 * np.pi)
    err = lambda m: float(np.abs(interpolate(m, xy)[:, 0] - truth[:, 0]).mean() / scale)  # noqa: E731
    coarse = refine(pts, nrm, tris, shadow_field, RefineOptions(max_levels=0))
    print("mean DC error: coarse %.4f adaptive %.4f (%d v) uniform %.4f (%d v)"
          % (err(coarse), err(adaptive), len(adaptive.points), err(uniform), len(uniform.points)))
    assert err(coarse) > 0.03 and err(adaptive) < 0.1 * err(coarse)  # the one quad misses the shadow
    assert err(adaptive) <= err(uniform) + 0.003
    assert len(adaptive.points) < 0.5 * len(uniform.points)


def test_budget_and_flat_areas():
    """A field with no variation is not refined; a budget caps the vertices."""
    pts, nrm, tris = quad_floor()
    flat = refine(pts, nrm, tris, lambda p, n: np.ones((len(p), 4)), RefineOptions(min_edge=0.1, max_edge=100))
    assert len(flat.points) == 4 and flat.levels == 0 and flat.baked == 4 + 5
    # with a 1 m sampling bound the flat field is split down to it, and no further
    sampled = refine(pts, nrm, tris, lambda p, n: np.ones((len(p), 4)), RefineOptions(min_edge=0.1, max_edge=1.0, max_levels=20))
    pairs = directed_edges(sampled.triangles)
    lengths = np.linalg.norm(sampled.points[pairs[:, 0]] - sampled.points[pairs[:, 1]], axis=1)
    assert lengths.max() <= 1.0 + 1e-9 and lengths.max() > 0.5
    capped = refine(pts, nrm, tris, shadow_field, RefineOptions(tolerance=0.0, min_edge=0.01, max_vertices=300))
    assert 200 < len(capped.points) <= 300
    with pytest.raises(ValueError):
        refine(pts, nrm, tris, lambda p, n: np.ones((len(p) + 1, 4)))


def _grid(n, cell):
    """``n`` x ``n`` squares of ``cell`` metres, two triangles each (diagonal (i, j) -> (i+1, j+1)), normals up."""
    ij = np.stack(np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"), -1).reshape(-1, 2)
    pts = np.c_[ij * cell, np.zeros(len(ij))]
    v = lambda i, j: i * (n + 1) + j  # noqa: E731
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    i, j = i.ravel(), j.ravel()
    tris = np.concatenate([np.stack([v(i, j), v(i + 1, j), v(i + 1, j + 1)], 1),
                           np.stack([v(i, j), v(i + 1, j + 1), v(i, j + 1)], 1)])
    return pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1)), tris


def test_min_edge_fraction_reaches_below_min_edge_on_fine_meshes():
    """A floor of 10 cm cells (edges under Min Edge 0.3 m): without ``min_edge_fraction`` nothing is a candidate;
    with 0.3 and every edge split (tolerance < 0), the 0.1 m sides and 0.141 m diagonals halve twice and stop
    below 0.3 x the 0.141 m longest edge (0.042 m): a uniform 4 x 4 split of every cell, (4 n + 1)^2 vertices,
    edges 0.025 m and 0.0354 m. A field that does not vary is not split."""
    n, cell = 6, 0.1
    pts, nrm, tris = _grid(n, cell)
    ones = lambda p, _n: np.ones((len(p), 4))  # noqa: E731
    assert len(refine(pts, nrm, tris, ones, RefineOptions(tolerance=-1.0)).points) == len(pts)
    m = refine(pts, nrm, tris, ones, RefineOptions(tolerance=-1.0, min_edge_fraction=0.3))
    assert len(m.points) == (4 * n + 1) ** 2 and m.levels == 2
    e = np.linalg.norm(m.points[m.triangles] - m.points[np.roll(m.triangles, -1, axis=1)], axis=2)
    assert np.allclose(np.unique(np.round(e, 6)), [cell / 4, np.sqrt(2) * cell / 4])
    # with a tolerance, a field that does not vary is not split at all (the candidates are baked, none is kept)
    flat = refine(pts, nrm, tris, ones, RefineOptions(min_edge_fraction=0.3))
    assert len(flat.points) == len(pts) and flat.levels == 0
