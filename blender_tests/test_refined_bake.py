"""Refined PRT copies (issue 19: bake/refined_bake.py, blender/prt_refined.py): what the copy holds, what reads
it, when it is stale, undo and cancel. References: Monte Carlo visibility integrals traced here with Embree,
closed forms (an open hemisphere's DC is sqrt(pi); a plane primitive's UVs are its planar coordinates)."""
from math import pi, sqrt

import bpy
import numpy as np
import pytest

from helpers import select_only
from scene_fixtures_twosided import box_mesh, grid_mesh
from shlight_addon.bake.ray_engine import RayScene, embree_status
from shlight_addon.bake.refine import RefineOptions
from shlight_addon.blender import prt_refined, prt_storage
from shlight_addon.blender.jobs import run_job
from shlight_addon.blender.ops_bake import make_bake_job
from shlight_addon.errors import CancelledError

SQRT_PI = sqrt(pi)
pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex not available")


def _floor_and_box(size=6.0):
    bpy.ops.mesh.primitive_plane_add(size=size)
    floor = bpy.context.active_object
    floor.name = "Floor"
    mat = bpy.data.materials.new("FloorMat")
    floor.data.materials.append(mat)
    box = box_mesh("Box", (0.2, 0.3, 0.15), (0.9, 1.0, 0.85))      # edges 0.7 m: baked per vertex
    for o in (floor, box):
        o.shlight.role = "STATIC"
    return floor, box


def _world_tris(*objs):
    verts, tris, off = [], [], 0
    for o in objs:
        me = o.data
        me.calc_loop_triangles()
        co = np.array([o.matrix_world @ v.co for v in me.vertices])
        verts.append(co)
        tris.append(np.array([t.vertices[:] for t in me.loop_triangles]) + off)
        off += len(co)
    return np.concatenate(verts), np.concatenate(tris)


def _mc_dc(scene, points, normal, n=8192, seed=5):
    """Monte Carlo DC of the visibility over the hemisphere around ``normal``: int V Y00 dw (Y00 = 1/(2 sqrt pi))."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[d @ normal < 0] *= -1.0
    out = []
    for p in points:
        prim, _, _ = scene.intersect(np.tile(p + 1e-4 * normal, (n, 1)), d)
        out.append((prim < 0).mean() * 2 * pi / (2 * SQRT_PI))
    return np.array(out)


def test_refined_copy_holds_the_bake_and_leaves_the_mesh_alone(blank):
    floor, box = _floor_and_box()
    before = np.array([v.co[:] for v in floor.data.vertices])
    select_only([floor, box])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=1024, refine=True) == {"FINISHED"}
    copy = floor.data.shl_refined
    assert copy is not None and copy.name == floor.data.name + prt_refined.SUFFIX
    # the user's mesh: same vertices, no bake attributes of its own; nothing in the scene uses the copy
    np.testing.assert_array_equal(np.array([v.co[:] for v in floor.data.vertices]), before)
    assert not [a.name for a in floor.data.attributes if a.name.startswith("shl_vis")]
    assert prt_storage.read_meta(floor.data) is None
    assert not [o for o in bpy.data.objects if o.data == copy]
    # the box has short edges: per vertex on its own mesh, no copy
    assert box.data.shl_refined is None and prt_storage.read_two_sided(box.data) is not None
    ok, msg = prt_storage.bake_status(floor, 4)
    assert ok and "Refined" in msg, msg
    meta = prt_storage.read_meta(copy)
    assert meta["kind"] == "REFINED" and meta["source_vertices"] == 4 and meta["vertices"] == len(copy.vertices)
    co = np.array([v.co[:] for v in copy.vertices])
    assert len(co) > 200
    # the forced splits: no edge of the copy is longer than Max Edge
    ev = np.array([e.vertices[:] for e in copy.edges])
    assert np.linalg.norm(co[ev[:, 0]] - co[ev[:, 1]], axis=1).max() <= RefineOptions().max_edge + 1e-6
    # per corner: the plane's UV map interpolated (closed form u = x / 6 + 0.5), flat normals, its material
    uv = np.empty(len(copy.loops) * 2, np.float32)
    copy.uv_layers["UVMap"].uv.foreach_get("vector", uv)
    corner_co = co[[lp.vertex_index for lp in copy.loops]]
    np.testing.assert_allclose(uv.reshape(-1, 2), corner_co[:, :2] / 6.0 + 0.5, atol=1e-5)
    cn = np.empty(len(copy.loops) * 3, np.float32)
    copy.corner_normals.foreach_get("vector", cn)
    np.testing.assert_allclose(cn.reshape(-1, 3), np.tile([0, 0, 1.0], (len(copy.loops), 1)), atol=1e-5)
    assert list(copy.materials) == list(floor.data.materials)
    # visibility at the copy's vertices against Monte Carlo integrals traced here
    front, back, axes = prt_storage.read_two_sided(copy)
    np.testing.assert_allclose(np.abs(axes[:, 2]), 1.0, atol=1e-5)
    verts, tris = _world_tris(floor, box)
    scene = RayScene(verts, tris)
    up = axes[:, 2] > 0
    top = np.where(up[:, None], front, back)
    under = np.flatnonzero(np.linalg.norm(co[:, :2] - [0.55, 0.65], axis=1) < 0.3)
    far = np.flatnonzero(np.linalg.norm(co[:, :2] - [0.55, 0.65], axis=1) > 2.2)
    assert len(under) >= 3 and len(far) >= 3
    pick = np.concatenate([under[:4], far[:4]])
    ref = _mc_dc(scene, co[pick], np.array([0, 0, 1.0]))
    np.testing.assert_allclose(top[pick, 0], ref, atol=0.08)
    assert top[under, 0].max() < 0.6 * SQRT_PI        # a shadow inside the face (its 4 corners are open)
    bottom = np.where(up[:, None], back, front)
    np.testing.assert_allclose(bottom[:, 0], SQRT_PI, rtol=1e-4)    # nothing below the floor


def test_dense_mesh_keeps_its_per_vertex_bake(blank):
    grid = grid_mesh("Dense", 11, 4.0)                  # 0.4 m edges, diagonals 0.57 m: nothing over Max Edge
    box_mesh("Box", (-0.3, -0.3, 0.3), (0.3, 0.3, 0.9)).shlight.role = "STATIC"
    grid.shlight.role = "STATIC"
    select_only([grid])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=64, refine=True) == {"FINISHED"}
    assert grid.data.shl_refined is None
    assert prt_storage.read_two_sided(grid.data)[0].shape == (121, 16)
    assert prt_refined.describe(grid).startswith("Per vertex: 121 vertices")


def test_sharp_block_edges_keep_flat_normals(blank):
    bpy.ops.mesh.primitive_cube_add(size=3.0, location=(0, 0, 1.5))
    cube = bpy.context.active_object
    cube.shlight.role = "STATIC"
    select_only([cube])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=64, refine=True) == {"FINISHED"}
    copy = cube.data.shl_refined
    assert copy is not None
    cn = np.empty(len(copy.loops) * 3, np.float32)
    copy.corner_normals.foreach_get("vector", cn)
    cn = cn.reshape(-1, 3)
    # every corner normal is one of the six face normals (no smoothing across the block's edges), and the
    # face's own: the normal of its corners' plane
    assert np.allclose(np.sort(np.abs(cn), axis=1), [0, 0, 1], atol=1e-5)
    co = np.array([v.co[:] for v in copy.vertices])
    t = np.array([p.vertices[:] for p in copy.polygons])
    fn = np.cross(co[t[:, 1]] - co[t[:, 0]], co[t[:, 2]] - co[t[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    np.testing.assert_allclose(cn.reshape(-1, 3, 3), np.repeat(fn[:, None], 3, axis=1), atol=1e-5)
    # both sides at the corners where three faces meet are split apart (24 corner-split vertices at least)
    assert len(copy.vertices) > 24


def test_an_edit_makes_the_copy_stale_and_the_draw_reads_the_mesh(blank):
    floor, box = _floor_and_box()
    select_only([floor, box])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=64, refine=True) == {"FINISHED"}
    copy = floor.data.shl_refined
    from shlight_addon.blender import draw, receiver_cache
    dg = bpy.context.evaluated_depsgraph_get()
    report = draw.DrawReport()
    dm = receiver_cache.read_mesh(floor.evaluated_get(dg), floor, report, with_uv=False)
    assert len(dm.co) == len(copy.vertices)
    prt, meta, _axes = receiver_cache.read_prt(floor, 4, report, len(copy.vertices), prt_refined.drawn_copy(floor))
    assert prt is not None and prt.shape == (len(copy.vertices), 32)
    floor.data.vertices[0].co.z += 0.2                 # an edit of the source
    floor.data.update()
    bpy.context.view_layer.update()
    ok, msg = prt_storage.bake_status(floor, 4)
    assert not ok and "stale" in msg
    assert prt_refined.drawn_copy(floor) is None
    dg = bpy.context.evaluated_depsgraph_get()
    dm = receiver_cache.read_mesh(floor.evaluated_get(dg), floor, report, with_uv=False)
    assert len(dm.co) == 4                             # the user's edited mesh is drawn, not the stale copy
    report = draw.DrawReport()
    assert receiver_cache.read_prt(floor, 4, report, 4, None)[0] is None
    assert any("stale" in w for w in report.warnings)


def test_self_bake_copy_is_in_object_space_and_moves_with_the_object(blank):
    """A Static-moving plate with a wall (3 m faces), baked Self: the copy is in object space; after a rotation
    and a move the bake is still fresh and the draw reads the copy at the new place."""
    from helpers import make_mesh_object
    v = [(-1.5, -1.5, 0), (1.5, -1.5, 0), (1.5, 1.5, 0), (-1.5, 1.5, 0), (1.5, -1.5, 1.5), (1.5, 1.5, 1.5)]
    obj = make_mesh_object("Plate", np.array(v, float), [(0, 1, 2, 3), (1, 4, 5, 2)])
    obj.shlight.role = "STATIC_MOVING"
    select_only([obj])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=256, mode="SELF", refine=True) == {"FINISHED"}
    copy = obj.data.shl_refined
    assert copy is not None and prt_storage.read_meta(copy)["mode"] == "SELF"
    co = np.array([p.co[:] for p in copy.vertices])
    front, back, axes = prt_storage.read_two_sided(copy)
    on_floor = np.abs(co[:, 2]) < 1e-6
    top = np.where(axes[:, 2:3] > 0, front, back)
    near_wall = on_floor & (co[:, 0] > 1.2) & (np.abs(co[:, 1]) < 1.0)
    far = on_floor & (co[:, 0] < -1.2) & (np.abs(co[:, 1]) < 1.0)
    assert near_wall.any() and far.any()
    # the wall (1.5 m high, beside the plate's edge) hides close to a quarter of the sky next to it, little far away
    assert top[near_wall, 0].mean() < top[far, 0].mean() - 0.15
    obj.rotation_euler = (0.0, 0.0, 1.1)
    obj.location = (3.0, -2.0, 0.5)
    bpy.context.view_layer.update()
    assert prt_storage.bake_status(obj, 4)[0]
    from shlight_addon.blender import draw, receiver_cache
    dg = bpy.context.evaluated_depsgraph_get()
    dm = receiver_cache.read_mesh(obj.evaluated_get(dg), obj, draw.DrawReport(), with_uv=False)
    np.testing.assert_allclose(dm.co, co, atol=1e-5)        # the copy, in object space (the model matrix moves it)


def test_undo_and_cancel_leave_everything_as_it_was(blank):
    floor, box = _floor_and_box()
    meshes_before = sorted(m.name for m in bpy.data.meshes)
    select_only([floor, box])
    job = make_bake_job(bpy.context, "SCENE", 4, 256, refine=RefineOptions())
    seen = []
    with pytest.raises(CancelledError):
        run_job(job, on_progress=lambda frac, j: seen.append(frac) or frac > 0.3)
    assert 0.3 < seen[-1] < 1.0
    assert sorted(m.name for m in bpy.data.meshes) == meshes_before
    assert floor.data.shl_refined is None and prt_storage.read_meta(box.data) is None
    bpy.ops.ed.undo_push(message="before the bake")
    assert bpy.ops.shlight.bake_visibility(order=4, rays=64, refine=True) == {"FINISHED"}
    assert bpy.data.objects["Floor"].data.shl_refined is not None
    bpy.ops.ed.undo_push(message="bake")
    bpy.ops.ed.undo()
    floor = bpy.data.objects["Floor"]
    assert floor.data.shl_refined is None
    assert sorted(m.name for m in bpy.data.meshes) == meshes_before
    assert prt_storage.read_meta(bpy.data.objects["Box"].data) is None


def test_save_and_reload_keep_the_copy(blank, tmp_path):
    floor, box = _floor_and_box()
    select_only([floor, box])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=64, refine=True) == {"FINISHED"}
    n = len(floor.data.shl_refined.vertices)
    path = str(tmp_path / "refined.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    floor = bpy.data.objects["Floor"]
    assert floor.data.shl_refined is not None and len(floor.data.shl_refined.vertices) == n
    assert prt_storage.bake_status(floor, 4)[0]


def test_panel_estimate_counts_the_forced_splits(blank):
    """A 6 m quad, Max Edge 1 m, each level halving: its sides need 8 pieces, its 8.5 m diagonal 16; each
    triangle split uniformly by its longest edge's count k = 16 (k^2 triangles): 4 corners + 4 x 7 + 15 edge
    vertices + 2 x (k - 1)(k - 2) / 2 interior ones = 257 vertices, 512 triangles."""
    floor, _box = _floor_and_box()
    line = prt_refined.estimate_line(floor, bpy.context.evaluated_depsgraph_get(), RefineOptions())
    assert line.startswith("Bake: refined, at least 257 vertices"), line


def test_render_engine_draws_the_copy(blank, tmp_path):
    """F12 with the SH Light engine: the box's sun shadow and sky occlusion on a one-quad floor appear with the
    refined bake (the floor's four corners are all in the open: a per-vertex bake of the quad shows none), and
    the engine's still equals the offscreen draw of the same scene."""
    from helpers import require_gpu
    from shlight_addon.blender import draw, offscreen, receiver_cache, render_engine
    require_gpu()
    scene = blank
    floor, box = _floor_and_box()
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (0.6, 0.0, 0.0)
    scene.collection.objects.link(sun)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (0.0, 0.0, 9.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    r = scene.render
    r.engine = render_engine.ENGINE_ID
    r.resolution_x, r.resolution_y, r.resolution_percentage = 96, 96, 100
    r.film_transparent = True
    scene.view_settings.view_transform = "Standard"
    s = r.image_settings
    s.file_format, s.color_depth, s.color_mode = "OPEN_EXR", "32", "RGBA"

    def still(name):
        r.filepath = str(tmp_path / name)
        assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
        img = bpy.data.images.load(str(tmp_path / (name + ".exr")), check_existing=False)
        px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
        img.pixels.foreach_get(px)
        bpy.data.images.remove(img)
        return px.reshape(96, 96, 4)

    select_only([floor, box])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=256, refine=False) == {"FINISHED"}
    per_vertex = still("per_vertex")
    assert bpy.ops.shlight.bake_visibility(order=4, rays=256, refine=True) == {"FINISHED"}
    refined = still("refined")
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, 96, 96)
    ours, _depth, _rep = offscreen.render_offscreen(dg, view, proj, 96, 96,
                                               draw.DrawSettings(4, "HDE", "SHADED", scene.shlight.light_model))
    np.testing.assert_allclose(refined, ours, atol=1e-3)
    lum_pv, lum_ref = per_vertex[..., :3].mean(axis=2), refined[..., :3].mean(axis=2)
    darker = lum_pv - lum_ref
    peak = float(lum_pv.max())
    assert (darker > 0.2 * peak).sum() > 30, (darker > 0.2 * peak).sum()     # the shadow appears on the floor
    assert darker.min() > -0.05 * peak                                          # nowhere brighter


def test_panel_says_the_kind_the_cost_and_holds_the_settings(blank):
    from test_ui_panels import _context
    from ui_recorder import draw
    floor, box = _floor_and_box()
    ctx = _context(blank, floor, [floor])
    rec = draw(bpy.types.SHLIGHT_PT_prt_bake, ctx)
    texts = [k.get("text") for _a, k in rec.of("label")]
    assert "Bake: refined, at least 257 vertices" in " ".join(texts), texts
    props = [name for owner, name in rec.props() if owner == blank.shl_refine]
    assert props == ["enabled", "tolerance", "min_edge", "max_edge", "max_vertices", "all_meshes", "contacts",
                     "min_edge_fraction"]
    ops = [k["props"] for a, k in rec.of("operator") if a[0] == "shlight.bake_visibility"]
    # Bake Scene / Bake Self leave Refine unset: the operator reads the scene's Refine Large Faces (on by default)
    assert ops and all(not hasattr(p, "refine") for p in ops[:2])
    assert blank.shl_refine.enabled
    select_only([floor, box])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=64, refine=True) == {"FINISHED"}
    texts = [k.get("text") for _a, k in draw(bpy.types.SHLIGHT_PT_prt_bake, ctx).of("label")]
    n = len(floor.data.shl_refined.vertices)
    assert any(t.startswith("Refined copy: %d vertices (mesh 4)" % n) for t in texts), texts
    assert any(t.startswith("Refined visibility bake (scene)") for t in texts), texts
    ctx = _context(blank, box, [box])
    texts = [k.get("text") for _a, k in draw(bpy.types.SHLIGHT_PT_prt_bake, ctx).of("label")]
    assert any(t.startswith("Per vertex: 8 vertices") for t in texts), texts
    assert any(t.startswith("Bake: per vertex") for t in texts), texts


def test_a_failing_copy_writes_nothing(blank, monkeypatch):
    """The copies are made before anything of the user's is written: when making one fails, the bake reports
    it and no mesh gains a copy, attributes or metadata."""
    floor, box = _floor_and_box()
    meshes_before = sorted(m.name for m in bpy.data.meshes)
    calls = []
    real = prt_refined._fill_copy

    def failing(*args):
        calls.append(1)
        raise RuntimeError("simulated failure while writing the copy")
    monkeypatch.setattr(prt_refined, "_fill_copy", failing)
    select_only([floor, box])
    with pytest.raises(RuntimeError):
        bpy.ops.shlight.bake_visibility(order=4, rays=64, refine=True)
    assert calls and real is not failing
    assert sorted(m.name for m in bpy.data.meshes) == meshes_before
    assert floor.data.shl_refined is None and prt_storage.read_meta(box.data) is None
    assert prt_storage.read_meta(floor.data) is None
