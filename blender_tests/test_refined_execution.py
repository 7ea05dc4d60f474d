"""How the refined bake runs (bake/refined_bake.py: the vertices' bake on a thread of its own beside the first
level, each level chunk's buried-side test on the ray workers): what it bakes, cancelling it, the BLAS state.

References: Monte Carlo visibility integrals of all 16 coefficients traced here (random directions, the SH basis
of sh/basis.py), closed forms (the open hemisphere's DC is sqrt(pi); nothing lies under the floor)."""
import threading
from math import pi, sqrt

import numpy as np
import pytest

from shlight_addon.bake import ray_engine
from shlight_addon.bake.ray_engine import RayScene, embree_status
from shlight_addon.bake.refine import RefineOptions
from shlight_addon.bake.refined_bake import RefinedTwoSidedBake
from shlight_addon.bake.two_sided import oriented_triangles
from shlight_addon.sh.basis import eval_basis

pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex not available")


def _floor_and_box():
    """A 6 m floor (two triangles, every edge long: refined) and a closed box standing on it."""
    floor_v = np.array([[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0.0]])
    floor_t = np.array([[0, 1, 2], [0, 2, 3]])
    lo, hi = np.array([0.2, 0.3, 0.0]), np.array([0.9, 1.0, 0.7])
    box_v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    box_t = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]) + 4
    verts = np.vstack([floor_v, box_v])
    tris, closed = oriented_triangles(verts, np.vstack([floor_t, box_t]))
    return verts, tris, closed, floor_v, floor_t


def _mc_coeffs(scene, point, normal, n=16384, seed=11):
    """All 16 SH coefficients of the visibility over the hemisphere around ``normal`` (Monte Carlo)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[d @ normal < 0] *= -1.0
    prim, _, _ = scene.intersect(np.tile(point + 1e-4 * normal, (n, 1)), d)
    return (eval_basis(d, 4) * (prim < 0)[:, None]).sum(axis=0) * (2 * pi / n)


def _bake(scene, floor_v, floor_t, closed):
    normals = np.tile([0, 0, 1.0], (len(floor_v), 1))
    return RefinedTwoSidedBake(scene, floor_v, normals, floor_t, 4, 256, 0, closed=closed, options=RefineOptions())


def test_refined_points_hold_their_visibility():
    verts, tris, closed, floor_v, floor_t = _floor_and_box()
    scene = RayScene(verts, tris)
    bake = _bake(scene, floor_v, floor_t, closed)
    for _ in bake.steps():
        pass
    assert bake.finished and bake.result.levels >= 2
    pts, axes = bake.result.points, bake.axes
    up = axes[:, 2] > 0
    top = np.where(up[:, None], bake.front, bake.back)
    bottom = np.where(up[:, None], bake.back, bake.front)
    np.testing.assert_allclose(bottom[:, 0], sqrt(pi), rtol=1e-4)          # nothing under the floor
    # outside the box's footprint (inside it the sides are buried and filled): points of every level
    r = np.linalg.norm(pts[:, :2] - [0.55, 0.65], axis=1)
    outside = np.flatnonzero(((pts[:, 0] < 0.15) | (pts[:, 0] > 0.95) | (pts[:, 1] < 0.25) | (pts[:, 1] > 1.05))
                             & (r < 2.5))
    near = outside[np.argsort(r[outside])[:12]]                             # in the box's shadow
    far = outside[np.argsort(-r[outside])[:4]]
    late = np.flatnonzero(np.arange(len(pts)) >= len(floor_v) + 8)          # added by the later levels
    late = late[np.isin(late, outside)][:8]
    pick = np.unique(np.concatenate([near, far, late]))
    ref = np.array([_mc_coeffs(scene, pts[i], np.array([0, 0, 1.0])) for i in pick])
    err = np.linalg.norm(top[pick] - ref, axis=1)
    # 256 stratified rays against 16k random ones: a side or point mixed up is off by the box's whole shadow
    assert err.max() < 0.2, err
    assert np.abs(top[pick, 0] - ref[:, 0]).max() < 0.06
    assert top[near, 0].min() < 0.85 * sqrt(pi)                             # the box's shadow is there


def test_cancel_during_the_vertices_bake_stops_its_thread_and_restores_blas():
    verts, tris, closed, floor_v, floor_t = _floor_and_box()
    scene = RayScene(verts, tris)
    blas = ray_engine._openblas()
    before = int(blas[0]()) if blas else None
    for k in (1, 2, 4, 8):                          # closed after k steps: during the vertices' bake, then later
        bake = _bake(scene, floor_v, floor_t, closed)
        steps = bake.steps()
        for _ in range(k):
            next(steps)
        steps.close()
        assert not any(t.name == "shlight-refine-base" and t.is_alive() for t in threading.enumerate())
        assert not bake.finished and bake.result is None
        if blas:
            assert int(blas[0]()) == before


def test_overlapping_single_threaded_blas_holders_restore_once():
    blas = ray_engine._openblas()
    if not blas:
        pytest.skip("numpy is not linked against OpenBLAS here")
    before = int(blas[0]())
    first, second = ray_engine.single_threaded_blas(), ray_engine.single_threaded_blas()
    first.__enter__()
    second.__enter__()
    first.__exit__(None, None, None)               # the first leaves while the second still runs
    assert int(blas[0]()) == 1
    second.__exit__(None, None, None)
    assert int(blas[0]()) == before


def test_a_mesh_without_long_edges_bakes_on_the_vertices_thread_alone():
    v = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0.0]])
    t = np.array([[0, 1, 2]])
    bake = RefinedTwoSidedBake(RayScene(v, t), v, np.tile([0, 0, 1.0], (3, 1)), t, 4, 64, 0, options=RefineOptions())
    fractions = list(bake.steps())
    assert bake.finished and fractions[-1] == 1.0 and fractions == sorted(fractions)
    assert len(bake.result.points) == 3                              # nothing refined
    np.testing.assert_allclose(bake.front[:, 0], sqrt(pi), rtol=1e-5)   # a lone triangle: open on both sides
    np.testing.assert_allclose(bake.back[:, 0], sqrt(pi), rtol=1e-5)
