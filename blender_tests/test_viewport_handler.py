"""Viewport handler lifecycle, the Visibility display and the panel's status lines over a played walk
(CesiumMan on a floor); the scenes the viewport tests share."""
import types

import bpy
import numpy as np

import shlight_addon
from helpers import make_mesh_object, require_gpu, shared_asset
from shlight_addon.blender import compat, gpu_frame, receiver_cache, viewport


def grid_floor(n, half, z=0.0):
    """``(vertices, triangles)`` of an ``n`` x ``n`` grid of squares, half-size ``half`` (m), at height ``z``."""
    x, y = np.meshgrid(np.linspace(-half, half, n + 1), np.linspace(-half, half, n + 1))
    v = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None]).ravel()
    t = np.concatenate([np.stack([i, i + 1, i + n + 2], 1), np.stack([i, i + n + 2, i + n + 1], 1)])
    return v, t


def top_camera(half=3.0):
    """Orthographic top view of a floor of half-size ``half`` (m): world (x, y) -> pixel column/row linearly."""
    view = np.eye(4)
    view[2, 3] = -10.0                     # camera at z = 10 looking down -Z
    proj = np.diag([1 / half, 1 / half, -2.0 / 19.9, 1.0])
    proj[2, 3] = -(20.0 + 0.1) / 19.9
    return view, proj


def draw_view(scene, view, proj, size=96, options=None):
    """What the draw handler draws (``viewport.draw_view``) into a ``size`` x ``size`` float offscreen:
    ``(rgba (size, size, 4), gpu_frame.FrameReport)``."""
    import gpu
    off = gpu.types.GPUOffScreen(size, size, format="RGBA32F")
    try:
        with off.bind():
            fb = gpu.state.active_framebuffer_get()
            fb.clear(color=(0, 0, 0, 0), depth=1.0)
            report = viewport.draw_view(scene, bpy.context.evaluated_depsgraph_get(), view, proj, options)
            buf = gpu.types.Buffer("FLOAT", size * size * 4)
            fb.read_color(0, 0, size, size, 4, 0, "FLOAT", data=buf)
            rgba = np.array(buf, dtype=np.float32)
    finally:
        off.free()
    return rgba.reshape(size, size, 4), report


def _count(list_name, fn):
    return sum(getattr(h, "__name__", "") == fn.__name__ for h in getattr(bpy.app.handlers, list_name))


def test_register_unregister_register_leaves_one_of_each(blank):
    shlight_addon.register()
    shlight_addon.unregister()
    assert viewport.handler_counts() == {"frame_change_post": 0, "depsgraph_update_post": 0, "load_post": 0,
                                         "draw": 0}
    shlight_addon.register()
    shlight_addon.register()   # a second register without unregister must not double up
    assert viewport.handler_counts() == {"frame_change_post": 1, "depsgraph_update_post": 1, "load_post": 1,
                                         "draw": 1}
    assert _count("frame_change_post", viewport.shl_viewport_frame_change) == 1


def test_handlers_survive_file_load_and_caches_are_dropped(blank):
    """A frame drawn as the handler draws it leaves the floor's buffers cached and its report for the panel; a
    file load keeps one of each handler and drops both."""
    require_gpu()
    v, t = grid_floor(4, 1.0)
    floor = make_mesh_object("Floor", v, t)
    floor.shlight.role = "STATIC"
    draw_view(bpy.context.scene, *top_camera(1.0))
    assert [k[0] for k in receiver_cache.entries()] == ["Floor"]
    assert viewport.last_frame() is not None
    bpy.ops.wm.read_homefile(use_empty=True)   # runs load_post
    assert viewport.handler_counts()["load_post"] == 1
    assert viewport.handler_counts()["frame_change_post"] == 1
    assert not receiver_cache.entries()
    assert viewport.last_frame() is None


def _walker_scene():
    """CesiumMan walking in place, carried along +X by a parent empty (frames 1..25), 16 bone spheres,
    on a 6 m floor grid; light from above."""
    scene = bpy.context.scene
    bpy.ops.import_scene.gltf(filepath=shared_asset("characters", "CesiumMan_single_action.glb"))
    arm = next(o for o in scene.objects if o.type == "ARMATURE")
    body = next(o for o in scene.objects if o.type == "MESH" and o.parent is arm or
                (o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers)))
    for o in scene.objects:
        if o.type == "MESH" and o is not body:
            o.hide_set(True)
            o.hide_viewport = True
    root = arm
    while root.parent is not None:
        root = root.parent
    carrier = bpy.data.objects.new("Carrier", None)
    scene.collection.objects.link(carrier)
    root.parent = carrier
    carrier.location = (-1.5, 0.0, 0.0)
    carrier.keyframe_insert("location", frame=1)
    carrier.location = (1.5, 0.0, 0.0)
    carrier.keyframe_insert("location", frame=25)
    body.shlight.role = "DYNAMIC"
    scene.shlight.skin_on_gpu = False     # these scenes test the read path of deforming receivers
    bones = sorted(arm.data.bones, key=lambda b: -b.length)[:16]
    for i, bone in enumerate(bones):
        e = bpy.data.objects.new("Sphere.%02d" % i, None)
        scene.collection.objects.link(e)
        e.empty_display_type = "SPHERE"
        e.empty_display_size = max(0.06, min(0.16, 0.45 * bone.length * arm.matrix_world.to_scale()[0]))
        e.shlight.kind = "BLOCKER"
        e.shlight.proxy_source = body.name
        e.parent = arm
        e.parent_type = "BONE"
        e.parent_bone = bone.name
        e.location = (0.0, -0.5 * bone.length, 0.0)   # bone-parented: relative to the tail, along -Y
    v, t = grid_floor(40, 3.0)
    floor = make_mesh_object("Floor", v, t)
    floor.shlight.role = "STATIC"
    sun = bpy.data.lights.new("Sun", "SUN")
    sun.energy = 3.0
    sun.angle = np.radians(30.0)
    sun_obj = bpy.data.objects.new("Sun", sun)
    scene.collection.objects.link(sun_obj)   # default orientation shines straight down
    scene.world = compat.new_world("World")  # Blender's default background on every version: 0.05 grey
    scene.shlight.order = 4
    return floor, body, carrier


def add_walker(scene, x, y, tag, stride=1.0, frames=(1, 25)):
    """One more CesiumMan (skinned, 16 bone spheres) walking in place, carried from ``x - stride/2`` to
    ``x + stride/2`` along +X at ``y`` over ``frames``; returns its body mesh object."""
    before = set(scene.objects)
    bpy.ops.import_scene.gltf(filepath=shared_asset("characters", "CesiumMan_single_action.glb"))
    new = [o for o in scene.objects if o not in before]
    arm = next(o for o in new if o.type == "ARMATURE")
    body = next(o for o in new if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers))
    for o in new:
        if o.type == "MESH" and o is not body:
            o.hide_viewport = True
    root = arm
    while root.parent is not None:
        root = root.parent
    carrier = bpy.data.objects.new("Carrier" + tag, None)
    scene.collection.objects.link(carrier)
    root.parent = carrier
    carrier.location = (x - 0.5 * stride, y, 0.0)
    carrier.keyframe_insert("location", frame=frames[0])
    carrier.location = (x + 0.5 * stride, y, 0.0)
    carrier.keyframe_insert("location", frame=frames[1])
    body.shlight.role = "DYNAMIC"
    scene.shlight.skin_on_gpu = False     # these scenes test the read path of deforming receivers
    for i, bone in enumerate(sorted(arm.data.bones, key=lambda b: -b.length)[:16]):
        e = bpy.data.objects.new("Sphere%s.%02d" % (tag, i), None)
        scene.collection.objects.link(e)
        e.empty_display_type = "SPHERE"
        e.empty_display_size = max(0.06, min(0.16, 0.45 * bone.length * arm.matrix_world.to_scale()[0]))
        e.shlight.kind = "BLOCKER"
        e.shlight.proxy_source = body.name
        e.parent, e.parent_type, e.parent_bone = arm, "BONE", bone.name
        e.location = (0.0, -0.5 * bone.length, 0.0)
    return body


def crowd_scene(positions, floor_cells, floor_half):
    """Walkers at ``positions`` (W, 2) on one grid floor (``floor_cells`` squares, half-size m), a sun
    of 3 W/m^2 and 30 degrees straight down, a 0.05 grey world (Blender's default), order 4. Returns the floor object."""
    scene = bpy.context.scene
    for k, (x, y) in enumerate(positions):
        add_walker(scene, x, y, "_%02d" % k)
    v, t = grid_floor(floor_cells, floor_half)
    floor = make_mesh_object("Floor", v, t)
    floor.shlight.role = "STATIC"
    sun = bpy.data.lights.new("Sun", "SUN")
    sun.energy, sun.angle = 3.0, np.radians(30.0)
    scene.collection.objects.link(bpy.data.objects.new("Sun", sun))
    scene.world = compat.new_world("World")  # Blender's default background on every version: 0.05 grey
    scene.shlight.order = 4
    return floor


def test_visibility_display_mode_keeps_the_culled_shadow(blank):
    """The Visibility display (ambient occlusion of the blockers and bakes) under the viewport's tile cull:
    the walker's shadow is there, and the culled frame (far spheres folded into each tile's log, which this
    display exponentiates too) matches every sphere at every pixel within 1% of the unoccluded value (1: the
    floor has no bake)."""
    require_gpu()
    _walker_scene()
    scene = bpy.context.scene
    scene.frame_set(9)
    scene.shlight.display_mode = "VISIBILITY"
    view, proj = top_camera()
    culled, rep = draw_view(scene, view, proj)
    full, rep_full = draw_view(scene, view, proj, options=gpu_frame.FrameOptions("NONE"))
    assert rep.culling == "TILES" and rep_full.culling == "NONE"
    covered = full[..., 3] > 0.5
    assert covered.mean() > 0.5
    ao = full[..., 1][covered]
    assert ao.max() <= 1.0 + 1e-4 and ao.min() < 0.8           # an occlusion value with a shadow in it
    assert np.abs(culled[..., 1] - full[..., 1])[covered].max() < 0.01
    scene.shlight.display_mode = "SHADED"
    shaded, _ = draw_view(scene, view, proj)
    assert np.abs(shaded[..., 1] - culled[..., 1])[covered].max() > 0.01   # the display mode is honoured


def test_panel_status_says_what_is_active_and_why_something_is_off(blank):
    """The Viewport sub-panel's lines (``viewport.status_lines``): off when the toggle is off; the receiver and
    sphere counts (counted here from the objects' roles and kinds), order, method and light model; the wrong
    shading mode; a Static receiver without a PRT bake; after a frame drawn as the handler draws it, its
    spheres, the GPU cull, its draws (one per receiver) and its CPU time."""
    require_gpu()
    floor, body, carrier = _walker_scene()
    scene = bpy.context.scene
    ctx = types.SimpleNamespace(scene=scene, view_layer=bpy.context.view_layer, space_data=None)
    scene.shlight.viewport_enabled = False
    assert viewport.status_lines(ctx) == [("INFO", "SH shadows are off in the viewport")]
    scene.shlight.viewport_enabled = True
    scene.shlight.light_model = "CAPS"
    receivers = [o for o in scene.objects if o.type == "MESH" and o.shlight.role != "IGNORE"
                 and o.visible_get() and o.shlight.kind == "NONE"]
    blockers = [o for o in scene.objects if o.shlight.kind == "BLOCKER"]
    text = [t for _icon, t in viewport.status_lines(ctx)]
    assert "%d receivers, %d spheres" % (len(receivers), len(blockers)) in text
    method = {"HDE": "Accurate", "OL": "Fast"}[scene.shlight.exp_method]
    assert "SH Order 4, Sharp Sun and Sky, %s Sphere Shadows" % method in text
    assert "Floor: no visibility bake" in text
    assert not any("Switch to Solid" in t or t.startswith("Last frame") for t in text)
    ctx.space_data = types.SimpleNamespace(shading=types.SimpleNamespace(type="WIREFRAME"))
    assert "Switch to Solid or Material Preview shading" in [t for _i, t in viewport.status_lines(ctx)]
    ctx.space_data = None
    scene.frame_set(9)
    _rgba, rep = draw_view(scene, *top_camera())
    text = [t for _icon, t in viewport.status_lines(ctx)]
    line = next(t for t in text if t.startswith("Last frame:"))
    assert line == ("Last frame: %d spheres, culled on the GPU per 16 px tile, %d draws, CPU %.1f ms"
                    % (len(blockers), len(receivers), rep.frame_ms)), line
