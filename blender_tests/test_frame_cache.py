"""The viewport's GPU frame (``gpu_frame.draw_frame``) with skinned receivers, and what it keeps between frames
(``frame_cache``): every kept item shows an edit in the next frame.

References: the read path's frame (the walker's evaluated mesh read from Blender), the unculled frame (every
sphere at every pixel), closed forms (a picture lit by one sun or by the world alone is linear in its energy /
colour), and a frame drawn after every cache is dropped."""
import bpy
import gpu
import numpy as np
import pytest

from helpers import make_mesh_object, require_gpu
from shlight_addon.blender import compat, draw, gpu_frame
from test_viewport_handler import crowd_scene, grid_floor

SIZE = 96


def _frame(scene, view, proj, culling="TILES", size=SIZE):
    """One viewport frame (the GPU frame, its caches in use) into a float offscreen: ``(rgba, FrameReport)``."""
    off = gpu.types.GPUOffScreen(size, size, format="RGBA32F")
    try:
        with off.bind():
            fb = gpu.state.active_framebuffer_get()
            fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
            rep = gpu_frame.draw_frame(scene, bpy.context.evaluated_depsgraph_get(), view, proj,
                                       gpu_frame.FrameOptions(culling))
            lists = rep.tile_lists.read_lists() if rep.tile_lists is not None else None
            rgba = np.array(fb.read_color(0, 0, size, size, 4, 0, "FLOAT").to_list(), np.float32)
    finally:
        off.free()
    return rgba.reshape(size, size, 4), rep, lists


def _look_at(eye, target, fov=np.radians(50.0), near=0.1, far=60.0):
    from test_viewport_tiles import _look_at as look
    return look(eye, target, fov, near, far)


# ----------------------------------------------------------------------------------- skinned receivers

def test_skinned_walker_tile_culled_frame_equals_the_read_path_over_the_walk(blank):
    """The walker skinned on the GPU through the tile-culled GPU frame (pre-pass and shading through the
    skinning variant) against the same frame with the walker read from Blender's evaluated mesh, over the walk:
    within 1e-3 of the unoccluded value, and the tile lists (bounded by the pre-pass's positions) the same."""
    require_gpu()
    from test_gpu_skinning import FRAMES, _carry_to_centre, _walker
    floor, body = _walker("smooth")
    scene = bpy.context.scene
    _carry_to_centre(scene)
    view, proj = _look_at((0.0, -2.6, 1.4), (0.0, 0.0, 0.75))
    worst, differ = 0.0, 0
    for f in FRAMES:
        scene.frame_set(f)
        scene.shlight.skin_on_gpu = True
        skinned, rep, lists = _frame(scene, view, proj)
        scene.shlight.skin_on_gpu = False
        read, rep_r, lists_r = _frame(scene, view, proj)
        assert rep.culling == "TILES" and rep.objects == 2 and rep.spheres == 16
        top = float(read[..., :3].max())
        assert top > 0.05
        err = float(np.abs(skinned[..., :3] - read[..., :3]).max()) / top
        worst = max(worst, err)
        differ += int(np.count_nonzero(lists[0] != lists_r[0]))
        assert err <= 1e-3, (f, err)
        if f == FRAMES[0]:                    # the walker covers tiles (its spheres are listed near it)
            body.hide_viewport = True
            empty, _r, lists_e = _frame(scene, view, proj)
            body.hide_viewport = False
            assert np.count_nonzero(np.any(np.abs(empty[..., :3] - read[..., :3]) > 0.01, axis=2)) > 300
    tiles = lists[0].size * len(FRAMES)
    print("skinned vs read path through the tile cull: worst %.2e of the unoccluded value, %d of %d tile "
          "counts differ" % (worst, differ, tiles))
    assert differ <= 0.01 * tiles


def test_skinned_crowd_tile_culled_within_one_percent_of_unculled(blank):
    """3 x 3 GPU-skinned walkers (144 spheres): the GPU frame's tile cull against every sphere at every pixel,
    < 1% of the unoccluded value at every covered pixel."""
    require_gpu()
    g = np.array([-3.0, 0.0, 3.0])
    gx, gy = np.meshgrid(g, g)
    crowd_scene(np.stack([gx.ravel(), gy.ravel()], 1), 48, 4.5)
    scene = bpy.context.scene
    scene.shlight.skin_on_gpu = True
    scene.frame_set(9)
    view, proj = _look_at((6.0, -7.0, 6.5), (0.0, 0.0, 0.0))
    culled, rep, lists = _frame(scene, view, proj, "TILES", 192)
    full, _r, _l = _frame(scene, view, proj, "NONE", 192)
    for b in [o for o in scene.objects if o.shlight.kind == "BLOCKER"]:
        b.shlight.blocker_enabled = False
    open_sky, _r, _l = _frame(scene, view, proj, "NONE", 192)
    covered = open_sky[..., 3] > 0.5
    assert covered.mean() > 0.5
    rel = np.abs(culled[..., 1] - full[..., 1])[covered] / open_sky[..., 1][covered]
    shadowed = full[..., 1][covered] < 0.9 * open_sky[..., 1][covered]
    live = lists[0][lists[0] > 0]
    print("skinned crowd: max %.3f%% mean %.4f%%, spheres per tile %.1f of %d"
          % (100 * rel.max(), 100 * rel.mean(), live.mean(), rep.spheres))
    assert shadowed.mean() > 0.02
    assert rel.max() < 0.01
    assert np.median(live) < 0.5 * rep.spheres


# ----------------------------------------------------------------------------------- kept scene data

def _room(world=(0.0, 0.0, 0.0), sun_energy=2.0, light_model="CAPS"):
    """A 4 m floor (16 x 16 squares), a sun straight down, a world colour, three spheres above the floor."""
    scene = bpy.context.scene
    v, t = grid_floor(16, 2.0)
    floor = make_mesh_object("Floor", v, t)
    floor.shlight.role = "DYNAMIC"            # no bake needed: shaded with unit static visibility
    mat = bpy.data.materials.new("Clay")
    mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    floor.data.materials.append(mat)
    sun = bpy.data.lights.new("Sun", "SUN")
    sun.energy, sun.angle = sun_energy, np.radians(10.0)
    scene.collection.objects.link(bpy.data.objects.new("Sun", sun))
    scene.world = compat.new_world("World")
    _set_world(scene.world, world)
    spheres = [_sphere(scene, "S%d" % i, (x, 0.0, 0.6), 0.3) for i, x in enumerate((-1.0, 0.0, 1.0))]
    scene.shlight.order = 4
    scene.shlight.light_model = light_model
    scene.frame_set(1)
    return scene, floor, sun, mat, spheres


def _sphere(scene, name, loc, size):
    e = bpy.data.objects.new(name, None)
    scene.collection.objects.link(e)
    e.empty_display_type, e.empty_display_size = "SPHERE", size
    e.shlight.kind = "BLOCKER"
    e.location = loc
    return e


def _set_world(world, colour):
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = tuple(colour) + (1.0,)
    bg.inputs["Strength"].default_value = 1.0


def _top_view():
    view = np.eye(4)
    view[2, 3] = -6.0                          # orthographic, looking down from z = 6
    proj = np.diag([1 / 2.2, 1 / 2.2, -2.0 / 11.9, 1.0])
    proj[2, 3] = -(12.0 + 0.1) / 11.9
    return view, proj


def _fresh(scene, view, proj):
    """The same frame with every cache dropped first (read from scratch)."""
    draw.clear_caches()
    return _frame(scene, view, proj)[0]


@pytest.mark.parametrize("light_model", ["CAPS", "SH"])
def test_kept_lighting_follows_a_lights_energy_and_the_world_colour(blank, light_model):
    """A sun alone (black world): doubling its energy doubles every lit pixel in the next frame; the world alone
    (sun off): a new world colour scales each channel by the colour's ratio (both linear, closed form)."""
    require_gpu()
    scene, floor, sun, mat, spheres = _room(world=(0.0, 0.0, 0.0), sun_energy=2.0, light_model=light_model)
    view, proj = _top_view()
    a = _frame(scene, view, proj)[0]
    _frame(scene, view, proj)                    # a second frame: everything kept
    sun.energy = 4.0
    b = _frame(scene, view, proj)[0]
    lit = a[..., 3] > 0.5
    assert lit.mean() > 0.5 and float(a[..., 1][lit].max()) > 0.05
    ratio = b[..., :3][lit] / np.maximum(a[..., :3][lit], 1e-9)
    strong = a[..., :3][lit] > 0.02 * a[..., :3][lit].max()
    np.testing.assert_allclose(ratio[strong], 2.0, rtol=2e-3)
    sun.energy = 0.0
    _set_world(scene.world, (0.2, 0.1, 0.05))
    c = _frame(scene, view, proj)[0]
    _set_world(scene.world, (0.1, 0.3, 0.05))
    d = _frame(scene, view, proj)[0]
    strong = c[..., :3][lit] > 0.02 * c[..., :3][lit].max(axis=0)
    ratio = d[..., :3][lit] / np.maximum(c[..., :3][lit], 1e-9)
    for ch, r in enumerate((0.5, 3.0, 1.0)):
        np.testing.assert_allclose(ratio[:, ch][strong[:, ch]], r, rtol=2e-3)


def test_kept_spheres_follow_a_move_an_addition_and_a_removal(blank):
    """Moving, adding and deleting a sphere show in the next frame: it equals the frame drawn from scratch and
    differs from the one before."""
    require_gpu()
    scene, floor, sun, mat, spheres = _room(world=(0.05, 0.05, 0.05))
    view, proj = _top_view()
    before = _frame(scene, view, proj)[0]
    _frame(scene, view, proj)
    steps = [("move", lambda: setattr(spheres[1], "location", (0.0, 1.2, 0.6))),
             ("add", lambda: _sphere(scene, "S9", (0.0, -1.2, 0.5), 0.4)),
             ("remove", lambda: bpy.data.objects.remove(spheres[0])),
             ("opacity", lambda: setattr(spheres[2].shlight, "opacity", 0.3)),
             ("size", lambda: setattr(spheres[2], "empty_display_size", 0.5))]
    for name, change in steps:
        change()
        kept, rep, _l = _frame(scene, view, proj)
        fresh = _fresh(scene, view, proj)
        assert rep.spheres == len([o for o in scene.objects if o.shlight.kind == "BLOCKER"]), name
        assert np.count_nonzero(np.abs(kept - before)[..., :3] > 1e-3) > 20, name
        np.testing.assert_allclose(kept, fresh, atol=1e-6, err_msg=name)
        before = kept


def test_kept_albedo_follows_a_material_colour_and_a_mesh_edit_reaches_a_kept_batch(blank):
    """A material's base colour change shows in the next frame (each channel scales by the colour's ratio); a
    mesh edit of a receiver drawn from its kept batch (its vertices moved) shows too."""
    require_gpu()
    scene, floor, sun, mat, spheres = _room(world=(0.05, 0.05, 0.05))
    floor.shlight.role = "STATIC"             # a static receiver: its batch is kept
    view, proj = _top_view()
    a = _frame(scene, view, proj)[0]
    _frame(scene, view, proj)
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.4, 0.8, 0.2, 1.0)
    b = _frame(scene, view, proj)[0]
    lit = a[..., 3] > 0.5
    ratio = b[..., :3][lit] / np.maximum(a[..., :3][lit], 1e-9)
    strong = a[..., :3][lit] > 0.02 * a[..., :3][lit].max(axis=0)
    for ch, r in enumerate((0.5, 1.0, 0.25)):
        np.testing.assert_allclose(ratio[:, ch][strong[:, ch]], r, rtol=2e-3)
    co = np.empty(len(floor.data.vertices) * 3, np.float32)
    floor.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    co[:, 2] += 0.5 * np.maximum(co[:, 0], 0.0)    # half the floor tilted (its normals turn from the sun)
    floor.data.vertices.foreach_set("co", co.ravel())
    floor.data.update()
    c = _frame(scene, view, proj)[0]
    assert np.count_nonzero(np.abs(c - b)[..., :3] > 1e-3) > 50
    np.testing.assert_allclose(c, _fresh(scene, view, proj), atol=1e-6)


# ----------------------------------------------------------------------------------- GPU contexts

def test_engine_renders_and_the_viewport_frame_alternate_in_one_process(blank, tmp_path):
    """SH Light engine renders (each in the engine's own GPU context) between viewport-style GPU frames (the
    compute pass, skinned walker, kept data) in one process: every engine render equals the draw module's own
    offscreen render of that frame (the CPU-side reference path, 1e-3), the second GPU frame equals the first
    (nothing cached in one context breaks the other), and the culled frame stays within 1% of the unculled."""
    require_gpu()
    from shlight_addon.blender import render_engine
    from test_gpu_skinning import _carry_to_centre, _walker
    from test_render_engine import H, W, _exr_settings, _load, _reference
    floor, body = _walker("smooth")
    scene = bpy.context.scene
    _carry_to_centre(scene)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location, cam.rotation_euler = (0.0, -3.0, 1.2), (np.radians(85.0), 0.0, 0.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    r = scene.render
    r.engine = render_engine.ENGINE_ID
    r.resolution_x, r.resolution_y, r.resolution_percentage = 2 * W, 2 * H, 50
    r.film_transparent = True
    scene.view_settings.view_transform = "Standard"
    _exr_settings(scene)
    scene.frame_set(5)
    view, proj = _look_at((0.0, -2.6, 1.4), (0.0, 0.0, 0.75))
    frames, renders = [], []
    for k in range(2):
        r.filepath = str(tmp_path / ("still%d" % k))
        assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
        renders.append(_load(tmp_path / ("still%d.exr" % k)))
        culled, rep, _l = _frame(scene, view, proj, "TILES")
        full, _r, _l = _frame(scene, view, proj, "NONE")
        assert rep.objects == 2 and rep.spheres == 16
        top = float(full[..., :3].max())
        assert top > 0.05 and float(np.abs(culled - full)[..., :3].max()) < 0.01 * top
        frames.append(culled)
    ref = _reference(scene, 5)
    assert ref[..., 3].max() > 0.99 and np.ptp(ref[..., :3]) > 0.02
    for img in renders:
        np.testing.assert_allclose(img, ref, atol=1e-3)
    np.testing.assert_allclose(frames[1], frames[0], atol=1e-6)
