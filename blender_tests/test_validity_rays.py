"""The buried-side test's lean ray kernel (bake/validity_rays.py, RayScene.first_hits_batch).

References: the directions built one vertex at a time from their definition (Fibonacci hemisphere, golden-angle
twist about Z, the axis frame), closed-form geometry (a point inside a closed box sees only its back faces, one
outside none), and RayScene.intersect's first hits classified in float64."""
from math import pi, sqrt

import numpy as np
import pytest

from shlight_addon.bake.ray_engine import RayScene, embree_status
from shlight_addon.bake.two_sided import side_validity
from shlight_addon.bake.validity_rays import side_fractions, side_rays
from shlight_addon.sh.sampling import hemisphere_local
from shlight_addon.sh.sampling import frame_from_normal

pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex not available")
GOLDEN = pi * (3.0 - sqrt(5.0))


def _box(lo, hi):
    """A closed box, outward wound, plus one zero-area triangle first (so Embree's face ids differ from the input's)."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [(0, 0, 1)] + [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return v, np.array(tris)


def test_directions_are_the_twisted_fibonacci_hemisphere_in_the_axis_frame():
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    points = rng.normal(size=(40, 3))
    idx = np.array([0, 3, 7, 11, 39])
    n, eps = 32, 1e-3
    for sign in (1.0, -1.0):
        origins, dirs = side_rays(points, axes, idx, sign, hemisphere_local(n), eps)
        assert origins.dtype == np.float32 and dirs.dtype == np.float32 and dirs.shape == (len(idx) * n, 3)
        for row, v in enumerate(idx):
            frame = frame_from_normal(axes[v:v + 1])[0]
            c, s = np.cos(GOLDEN * v), np.sin(GOLDEN * v)
            want = []
            for i in range(n):
                z = 1.0 - (i + 0.5) / n
                r = sqrt(1.0 - z * z)
                x, y = r * np.cos(GOLDEN * i), r * np.sin(GOLDEN * i)
                want.append(sign * frame @ np.array([c * x - s * y, s * x + c * y, z]))
            got = dirs[row * n:(row + 1) * n]
            np.testing.assert_allclose(got, np.array(want), atol=2e-7)
            assert (got @ (sign * axes[v]) > 0).all()                         # all on the side's hemisphere
            np.testing.assert_allclose(origins[row * n:(row + 1) * n],
                                       np.tile(points[v] + sign * eps * axes[v], (n, 1)), atol=1e-6)


def test_fractions_match_first_hits_classified_in_float64_and_the_closed_form():
    v, f = _box((-1, -1, -1), (1, 1, 1))
    floor_v = np.array([[-5, -5, -2], [5, -5, -2], [5, 5, -2], [-5, 5, -2.0]])
    verts = np.vstack([v, floor_v])
    faces = np.vstack([f, np.array([[0, 1, 2], [0, 2, 3]]) + len(v)])
    scene = RayScene(verts, faces)
    assert scene.n_triangles == len(faces) - 1                      # the zero-area face was dropped
    closed = np.zeros(len(faces), bool)
    closed[1:len(f)] = True                                          # the box's faces; the floor is open
    points = np.array([[0.1, 0.2, 0.0], [0.0, 0.0, 3.0], [0.5, -0.3, 0.4], [3.0, 0.0, -1.5]])
    axes = np.array([[0, 0, 1.0], [0, 0, 1.0], [1, 0, 0.0], [0, 0, 1.0]])
    reach = np.array([0.5, 0.5, 2.0, 0.2])
    n = 32
    local = hemisphere_local(n)
    for sign in (1.0, -1.0):
        idx = np.arange(len(points))
        back, near = side_fractions(scene, points, axes, idx, sign, local, closed[scene.face_index], reach)
        o, d = side_rays(points, axes, idx, sign, local, scene.ray_epsilon())
        prim, t, _ = scene.intersect(np.ascontiguousarray(o), d)
        ng_back = np.zeros(len(d), bool)
        hit = prim >= 0
        tri = verts[faces[prim[hit]]]
        ng = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        ng_back[hit] = np.einsum("ij,ij->i", ng, d[hit].astype(np.float64)) > 0
        ref_back = (ng_back & closed[np.maximum(prim, 0)]).reshape(-1, n).mean(axis=1)
        ref_near = (t.reshape(-1, n) < reach[:, None]).mean(axis=1)
        np.testing.assert_array_equal(back, ref_back)
        np.testing.assert_array_equal(near, ref_near)
        # closed form: inside the box every first hit is one of its back faces; outside none is
        np.testing.assert_array_equal(back[[0, 2]], 1.0)
        np.testing.assert_array_equal(back[[1, 3]], 0.0)
    # the whole test: the inside points' sides are buried, the outside ones' valid; the floor's back faces
    # (open patch) never count
    front_ok, back_ok, front_frac, back_frac = side_validity(scene, points, axes, n, 0.5, closed)
    np.testing.assert_array_equal(front_ok, [False, True, False, True])
    np.testing.assert_array_equal(back_ok, [False, True, False, True])


def test_first_hits_batch_agrees_with_intersect_batch():
    v, f = _box((-1, -1, -1), (1, 1, 1))
    scene = RayScene(v, f)
    rng = np.random.default_rng(8)
    o = rng.uniform(-2, 2, size=(2000, 3)).astype(np.float32)
    d = rng.normal(size=(2000, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    prim, tfar, back = scene.first_hits_batch(o, d)
    ref_prim, ref_t, ref_back = scene.intersect_batch(o, d)
    hit = prim >= 0
    assert hit.any() and (~hit).any()
    np.testing.assert_array_equal(np.where(hit, scene.face_index[np.maximum(prim, 0)], -1), ref_prim)
    np.testing.assert_array_equal(tfar[hit].astype(np.float64), ref_t[hit])
    assert (tfar[~hit] > 1e30).all() and np.isinf(ref_t[~hit]).all()
    np.testing.assert_array_equal(back, ref_back)
