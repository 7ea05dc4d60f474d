"""Two-sided PRT bakes (bake/two_sided.py, prt_storage): winding-independent axes, both hemispheres, and the
stale message of one-sided bakes. References: closed forms (an open hemisphere projects to DC sqrt(pi))."""
from math import pi, sqrt

import bpy
import numpy as np
import pytest

from helpers import select_only
from scene_fixtures_twosided import box_mesh, flip_random_half, grid_mesh
from shlight_addon.bake.ray_engine import embree_status
from shlight_addon.bake.two_sided import fill_invalid_sides, mesh_edges, vertex_axes
from shlight_addon.blender import prt_storage

SQRT_PI = sqrt(pi)
pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex not available")


def _arrays(obj):
    mesh = obj.data
    mesh.calc_loop_triangles()
    co = np.array([v.co[:] for v in mesh.vertices])
    tris = np.array([t.vertices[:] for t in mesh.loop_triangles])
    nrm = np.array([v.normal[:] for v in mesh.vertices])
    return co, tris, nrm


@pytest.mark.parametrize("shape", ["grid", "ico", "cube"])
def test_axes_do_not_depend_on_the_face_winding(blank, shape):
    """Flipping a random half of the faces leaves every vertex's bake axis the same line (up to its sign);
    on the unflipped mesh the axis is Blender's vertex normal (the one-sided bake's hemisphere)."""
    if shape == "grid":
        obj = grid_mesh("G", 9, 2.0)
    elif shape == "ico":
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=1.0)
        obj = bpy.context.active_object
    else:
        bpy.ops.mesh.primitive_cube_add(size=2.0)
        obj = bpy.context.active_object
    co, tris, nrm = _arrays(obj)
    before = vertex_axes(co, tris, nrm)
    np.testing.assert_allclose(before, nrm, atol=1e-5)
    flip_random_half(obj, seed=3)
    co2, tris2, nrm2 = _arrays(obj)
    after = vertex_axes(co2, tris2, nrm2)
    # the flip changed Blender's normals (mixed vertices): the axes did not
    assert np.abs(np.einsum("ij,ij->i", nrm2, nrm)).min() < 0.99
    tol = 1e-6
    assert np.abs(np.einsum("ij,ij->i", after, before)).min() > 1 - tol
    # the side looking into a closed solid: towards the centre on the closed shapes, none on the open grid
    _, inside = vertex_axes(co2, tris2, nrm2, with_inside=True)
    if shape == "grid":
        assert not inside.any()
    else:
        assert np.all(inside.sum(axis=0) == 1)
        towards_centre = np.einsum("ij,ij->i", after, -co2) > 0          # the axis points inwards
        np.testing.assert_array_equal(inside[0], towards_centre)


def test_single_sided_plane_bakes_both_hemispheres(blank):
    """A lone plane whose faces point down: both sides see an open hemisphere (DC sqrt(pi) exactly); the
    one-sided bake stored the upper side as blocked (0)."""
    plane = grid_mesh("Down", 5, 2.0, down=True)
    plane.shlight.role = "STATIC"
    select_only([plane])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=64) == {"FINISHED"}
    front, back, axes = prt_storage.read_two_sided(plane.data)
    np.testing.assert_allclose(axes, np.tile([0, 0, -1.0], (25, 1)), atol=1e-6)
    np.testing.assert_allclose(front[:, 0], SQRT_PI, rtol=1e-5)
    np.testing.assert_allclose(back[:, 0], SQRT_PI, rtol=1e-5)
    # band 1, m = 0 (z): +-sqrt(pi/3) * sqrt(3) / 2 ... the hemisphere about -z and +z have opposite z lobes
    assert front[:, 2].max() < -0.5 and back[:, 2].min() > 0.5
    assert prt_storage.bake_status(plane, 4)[0]
    meta = prt_storage.read_meta(plane.data)
    assert meta["sides"] == 2 and meta["rays_traced"] >= 2 * 64 * 25 * 0.9


def test_flipped_faces_bake_the_same_visibility(blank):
    """A floor under a box, baked with the faces as built and again with half the floor's and the box's faces
    flipped: every vertex holds the same two hemispheres (swapped where its axis flipped), bit for bit up to
    float rounding (the two sides of a vertex use one direction set, split by the axis)."""
    floor = grid_mesh("Floor", 11, 4.0)
    box = box_mesh("Box", (-0.5, -0.5, 0.3), (0.5, 0.5, 1.0))
    for o in (floor, box):
        o.shlight.role = "STATIC"
    select_only([floor])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=64) == {"FINISHED"}
    f0, b0, a0 = prt_storage.read_two_sided(floor.data)
    flip_random_half(floor, 1)
    flip_random_half(box, 2)
    select_only([floor])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=64) == {"FINISHED"}
    f1, b1, a1 = prt_storage.read_two_sided(floor.data)
    same = np.einsum("ij,ij->i", a0, a1) > 0
    assert (~same).any() and same.any()
    np.testing.assert_allclose(np.where(same[:, None], f1, b1), f0, atol=2e-5)
    np.testing.assert_allclose(np.where(same[:, None], b1, f1), b0, atol=2e-5)
    assert f0[:, 0].min() < 0.8 * SQRT_PI  # the box really shadows


def test_one_sided_bake_reads_stale_with_a_rebake_message(blank):
    plane = grid_mesh("Old", 3, 2.0)
    vis = np.zeros((9, 16), np.float32)
    vis[:, 0] = SQRT_PI
    prt_storage.write_visibility(plane.data, vis, {"order": 4, "vertices": 9, "mode": "SCENE", "rays": 16,
                                                   "geometry_hash": ""})
    ok, message = prt_storage.bake_status(plane, 4)
    assert not ok and "one-sided" in message and "re-bake" in message
    assert prt_storage.read_two_sided(plane.data) is None
    from shlight_addon.blender import draw, receiver_cache
    plane.shlight.role = "STATIC"
    report = draw.DrawReport()
    prt, _meta, _axes = receiver_cache.read_prt(plane, 4, report)
    assert prt is None and any("one-sided" in w and "re-bake" in w for w in report.warnings)


def test_fill_takes_the_same_side_of_valid_neighbours():
    """A chain 0-1-2-3 whose vertex 1 has its axis reversed: vertex 3's invalid front takes vertex 2's front;
    vertex 0's invalid back takes vertex 1's FRONT (their axes point opposite ways); unreachable sides stay."""
    k = 4
    front = np.arange(4 * k, dtype=np.float32).reshape(4, k)
    back = -front - 100
    axes = np.array([[0, 0, 1], [0, 0, -1], [0, 0, 1], [0, 0, 1.0]])
    edges = mesh_edges(np.array([[0, 1, 2], [1, 2, 3]]), 4)
    f_ok = np.array([True, True, True, False])
    b_ok = np.array([False, True, True, True])
    f, b, filled = fill_invalid_sides(front, back, f_ok, b_ok, axes, edges)
    # vertex 3 neighbours 1 (reversed: its back) and 2 (front)
    np.testing.assert_allclose(f[3], (back[1] + front[2]) / 2)
    np.testing.assert_allclose(b[0], (front[1] + back[2]) / 2)
    np.testing.assert_array_equal(f[:3], front[:3])
    assert filled.sum() == 2


BOX_LO, BOX_HI = np.array([-0.33, -0.27, -0.15]), np.array([0.31, 0.37, 0.45])


def _floor_with_buried_box():
    """A floor (10 cm grid) with a closed box pushed 15 cm into it (the box's winding randomised): ``(scene,
    co, axes, edges, under)``, ``under`` the floor vertices inside the box's footprint."""
    from shlight_addon.bake.ray_engine import RayScene
    from shlight_addon.bake.two_sided import oriented_triangles
    floor = grid_mesh("Floor", 31, 3.0)
    box = box_mesh("Box", tuple(BOX_LO), tuple(BOX_HI))
    co_f, t_f, n_f = _arrays(floor)
    co_b, _, _ = _arrays(box)
    flip_random_half(box, 4)                       # the box's winding must not matter
    _, t_b2, _ = _arrays(box)
    verts = np.concatenate([co_f, co_b])
    tris, closed = oriented_triangles(verts, np.concatenate([t_f, t_b2 + len(co_f)]))
    scene = RayScene(verts, tris)
    axes = vertex_axes(co_f, t_f, n_f)
    edges = mesh_edges(t_f, len(co_f))
    under = (co_f[:, 0] > BOX_LO[0]) & (co_f[:, 0] < BOX_HI[0]) & (co_f[:, 1] > BOX_LO[1]) & (co_f[:, 1] < BOX_HI[1])
    return scene, co_f, axes, edges, closed, under


def _upper_dc(scene, points, n=4000, seed=0):
    """DC of the upper hemisphere's visibility at each point from ``n`` independent random casts."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = np.abs(d[:, 2])
    return np.array([SQRT_PI * (~scene.occluded(np.repeat((q + [0, 0, 1e-4])[None], n, 0), d)).mean()
                     for q in points])


def test_buried_floor_vertices_are_baked_at_the_visible_surface(blank):
    """MOVE: the floor vertices under the box are found buried (their upper rays first hit the box's back
    faces); those next to the outside are re-baked at the foot of the box's wall, whose visible fraction of the
    upper hemisphere independent random casts give (DC = sqrt(pi) x visible fraction); the one-sided bake left
    them fully blocked (DC 0)."""
    from shlight_addon.bake.two_sided import TwoSidedBake, surface_points
    scene, co_f, axes, edges, closed, under = _floor_with_buried_box()
    bake = TwoSidedBake(scene, co_f, axes, 4, 256, edges=edges, closed=closed, buried="MOVE")
    bake.run()
    assert under.sum() == 42                                    # 7 x 6 grid vertices
    np.testing.assert_array_equal(~bake.front_ok, under)      # exactly the vertices under the box
    np.testing.assert_array_equal(~bake.back_ok, under)       # (the box reaches below the floor too)
    idx, q = surface_points(scene, co_f, axes, bake.front_ok, edges, 1.0)
    assert set(idx) <= set(np.flatnonzero(under)) and len(idx) == 22   # the ring next to the outside
    lo, hi = BOX_LO[:2], BOX_HI[:2]
    gap = np.linalg.norm(np.maximum(np.maximum(lo - q[:, :2], q[:, :2] - hi), 0.0), axis=1)
    assert np.all(gap > 0) and np.all(gap < 0.002)             # just outside the wall's foot
    expect = _upper_dc(scene, q[:6])
    for v, e in zip(idx[:6], expect):
        assert abs(bake.front[v, 0] - e) < 0.06 * SQRT_PI, (bake.front[v, 0], e)
    assert bake.front[under, 0].min() > 0.3 * SQRT_PI            # no buried side stays black


def test_buried_floor_vertices_fit_the_visible_parts_of_their_edges(blank):
    """FIT (the default): a buried vertex's value is what the renderer's linear interpolation needs on the
    visible parts of its edges. Reference: on every edge from an outside vertex to a buried one, the visible
    part (up to the box's footprint, found from the box's coordinates) is sampled at 5 points by independent
    random casts; the interpolated DC of the fit stays closer to them than MOVE's (the foot's value copied to
    the vertex), and within 0.05 sqrt(pi) in RMS."""
    from shlight_addon.bake.two_sided import TwoSidedBake
    scene, co_f, axes, edges, closed, under = _floor_with_buried_box()
    fit = TwoSidedBake(scene, co_f, axes, 4, 256, edges=edges, closed=closed)
    fit.run()
    move = TwoSidedBake(scene, co_f, axes, 4, 256, edges=edges, closed=closed, buried="MOVE")
    move.run()
    assert fit.buried == "FIT"
    np.testing.assert_array_equal(~fit.front_ok, under)
    e = np.concatenate([edges, edges[:, ::-1]])
    e = e[~under[e[:, 0]] & under[e[:, 1]]]                      # outside u -> buried v
    taus, us, vs = [], [], []
    for u, v in e:
        a, b = co_f[u, :2], co_f[v, :2]
        # where the segment enters the footprint (slab method on the box's x/y range)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (BOX_LO[:2] - a) / (b - a), (BOX_HI[:2] - a) / (b - a)
        t_in = np.nanmax(np.where(np.isfinite(t1), np.minimum(t1, t2), -np.inf))
        for k in range(5):
            taus.append(t_in * (k + 0.5) / 5)
            us.append(u)
            vs.append(v)
    taus, us, vs = np.array(taus), np.array(us), np.array(vs)
    truth = _upper_dc(scene, co_f[us] + taus[:, None] * (co_f[vs] - co_f[us]), n=2000, seed=1)

    def rms(bake):
        shown = (1 - taus) * bake.front[us, 0] + taus * bake.front[vs, 0]
        return float(np.sqrt(np.mean((shown - truth) ** 2)))

    r_fit, r_move = rms(fit), rms(move)
    print("visible edge parts: RMS DC error FIT %.4f, MOVE %.4f (sqrt(pi) = %.3f)" % (r_fit, r_move, SQRT_PI))
    assert r_fit < 0.05 * SQRT_PI, r_fit
    assert r_fit < 0.8 * r_move, (r_fit, r_move)


def test_bake_meta_of_a_large_bake_is_stored_whole(blank):
    """A large scene's bake counts more rays than an ID property's C int holds (2^31): the meta is still
    stored (as a float) with the attributes (the conference room's refined bake failed in its commit)."""
    plane = grid_mesh("Big", 3, 2.0)
    vis = np.zeros((9, 16), np.float32)
    vis[:, 0] = SQRT_PI
    axes = np.tile([0.0, 0.0, 1.0], (9, 1))
    meta = {"order": 4, "vertices": 9, "mode": "SCENE", "rays": 16, "geometry_hash": "",
            "rays_traced": 5_000_000_000}
    prt_storage.write_two_sided(plane.data, vis, vis, axes, meta)
    stored = prt_storage.read_meta(plane.data)
    assert stored["rays_traced"] == 5e9 and stored["sides"] == 2 and stored["order"] == 4
    front = prt_storage.read_visibility(plane.data)
    assert np.allclose(front[:, 0], SQRT_PI)
