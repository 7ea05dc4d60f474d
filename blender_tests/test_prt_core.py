"""PRT visibility core (bake/visibility_bake.py) against closed forms and independent quadrature."""
from math import pi, sqrt

import numpy as np
import pytest

from shlight_addon.bake.ray_engine import RayScene
from shlight_addon.bake.visibility_bake import (POOL_SIZE, VisibilityBake, bake_vertex_visibility,
                                                snap_to_surface)
from shlight_addon.errors import CancelledError, InvalidGeometryError
from shlight_addon.sh.basis import eval_basis, sh_index

ORDER = 4
K = ORDER * ORDER


def quad(center, u, v):
    """Two triangles of the parallelogram center +- u +- v, front side = cross(u, v)."""
    c, u, v = (np.asarray(a, float) for a in (center, u, v))
    verts = np.array([c - u - v, c + u - v, c + u + v, c - u + v])
    return verts, np.array([[0, 1, 2], [0, 2, 3]])


def uv_sphere(center, radius, rings=48, segments=96):
    """Closed UV sphere (outward triangles)."""
    th = np.linspace(0, pi, rings + 1)[1:-1]
    ph = np.linspace(0, 2 * pi, segments, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    verts = np.concatenate([[[0, 0, 1]], ring, [[0, 0, -1]]]) * radius + np.asarray(center, float)
    faces = []
    idx = lambda r, s: 1 + r * segments + (s % segments)  # noqa: E731
    for s in range(segments):
        faces.append([0, idx(0, s), idx(0, s + 1)])
        faces.append([len(verts) - 1, idx(rings - 2, s + 1), idx(rings - 2, s)])
    for r in range(rings - 2):
        for s in range(segments):
            a, b, c, d = idx(r, s), idx(r + 1, s), idx(r + 1, s + 1), idx(r, s + 1)
            faces += [[a, b, c], [a, c, d]]
    return verts, np.array(faces)


def merge(*meshes):
    vs, fs, off = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def zonal_band_reference(c_lo, c_hi, order=ORDER):
    """Exact SH (m = 0 only) of the indicator of ``c_lo < cos(theta) < c_hi`` (Legendre polynomials integrated)."""
    from numpy.polynomial import legendre
    out = np.zeros(order * order)
    for l in range(order):
        antider = legendre.Legendre.basis(l).integ()
        out[sh_index(l, 0)] = 2 * pi * sqrt((2 * l + 1) / (4 * pi)) * (antider(c_hi) - antider(c_lo))
    return out


def octant_reference(order=ORDER, n=64):
    """SH of the indicator of the +x+y+z octant by Gauss-Legendre quadrature over the octant itself."""
    x, w = np.polynomial.legendre.leggauss(n)
    ct, wt = 0.5 * (x + 1), 0.5 * w             # cos(theta) in (0, 1)
    ph, wp = 0.25 * pi * (x + 1), 0.25 * pi * w  # phi in (0, pi/2)
    C, P = np.meshgrid(ct, ph, indexing="ij")
    S = np.sqrt(1 - C * C)
    dirs = np.stack([S * np.cos(P), S * np.sin(P), C], -1).reshape(-1, 3)
    weights = np.outer(wt, wp).ravel()
    return eval_basis(dirs, order).T @ weights


def mc_sigma(order, rays):
    """Per-coefficient Monte Carlo standard deviation bound for 2R uniform directions of weight 4 pi / 2R.

    An indicator times y_i has variance <= E[y_i^2] = 1 / (4 pi) per direction, so sigma <= 4 pi / sqrt(4 pi 2R).
    The rotated Fibonacci sets do better; this bound is what the tests allow (a few sigma)."""
    return 4 * pi / sqrt(4 * pi * 2 * rays) * np.ones(order * order)


@pytest.fixture(scope="module")
def plane_sphere():
    h, r = 3.0, 1.5
    scene = RayScene(*merge(quad((0, 0, 0), (50, 0, 0), (0, 50, 0)), uv_sphere((0, 0, h), r)))
    return scene, h, r


def test_plane_under_sphere_matches_closed_form(plane_sphere):
    scene, h, r = plane_sphere
    rays = 512
    n_vert = 2 * POOL_SIZE  # the same point with every rotation of the pool (twice)
    pts = np.zeros((n_vert, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (n_vert, 1))
    coeffs = bake_vertex_visibility(scene, pts, nrm, ORDER, rays, seed=3)
    assert coeffs.shape == (n_vert, K) and coeffs.dtype == np.float32
    cos_alpha = sqrt(1 - (r / h) ** 2)
    # DC: (4 pi - blocked solid angle) / sqrt(4 pi); blocked = the sphere's cap plus the lower hemisphere
    blocked = 2 * pi * (1 - cos_alpha) + 2 * pi
    dc = (4 * pi - blocked) / sqrt(4 * pi)
    sigma = mc_sigma(ORDER, rays)
    # the UV sphere is inscribed in the true sphere: its cap is slightly smaller (relative area ~ 1e-3)
    assert np.all(np.abs(coeffs[:, 0] - dc) < 4 * sigma[0] + 2e-3)
    assert abs(coeffs[:, 0].mean() - dc) < 4 * sigma[0] / sqrt(POOL_SIZE) + 2e-3
    ref = zonal_band_reference(0.0, cos_alpha)
    assert ref[0] == pytest.approx(dc)
    mean_err = np.abs(coeffs[:POOL_SIZE].mean(axis=0) - ref)
    assert np.all(mean_err < 4 * sigma / sqrt(POOL_SIZE) + 2e-3), mean_err


def test_isolated_plane_sees_upper_hemisphere():
    scene = RayScene(*quad((0, 0, 0), (1, 0, 0), (0, 1, 0)))
    rays = 256
    pts = np.random.default_rng(1).uniform(-0.9, 0.9, (POOL_SIZE, 3)) * [1, 1, 0]
    nrm = np.tile([0.0, 0.0, 1.0], (POOL_SIZE, 1))
    bake = VisibilityBake(scene, pts, nrm, ORDER, rays)
    coeffs = bake.run()
    ref = zonal_band_reference(0.0, 1.0)  # the hemisphere: DC sqrt(pi), l = 1: sqrt(3 pi)/2
    assert ref[0] == pytest.approx(sqrt(pi)) and ref[2] == pytest.approx(sqrt(3 * pi) / 2)
    sigma = mc_sigma(ORDER, rays)
    assert np.all(np.abs(coeffs - ref) < 4 * sigma)
    assert np.all(np.abs(coeffs.mean(0) - ref) < 4 * sigma / sqrt(POOL_SIZE))
    # hemisphere quadrature weights (2 pi / traced count): an open hemisphere's DC is exact
    np.testing.assert_allclose(coeffs[:, 0], sqrt(pi), rtol=1e-5)
    # 'rays' is the number actually traced (directions above the tangent plane)
    assert abs(bake.rays_traced / POOL_SIZE - rays) <= 2
    # the back side (normal -z, origin offset below the plane) sees the open lower hemisphere
    back = bake_vertex_visibility(scene, pts, -nrm, ORDER, rays)
    assert np.all(np.abs(back - zonal_band_reference(-1.0, 0.0)) < 4 * sigma)


def test_inside_corner_of_box_sees_one_octant():
    floor = quad((5, 5, 0), (5, 0, 0), (0, 5, 0))      # z = 0, front +z
    wall_x = quad((0, 5, 5), (0, 5, 0), (0, 0, 5))     # x = 0, front +x
    wall_y = quad((5, 0, 5), (0, 0, 5), (5, 0, 0))     # y = 0, front +y
    scene = RayScene(*merge(floor, wall_x, wall_y))
    rays = 512
    nrm = np.tile(np.ones(3) / sqrt(3), (POOL_SIZE, 1))
    coeffs = bake_vertex_visibility(scene, np.zeros((POOL_SIZE, 3)), nrm, ORDER, rays, seed=7)
    ref = octant_reference()
    assert ref[0] == pytest.approx(pi / 2 / sqrt(4 * pi))
    sigma = mc_sigma(ORDER, rays)
    assert np.all(np.abs(coeffs - ref) < 4 * sigma)
    assert np.all(np.abs(coeffs.mean(0) - ref) < 4 * sigma / sqrt(POOL_SIZE))


def test_inside_closed_box_everything_is_blocked():
    faces = [quad((0, 0, -1), (1, 0, 0), (0, 1, 0)), quad((0, 0, 1), (1, 0, 0), (0, -1, 0)),
             quad((-1, 0, 0), (0, 0, 1), (0, 1, 0)), quad((1, 0, 0), (0, 1, 0), (0, 0, 1)),
             quad((0, -1, 0), (1, 0, 0), (0, 0, 1)), quad((0, 1, 0), (0, 0, 1), (1, 0, 0))]
    scene = RayScene(*merge(*faces))
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.95, 0.95, (200, 3))
    pts[:50, 2] = -1.0  # on the floor, facing up into the box
    nrm = rng.normal(size=(200, 3))
    nrm[:50] = [0, 0, 1]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    coeffs = bake_vertex_visibility(scene, pts, nrm, ORDER, 128)
    assert np.all(coeffs == 0.0)


def test_seed_is_deterministic_and_rotations_differ(plane_sphere):
    scene, h, r = plane_sphere
    pts = np.zeros((4, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (4, 1))
    a = bake_vertex_visibility(scene, pts, nrm, 3, 64, seed=5)
    b = bake_vertex_visibility(scene, pts, nrm, 3, 64, seed=5)
    c = bake_vertex_visibility(scene, pts, nrm, 3, 64, seed=6)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    # neighbouring vertices use differently rotated sets (no banding): estimates of one point differ
    assert len({tuple(row) for row in a.round(6)}) == 4


def test_chunks_bound_memory_and_cover_all_vertices():
    scene = RayScene(*quad((0, 0, 0), (1, 0, 0), (0, 1, 0)))
    n = 5000
    pts = np.zeros((n, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (n, 1))
    bake = VisibilityBake(scene, pts, nrm, 2, 64, chunk_rays=1 << 13)
    chunks = bake.chunks()
    assert chunks[0][0] == 0 and chunks[-1][1] == n
    assert all(s % POOL_SIZE == 0 for s, _ in chunks)
    assert all(e - s <= bake.chunk_vertices for s, e in chunks)
    assert bake.chunk_vertices * 64 <= max(1 << 13, 64 * POOL_SIZE)
    coeffs = bake.run()
    assert np.all(np.abs(coeffs[:, 0] - sqrt(pi)) < 4 * mc_sigma(2, 64)[0])


def test_progress_can_cancel():
    scene = RayScene(*quad((0, 0, 0), (1, 0, 0), (0, 1, 0)))
    n = 4000
    bake = VisibilityBake(scene, np.zeros((n, 3)), np.tile([0.0, 0, 1], (n, 1)), 2, 64, chunk_rays=1 << 12)
    seen = []
    with pytest.raises(CancelledError):
        bake.run(progress=lambda f: seen.append(f) or f > 0.2)
    assert not bake.finished
    assert 0.2 < seen[-1] < 1.0
    assert np.all(np.diff(seen) >= 0)


def test_bad_input_is_rejected():
    scene = RayScene(*quad((0, 0, 0), (1, 0, 0), (0, 1, 0)))
    nrm = np.tile([0.0, 0, 1], (3, 1))
    with pytest.raises(InvalidGeometryError, match="NaN"):
        bake_vertex_visibility(scene, np.array([[0, 0, np.nan], [0, 0, 0], [0, 0, 0]]), nrm, 4, 64)
    with pytest.raises(InvalidGeometryError, match="shape"):
        bake_vertex_visibility(scene, np.zeros((3, 3)), nrm[:2], 4, 64)
    with pytest.raises(ValueError):
        bake_vertex_visibility(scene, np.zeros((3, 3)), nrm, 0, 64)
    with pytest.raises(ValueError):
        bake_vertex_visibility(scene, np.zeros((3, 3)), nrm, 4, 0)
    with pytest.raises(InvalidGeometryError, match="no faces"):
        RayScene(np.zeros((3, 3)), np.zeros((0, 3), int))
    with pytest.raises(InvalidGeometryError, match="zero-area"):
        RayScene(np.zeros((3, 3)), np.array([[0, 1, 2]]))
    # a vertex without a usable normal is stored as fully blocked and counted
    bake = VisibilityBake(scene, np.zeros((3, 3)), np.array([[0, 0, 1], [0, 0, 0], [0, 0, 1.0]]), 2, 64)
    coeffs = bake.run()
    assert bake.invalid_normals == 1
    assert np.all(coeffs[1] == 0) and coeffs[0, 0] > 1.5
    assert bake.rays_traced == pytest.approx(2 * 64, abs=4)
    assert bake_vertex_visibility(scene, np.zeros((0, 3)), np.zeros((0, 3)), 2, 64).shape == (0, 4)


def test_snap_to_surface_moves_points_along_normals():
    scene = RayScene(*quad((0, 0, 1.0), (5, 0, 0), (0, 5, 0)))
    pts = np.array([[0, 0, 0.0], [1, 1, 1.5], [2, 0, 0.0], [0, 0, -5.0]])
    nrm = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0]])
    snapped, moved = snap_to_surface(scene, pts, nrm, np.array([2.0, 2.0, 0.5, 2.0]))
    assert moved.tolist() == [True, True, False, False]  # 3rd: too far for its reach, 4th: out of reach
    np.testing.assert_allclose(snapped[:2], [[0, 0, 1], [1, 1, 1]], atol=1e-5)
    np.testing.assert_array_equal(snapped[2:], pts[2:])


@pytest.mark.parametrize("rays", [100, 333])
def test_ray_counts_that_are_not_powers_of_two(plane_sphere, rays):
    scene, h, r = plane_sphere
    n_vert = POOL_SIZE + 7  # a partial last group too
    pts = np.zeros((n_vert, 3))
    nrm = np.tile([0.0, 0.0, 1.0], (n_vert, 1))
    bake = VisibilityBake(scene, pts, nrm, 3, rays, chunk_rays=rays * POOL_SIZE)
    coeffs = bake.run()
    assert len(bake.chunks()) == 2
    assert abs(bake.rays_traced / n_vert - rays) <= 2
    cos_alpha = sqrt(1 - (r / h) ** 2)
    ref = zonal_band_reference(0.0, cos_alpha, order=3)
    sigma = mc_sigma(3, rays)
    assert np.all(np.abs(coeffs - ref) < 4 * sigma + 2e-3)
    assert np.all(np.abs(coeffs.mean(0) - ref) < 4 * sigma / sqrt(n_vert) + 2e-3)


def test_bake_runs_blas_single_threaded_and_restores_it():
    """The bake's workers use every core, so numpy's OpenBLAS is held to one thread while it runs (and
    only then): checked through OpenBLAS's own getter, also when the bake is cancelled midway."""
    from shlight_addon.bake import ray_engine
    blas = ray_engine._openblas()
    if not blas:
        pytest.skip("numpy is not linked against OpenBLAS here")
    before = int(blas[0]())
    with ray_engine.single_threaded_blas():
        assert int(blas[0]()) == 1
    assert int(blas[0]()) == before
    verts = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    scene = RayScene(verts, np.array([[0, 1, 2], [0, 2, 3]]))
    pts = np.random.default_rng(0).uniform(-0.9, 0.9, (5000, 3)) * [1, 1, 0]
    bake = VisibilityBake(scene, pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1)), 4, 64, chunk_rays=1 << 12)
    steps = bake.steps()
    next(steps)
    assert int(blas[0]()) == 1
    steps.close()  # cancel
    assert int(blas[0]()) == before and not bake.finished


def test_deferred_commit_and_checked_geometry_give_the_same_hits():
    """RayScene(commit=False) builds its BVH on the first (threaded) query, behind a lock, and
    RayScene(checked=True) keeps zero-area triangles (never hit): the same first hits as the default
    scene, face ids indexing the input faces in both."""
    v, f = merge(quad((0, 0, 0), (50, 0, 0), (0, 50, 0)), uv_sphere((0, 0, 3.0), 1.5))
    v = np.concatenate([v, [[0, 0, 1.0], [1, 0, 1.0], [2, 0, 1.0]]])  # a zero-area triangle at the front
    f = np.concatenate([[[len(v) - 3, len(v) - 2, len(v) - 1]], f])
    ref = RayScene(v, f)
    rng = np.random.default_rng(5)
    d = rng.normal(size=(200000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.tile([0.0, 0.0, 1.0], (len(d), 1)) + rng.uniform(-1, 1, (len(d), 3)) * [2, 2, 0.5]
    prim_ref, t_ref, _ = ref.intersect(o, d)
    assert 0 < (prim_ref >= 0).mean() < 1 and not np.any(prim_ref == 0)  # the zero-area face is never hit
    for kwargs in ({"commit": False}, {"checked": True}, {"commit": False, "checked": True}):
        scene = RayScene(v, f, batch=4096, **kwargs)
        assert scene.committed == kwargs.get("commit", True)
        np.testing.assert_array_equal(scene.occluded(o, d), prim_ref >= 0)  # many batches at once
        assert scene.committed
        prim, t, _ = scene.intersect(o, d)
        np.testing.assert_array_equal(prim, prim_ref)
        np.testing.assert_array_equal(t, t_ref)


def test_direct_geometry_upload_matches_embreex_trianglemesh():
    """RayScene uploads its triangles straight into Embree's buffers where the layout checks pass (Linux
    x64 here); ``direct_upload=False`` (and the fallback when the checks fail) goes through embreex's
    TriangleMesh: both give bit-identical first hits, distances and back-face flags on a closed mesh seen
    from inside and outside."""
    import sys
    v, f = merge(uv_sphere((0, 0, 0), 1.0, rings=40, segments=70), quad((0, 0, -1.5), (4, 0, 0), (0, 4, 0)))
    rng = np.random.default_rng(2)
    d = rng.normal(size=(100000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = rng.uniform(-2, 2, (len(d), 3))
    ref = RayScene(v, f, direct_upload=False)
    assert ref.upload == "embreex"
    expect = ref.intersect(o, d)
    scene = RayScene(v, f)
    if sys.platform == "linux":
        assert scene.upload == "direct"
    got = scene.intersect(o, d)
    assert 0.2 < (expect[0] >= 0).mean() < 0.9 and expect[2].any()
    for a, b in zip(got, expect):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(scene.occluded(o, d), expect[0] >= 0)
