"""bpy.ops.shlight.bake_visibility end to end: storage, modes, modifiers, bad input, cancel, save/reload.

The per-vertex path (``refine=False``: large faces are otherwise baked on refined copies, test_refined_bake.py)."""
from math import asin, pi, sqrt

import bpy
import numpy as np
import pytest

from helpers import make_mesh_object, select_only
from shlight_addon.bake.ray_engine import RayScene
from shlight_addon.blender import prt_storage
from shlight_addon.blender.jobs import run_job
from shlight_addon.blender.ops_bake import SHLIGHT_OT_bake_visibility, make_bake_job
from shlight_addon.blender.scene_arrays import evaluated_mesh_arrays
from shlight_addon.errors import CancelledError, InvalidGeometryError
from shlight_addon.sh.basis import eval_basis
from shlight_addon.sh.sampling import stratified_sphere

SQRT_PI = sqrt(pi)


def mc_sigma(rays):
    """Monte Carlo bound on one coefficient's standard deviation (2R directions of weight 4 pi / 2R)."""
    return 4 * pi / sqrt(4 * pi * 2 * rays)


def dc_sigma(rays, p=0.5):
    """Standard deviation of the DC estimate when a fraction p of the sphere is visible (binomial, 2R directions)."""
    return sqrt(4 * pi) * sqrt(p * (1 - p) / (2 * rays))


def grid(name, n, size, z=0.0, collection=None):
    """An n x n vertex grid of quads spanning [-size/2, size/2]^2 at height z, normals +z."""
    xs = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    verts = np.stack([X.ravel(), Y.ravel(), np.full(n * n, z)], 1)
    idx = np.arange(n * n).reshape(n, n)
    faces = np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1)
    return make_mesh_object(name, verts, faces, collection)


def quad_object(name, center, u, v):
    c, u, v = (np.asarray(a, float) for a in (center, u, v))
    return make_mesh_object(name, [c - u - v, c + u - v, c + u + v, c - u + v], [[0, 1, 2, 3]])


def uv_sphere(name, radius, location):
    bpy.ops.mesh.primitive_uv_sphere_add(radius=radius, location=location, segments=64, ring_count=32)
    obj = bpy.context.active_object
    obj.name = name
    return obj


def deselect_all():
    for obj in bpy.context.view_layer.objects:
        obj.select_set(False)


def centre_index(obj):
    co = np.array([v.co[:] for v in obj.data.vertices])
    return int(np.argmin(np.linalg.norm(co[:, :2], axis=1)))


def reference_visibility(scene, point, normal, n=20000, seed=11):
    """Independent SH visibility of one point: stratified random sphere directions, first-hit casts."""
    dirs = stratified_sphere(n, np.random.default_rng(seed))
    up = dirs @ normal > 0
    origin = np.asarray(point, float) + normal * scene.ray_epsilon()
    prim, _, _ = scene.intersect(np.tile(origin, (up.sum(), 1)), dirs[up])
    vis = np.zeros(n)
    vis[np.nonzero(up)[0]] = prim < 0
    return eval_basis(dirs, 4).T @ vis * (4 * pi / n)


def test_operator_and_panel_registered():
    assert bpy.ops.shlight.bake_visibility.get_rna_type().identifier == "SHLIGHT_OT_bake_visibility"
    assert bpy.types.SHLIGHT_PT_prt_bake.bl_parent_id == "SHLIGHT_PT_main"
    assert "UNDO" in SHLIGHT_OT_bake_visibility.bl_options  # one undo step restores the previous state


def test_scene_bake_plane_under_sphere_closed_form_and_layout(blank):
    plane = grid("Plane", 5, 40.0)
    h, r = 3.0, 1.5
    sphere = uv_sphere("Ball", r, (0, 0, h))
    user = plane.data.color_attributes.new("UserCol", "BYTE_COLOR", "CORNER")
    plane.data.color_attributes.active_color = user
    deselect_all()  # nothing selected: every Static object is a receiver (and a caster)
    assert bpy.ops.shlight.bake_visibility(order=4, rays=1024, mode="SCENE", refine=False) == {"FINISHED"}
    for obj in (plane, sphere):
        meta = prt_storage.read_meta(obj.data)
        assert set(prt_storage.META_KEYS) <= set(meta)
        assert (meta["order"], meta["rays"], meta["mode"], meta["vertices"]) == (4, 1024, "SCENE",
                                                                                 len(obj.data.vertices))
        assert prt_storage.bake_status(obj, 4)[0]
    names = prt_storage.attribute_names(4)
    assert names == ["shl_vis_0", "shl_vis_1", "shl_vis_2", "shl_vis_3"]
    for name in names:
        attr = plane.data.attributes[name]
        assert (attr.data_type, attr.domain) == ("FLOAT_COLOR", "POINT")
    assert plane.data.color_attributes.active_color_name == "UserCol"  # the user's choice is kept
    coeffs = prt_storage.read_visibility(plane.data)
    assert coeffs.shape == (25, 16)
    # layout: coefficient 4a + c in attribute a, channel c
    raw = np.empty(25 * 4, np.float32)
    plane.data.attributes["shl_vis_2"].data.foreach_get("color", raw)
    np.testing.assert_array_equal(raw.reshape(25, 4), coeffs[:, 8:12])
    # the vertex under the sphere: hemisphere minus the sphere's cap (closed form)
    c = np.cos(asin(r / h))
    dc = (4 * pi - 2 * pi * (1 - c) - 2 * pi) / sqrt(4 * pi)
    # a UV sphere of 64 x 32 is inscribed in the true one: allow its ~0.5 % smaller cap
    assert abs(coeffs[centre_index(plane), 0] - dc) < 4 * dc_sigma(1024) + 0.01 * dc
    # a far corner sees (almost) the full hemisphere: the sphere subtends < 1 % of it there
    corner = int(np.argmax(np.linalg.norm([v.co[:] for v in plane.data.vertices], axis=1)))
    assert abs(coeffs[corner, 0] - SQRT_PI) < 4 * dc_sigma(1024) + 0.01 * SQRT_PI


def test_storage_order3_channels_and_lower_order_rebake(blank):
    plane = grid("P", 3, 2.0)
    select_only([plane])
    assert bpy.ops.shlight.bake_visibility(order=3, rays=64, refine=False) == {"FINISHED"}
    assert prt_storage.attribute_names(3) == ["shl_vis_0", "shl_vis_1", "shl_vis_2"]
    raw = np.empty(9 * 4, np.float32)
    plane.data.attributes["shl_vis_2"].data.foreach_get("color", raw)
    coeffs = prt_storage.read_visibility(plane.data)
    assert coeffs.shape == (9, 9)
    np.testing.assert_array_equal(raw.reshape(9, 4)[:, 0], coeffs[:, 8])
    assert np.all(raw.reshape(9, 4)[:, 1:] == 0.0)  # unused channels are 0
    assert bpy.ops.shlight.bake_visibility(order=2, rays=64, refine=False) == {"FINISHED"}
    assert "shl_vis_1" not in plane.data.attributes and "shl_vis_2" not in plane.data.attributes
    assert prt_storage.read_visibility(plane.data).shape == (9, 4)
    assert prt_storage.bake_status(plane, 2)[0]
    ok, message = prt_storage.bake_status(plane, 4)
    assert not ok and "order" in message


def test_bake_status_detects_missing_and_stale(blank):
    plane = grid("P", 3, 2.0)
    assert prt_storage.bake_status(plane) == (False, "no visibility bake")
    select_only([plane])
    bpy.ops.shlight.bake_visibility(order=2, rays=32, mode="SCENE", refine=False)
    assert prt_storage.bake_status(plane)[0]
    plane.location.x += 1.0
    bpy.context.view_layer.update()
    ok, message = prt_storage.bake_status(plane)
    assert not ok and "stale" in message  # a world-space bake moved
    bpy.ops.shlight.bake_visibility(order=2, rays=32, mode="SELF", refine=False)
    plane.location.x += 1.0
    plane.rotation_euler.z = 1.0
    bpy.context.view_layer.update()
    assert prt_storage.bake_status(plane)[0]  # a self bake moves with its object
    plane.data.vertices[4].co.z += 0.1
    ok, message = prt_storage.bake_status(plane)
    assert not ok and "stale" in message
    plane.data.vertices.add(1)
    ok, message = prt_storage.bake_status(plane)
    assert not ok and "vertices" in message


@pytest.mark.parametrize("edit", ["vertex", "move"])
def test_an_edit_during_the_bake_leaves_it_stale(blank, edit):
    """The stored geometry hash is the one of the geometry that was gathered and baked: a mesh edited
    (or an object moved) while the job runs is reported stale afterwards, not fresh."""
    plane = grid("Edited", 6, 2.0)
    select_only([plane])
    job = make_bake_job(bpy.context, "SCENE", 2, 32)
    if edit == "vertex":
        plane.data.vertices[7].co.z += 0.05
    else:
        plane.location.y += 0.5
        bpy.context.view_layer.update()
    run_job(job)
    job.commit(bpy.context)
    ok, message = prt_storage.bake_status(plane)
    assert not ok and "stale" in message, message
    bpy.ops.shlight.bake_visibility(order=2, rays=32, mode="SCENE", refine=False)  # baked as it is now: fresh
    assert prt_storage.bake_status(plane)[0]


def _car(name):
    """A floor quad (2 x 2) with a roof quad (2 x 2, facing down) 1 above it: one object."""
    verts = [(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0), (-1, -1, 1), (-1, 1, 1), (1, 1, 1), (1, -1, 1),
             (0, 0, 0)]
    faces = [(0, 1, 8), (1, 2, 8), (2, 3, 8), (3, 0, 8), (4, 5, 6), (4, 6, 7)]
    obj = make_mesh_object(name, verts, faces)
    obj.shlight.role = "STATIC_MOVING"
    return obj


def test_self_mode_object_space_own_geometry_only(blank):
    car = _car("Car")
    blocker = quad_object("Blocker", (0, 0, -3), (50, 0, 0), (0, -50, 0))  # Static, below: ignored by SELF
    blocker.data.flip_normals()
    deselect_all()  # nothing selected + SELF: every Static-moving object
    assert bpy.ops.shlight.bake_visibility(order=4, rays=1024, mode="SELF", refine=False) == {"FINISHED"}
    assert prt_storage.read_meta(blocker.data) is None
    first = prt_storage.read_visibility(car.data)
    assert prt_storage.read_meta(car.data)["mode"] == "SELF"
    # floor centre under a 2 x 2 roof at height 1: rectangle solid angle 4 asin(ab / sqrt((a^2+4h^2)(b^2+4h^2)))
    omega = 4 * asin(4 / sqrt((4 + 4) * (4 + 4)))
    dc = (2 * pi - omega) / sqrt(4 * pi)
    assert abs(first[8, 0] - dc) < 4 * dc_sigma(1024)
    # move and rotate the car: the self bake is in object space, so it does not change
    car.location = (5, -2, 7)
    car.rotation_euler = (0.7, 0.2, 2.0)
    bpy.context.view_layer.update()
    select_only([car])
    bpy.ops.shlight.bake_visibility(order=4, rays=1024, mode="SELF", refine=False)
    np.testing.assert_allclose(prt_storage.read_visibility(car.data), first, atol=2e-5)


def test_many_objects_share_one_scene(blank):
    a = grid("A", 3, 2.0)
    b = grid("B", 3, 2.0, z=1.0)
    b.data.flip_normals()  # B faces down onto A; A's top is blocked by B and B's underside by A
    select_only([a, b])
    assert bpy.ops.shlight.bake_visibility(order=2, rays=256, refine=False) == {"FINISHED"}
    ca, cb = prt_storage.read_visibility(a.data), prt_storage.read_visibility(b.data)
    # centres: the other 2 x 2 square at distance 1 blocks the same solid angle
    omega = 4 * asin(4 / sqrt((4 + 4) * (4 + 4)))
    dc = (2 * pi - omega) / sqrt(4 * pi)
    assert abs(ca[4, 0] - dc) < 4 * dc_sigma(256)
    assert abs(cb[4, 0] - dc) < 4 * dc_sigma(256)


def test_count_preserving_modifier_bakes_evaluated_positions(blank):
    receiver = grid("Recv", 4, 2.0)
    roof = quad_object("Roof", (0, 0, 1.0), (50, 0, 0), (0, -50, 0))  # faces down at z = 1
    select_only([receiver])
    bpy.ops.shlight.bake_visibility(order=2, rays=128, refine=False)
    # under a 100 x 100 roof at height 1 only rays within atan(1/49) of the horizon escape:
    # solid angle < 2 pi sin(atan(1/49)) = 0.128 sr, DC < 0.036
    assert np.all(prt_storage.read_visibility(receiver.data)[:, 0] < 0.036 + 4 * dc_sigma(128, 0.02))
    mod = receiver.modifiers.new("lift", "DISPLACE")
    mod.strength, mod.mid_level = 4.0, 0.5  # no texture: +2 along the normal, above the roof
    bpy.context.view_layer.update()
    bpy.ops.shlight.bake_visibility(order=2, rays=128, refine=False)
    assert prt_storage.read_meta(receiver.data)["placement"] == "EVALUATED"
    assert np.all(np.abs(prt_storage.read_visibility(receiver.data)[:, 0] - SQRT_PI) < 4 * dc_sigma(128))
    assert roof.data.attributes.get("shl_vis_0") is None


def test_subdivision_bakes_original_vertices_on_evaluated_surface(blank):
    dent = grid("Dent", 5, 4.0)
    c = centre_index(dent)
    dent.data.vertices[c].co.z = -0.6  # a concave dent: the subdivided surface lies above this vertex
    dent.data.update()
    mod = dent.modifiers.new("subd", "SUBSURF")
    mod.levels = 2
    bpy.context.view_layer.update()
    select_only([dent])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=1024, refine=False) == {"FINISHED"}
    meta = prt_storage.read_meta(dent.data)
    assert meta["placement"] == "SNAPPED" and meta["vertices"] == 25
    coeffs = prt_storage.read_visibility(dent.data)
    assert coeffs.shape == (25, 16)
    ev = evaluated_mesh_arrays(dent, bpy.context.evaluated_depsgraph_get(), "WORLD")
    scene = RayScene(ev.vertices, ev.triangles)
    # the scenario matters: from the cage vertex itself, straight up hits the evaluated surface
    prim, _, _ = scene.intersect(np.array([[0, 0, -0.6]]), np.array([[0, 0, 1.0]]))
    assert prim[0] >= 0
    # reference: the evaluated surface point above the cage vertex (by symmetry at x = y = 0),
    # with independent rays; the baked vertex keeps its original normal (+z here by symmetry)
    top = ev.vertices[np.argmin(np.linalg.norm(ev.vertices[:, :2], axis=1))]
    ref = reference_visibility(scene, top, np.array([0, 0, 1.0]))
    assert abs(coeffs[c, 0] - ref[0]) < 4 * dc_sigma(1024) + 4 * dc_sigma(10000)
    assert coeffs[c, 0] > 0.8 * SQRT_PI  # a shallow dent still sees most of the sky
    # the subdivision modifier carries the attributes to the evaluated mesh (what a renderer draws)
    ob_eval = dent.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh_eval = ob_eval.to_mesh()
    try:
        on_eval = prt_storage.read_visibility(mesh_eval, order=4)
        assert on_eval.shape == (len(mesh_eval.vertices), 16)
        near = [int(np.argmin(np.linalg.norm(ev.vertices[:, :2] - p[:2], axis=1)))
                for p in np.array([v.co[:] for v in dent.data.vertices])]
        np.testing.assert_allclose(on_eval[near][[c, 0]], coeffs[[c, 0]], atol=1e-5)  # centre and a corner
    finally:
        ob_eval.to_mesh_clear()


def test_negative_scale_is_baked_with_outward_normals(blank):
    plane = grid("Mirror", 3, 2.0)
    plane.scale = (-1.0, 1.0, 1.0)
    roof = quad_object("Roof", (0, 0, -1.0), (50, 0, 0), (0, 50, 0))  # below, facing up: opens the top only
    select_only([plane])
    job = make_bake_job(bpy.context, "SCENE", 2, 64)
    assert any("negative scale" in m for _, m in job.notes)
    assert bpy.ops.shlight.bake_visibility(order=2, rays=64, refine=False) == {"FINISHED"}
    coeffs = prt_storage.read_visibility(plane.data)
    assert np.all(np.abs(coeffs[:, 0] - SQRT_PI) < 4 * dc_sigma(64))  # the +z side stays the open side
    assert np.all(coeffs[:, 2] > 0)  # the l = 1, m = 0 coefficient: light from above, not below
    assert roof.data.attributes.get("shl_vis_0") is None


def _assert_untouched(*objs):
    for obj in objs:
        assert prt_storage.read_meta(obj.data) is None
        assert not any(a.name.startswith("shl_vis_") for a in obj.data.attributes)


def test_bad_input_clear_messages_nothing_written(blank):
    loose = make_mesh_object("Loose", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [])
    flat = make_mesh_object("Flat", [(0, 0, 0), (1, 0, 0), (2, 0, 0)], [(0, 1, 2)])
    nan = grid("NaN", 3, 2.0)
    nan.data.vertices[0].co.x = float("nan")
    cases = ((loose, "no faces"), (flat, "zero-area"), (nan, "NaN"))
    for obj, words in cases:
        select_only([obj])
        with pytest.raises(InvalidGeometryError, match=words):
            make_bake_job(bpy.context, "SCENE", 4, 64)
        with pytest.raises(RuntimeError, match=words):  # the operator reports it as an error
            bpy.ops.shlight.bake_visibility()
    empty = bpy.data.objects.new("Empty", None)
    bpy.context.scene.collection.objects.link(empty)
    select_only([empty])
    with pytest.raises(InvalidGeometryError, match="not a mesh"):
        make_bake_job(bpy.context, "SCENE", 4, 64)
    # nothing selected and no Static object: nothing to bake, nothing casts
    for obj in (loose, flat, nan):
        obj.shlight.role = "IGNORE"
    deselect_all()
    with pytest.raises(InvalidGeometryError, match="Nothing to bake"):
        make_bake_job(bpy.context, "SCENE", 4, 64)
    _assert_untouched(loose, flat, nan)
    # a good object beside bad ones is baked; the bad ones get a note each and stay as they were
    good = grid("Good", 3, 2.0)
    select_only([good, loose, nan, empty])
    job = make_bake_job(bpy.context, "SCENE", 2, 32)
    messages = " | ".join(m for _, m in job.notes)
    assert "Loose skipped: Loose has no faces" in messages
    assert "NaN skipped" in messages and "Empty skipped: not a mesh" in messages
    assert bpy.ops.shlight.bake_visibility(order=2, rays=32, refine=False) == {"FINISHED"}
    assert prt_storage.bake_status(good)[0]
    _assert_untouched(loose, flat, nan)


def test_cancel_midway_leaves_meshes_exactly_as_they_were(blank):
    floor = grid("Floor", 60, 10.0)
    fresh = grid("Fresh", 40, 5.0, z=1.0)
    select_only([floor])
    bpy.ops.shlight.bake_visibility(order=2, rays=64, seed=1, refine=False)
    before = prt_storage.read_visibility(floor.data).copy()
    meta_before = prt_storage.read_meta(floor.data)
    select_only([floor, fresh])
    job = make_bake_job(bpy.context, "SCENE", 4, 256, seed=2)
    seen = []
    with pytest.raises(CancelledError):
        run_job(job, on_progress=lambda frac, j: seen.append(frac) or frac > 0.3)
    assert 0.3 < seen[-1] < 1.0  # it was really midway
    np.testing.assert_array_equal(prt_storage.read_visibility(floor.data), before)
    assert prt_storage.read_meta(floor.data) == meta_before
    assert "shl_vis_2" not in floor.data.attributes
    _assert_untouched(fresh)


def test_save_and_reload_keep_attributes_and_metadata(blank, tmp_path):
    plane = grid("Saved", 4, 2.0)
    uv_sphere("Ball", 0.5, (0, 0, 1.0))
    deselect_all()
    bpy.ops.shlight.bake_visibility(order=5, rays=64, refine=False)
    coeffs = prt_storage.read_visibility(plane.data)
    meta = prt_storage.read_meta(plane.data)
    path = str(tmp_path / "prt.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_homefile(use_empty=True)
    assert "Saved" not in bpy.data.objects
    bpy.ops.wm.open_mainfile(filepath=path)
    obj = bpy.data.objects["Saved"]
    assert prt_storage.read_meta(obj.data) == meta
    assert meta["order"] == 5 and len(prt_storage.attribute_names(5)) == 7
    np.testing.assert_array_equal(prt_storage.read_visibility(obj.data), coeffs)
    assert prt_storage.bake_status(obj, 4)[0]


@pytest.mark.parametrize("shade", ["FLAT", "SMOOTH"])
def test_convex_meshes_have_no_self_shadow_acne(blank, shade):
    """Every vertex of a lone convex mesh sees its whole upper hemisphere: the vertex normals (flat or smooth
    shading alike) keep the mesh below each tangent plane, and the offset origin avoids self hits."""
    bpy.ops.mesh.primitive_cube_add(size=2.0, location=(3, 0, 0), rotation=(0.3, 0.2, 0.1))
    cube = bpy.context.active_object
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3, radius=1.0, location=(-3, 0, 0))
    ico = bpy.context.active_object
    for obj in (cube, ico):
        for poly in obj.data.polygons:
            poly.use_smooth = shade == "SMOOTH"
    select_only([cube, ico])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=256, mode="SELF", refine=False) == {"FINISHED"}
    for obj in (cube, ico):
        coeffs = prt_storage.read_visibility(obj.data)
        np.testing.assert_allclose(coeffs[:, 0], SQRT_PI, rtol=1e-5)


def test_storage_rejects_bad_data_before_writing_and_detects_missing_attributes(blank):
    from shlight_addon.errors import BakeDataError
    plane = grid("S", 3, 2.0)
    mesh = plane.data
    with pytest.raises(BakeDataError, match="9 vertices"):
        prt_storage.write_visibility(mesh, np.zeros((8, 16)), {"order": 4})
    with pytest.raises(BakeDataError, match="square"):
        prt_storage.write_visibility(mesh, np.zeros((9, 10)), {"order": 4})
    bad = np.zeros((9, 16))
    bad[3, 5] = np.nan
    with pytest.raises(BakeDataError, match="NaN"):
        prt_storage.write_visibility(mesh, bad, {"order": 4})
    _assert_untouched(plane)
    coeffs = np.arange(9 * 16, dtype=np.float32).reshape(9, 16)
    prt_storage.write_visibility(mesh, coeffs, {"order": 4, "vertices": 9, "mode": "SELF", "rays": 16})
    np.testing.assert_array_equal(prt_storage.read_visibility(mesh), coeffs)
    mesh.attributes.remove(mesh.attributes["shl_vis_3"])
    assert prt_storage.read_visibility(mesh) is None
    ok, message = prt_storage.bake_status(plane)
    assert not ok and "shl_vis_3" in message


@pytest.mark.parametrize("shape", ["triangles", "quads", "ngons", "mixed"])
def test_mesh_reader_matches_per_item_rna_paths(blank, shape):
    """The fast attribute reads of ``scene_arrays`` (``position``, ``.corner_vert``, the all-triangles
    path) against Blender's per-item RNA paths (``vertices.co``, ``loop_triangles.vertices``)."""
    from shlight_addon.blender.scene_arrays import mesh_arrays_from_mesh
    if shape == "triangles":
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=3)
    elif shape == "quads":
        bpy.ops.mesh.primitive_cube_add()
    elif shape == "ngons":
        bpy.ops.mesh.primitive_cylinder_add(vertices=9)  # quads around, 9-gons at the caps
    else:
        bpy.ops.mesh.primitive_uv_sphere_add(segments=12, ring_count=6)  # quads + triangle fans at the poles
    obj = bpy.context.active_object
    mesh = obj.data
    m = np.array([[0.0, -2, 0, 1], [1, 0, 0, 2], [0, 0, 3, -1], [0, 0, 0, 1]])
    arrays = mesh_arrays_from_mesh(mesh, m, obj.name)
    nv = len(mesh.vertices)
    co = np.array([v.co[:] for v in mesh.vertices])
    np.testing.assert_allclose(arrays.vertices, co @ m[:3, :3].T + m[:3, 3], atol=1e-6)
    mesh.calc_loop_triangles()
    ref = np.array([t.vertices[:] for t in mesh.loop_triangles])
    np.testing.assert_array_equal(arrays.triangles, ref)
    assert arrays.triangles.dtype == np.int64 and arrays.vertices.shape == (nv, 3)
    n = np.array([v.normal[:] for v in mesh.vertices]) @ np.linalg.inv(m[:3, :3])
    np.testing.assert_allclose(arrays.normals, n / np.linalg.norm(n, axis=1, keepdims=True), atol=1e-6)
