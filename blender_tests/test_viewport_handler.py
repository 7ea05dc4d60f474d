"""Viewport handler lifecycle and the per-frame plan over a played walk (CesiumMan on a floor)."""
import dataclasses

import bpy
import numpy as np

import shlight_addon
from helpers import make_mesh_object, shared_asset
from shlight_addon.blender import compat, viewport
from test_viewport_culling import grid_floor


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
    v, t = grid_floor(4, 1.0)
    floor = make_mesh_object("Floor", v, t)
    floor.shlight.role = "STATIC"
    viewport.prepare_frame(bpy.context.scene, bpy.context.evaluated_depsgraph_get())
    assert viewport._state["clusters"]
    bpy.ops.wm.read_homefile(use_empty=True)   # runs load_post
    assert viewport.handler_counts()["load_post"] == 1
    assert viewport.handler_counts()["frame_change_post"] == 1
    assert not viewport._state["clusters"]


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
    scene.shlight.skin_on_gpu = False     # these scenes test the read path and the CPU plan of deforming receivers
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


def test_walker_plan_follows_the_walk_and_culling_keeps_the_image(blank):
    from shlight_addon.shading.reference import SphereSet, shade
    floor, body, carrier = _walker_scene()
    scene = bpy.context.scene
    shadow_x, walker_x, worst, mean_err = [], [], 0.0, []
    for frame in (1, 9, 17, 25):
        scene.frame_set(frame)
        dg = bpy.context.evaluated_depsgraph_get()
        plan = viewport.prepare_frame(scene, dg, cull=True)
        full = viewport.prepare_frame(scene, dg, cull=False)
        assert len(plan.spheres) == 16
        fp = plan.by_name()["Floor"]
        fp_full = full.by_name()["Floor"]
        # the floor far from the walker drops its spheres, the floor under it keeps them
        assert fp.lists.counts.min() < fp_full.lists.counts.min()
        sp = plan.spheres
        spheres = SphereSet(sp.centers, sp.radii, sp.opacity, sp.source)
        dsp = plan.draw_spheres              # what the lists index: the spheres, then any merged proxies
        light = viewport._frame_lighting(scene, dg, 4)
        verts, up = fp.vertices, np.tile([0.0, 0.0, 1.0], (len(fp.vertices), 1))
        unocc = shade(verts, up, np.ones(3), light, 4)
        ref = shade(verts, up, np.ones(3), light, 4, spheres=spheres)
        culled = np.empty_like(ref)
        for c in range(len(fp.clusters)):
            vid = np.unique(fp.triangles[fp.clusters.triangles_of(c)])
            keep = fp.lists.of(c)
            sub = SphereSet(dsp.centers[keep], dsp.radii[keep], dsp.opacity[keep], dsp.source[keep])
            light_c = dataclasses.replace(light, distant=fp.lists.lighting[c])   # far spheres folded in
            culled[vid] = shade(verts[vid], up[vid], np.ones(3), light_c, 4, spheres=sub)
        err = np.abs(culled - ref) / unocc
        worst = max(worst, float(np.max(err)))
        mean_err.append(float(err.mean()))
        dark = 1.0 - culled[:, 1] / unocc[:, 1]
        w = np.where(dark > 0.5 * dark.max(), dark, 0.0)
        shadow_x.append(float((verts[:, 0] * w).sum() / w.sum()))
        walker_x.append(float(np.mean(sp.centers[:, 0])))   # under a light from above
    print("shadow x", shadow_x, "walker x", walker_x, "worst", worst, "mean", np.mean(mean_err), "kept", fp.lists.counts.min(),
          fp.lists.counts.max(), "cpu ms", plan.timings)
    assert worst < 0.01, worst
    # the shadow moves with the walker: about +3 m over the clip, and stays under it
    assert shadow_x[-1] - shadow_x[0] > 2.0, shadow_x
    assert np.all(np.diff(shadow_x) > 0), shadow_x
    np.testing.assert_allclose(shadow_x, walker_x, atol=0.35)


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
    scene.shlight.skin_on_gpu = False     # these scenes test the read path and the CPU plan of deforming receivers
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


def test_visibility_display_mode_does_not_cull(blank):
    """Far spheres are compensated through the lighting, which the VISIBILITY display ignores: there
    every sphere other than the receiver's own is kept."""
    floor, body, carrier = _walker_scene()
    scene = bpy.context.scene
    scene.frame_set(1)
    dg = bpy.context.evaluated_depsgraph_get()
    shaded = viewport.prepare_frame(scene, dg, cull=True)
    assert shaded.by_name()["Floor"].lists.counts.min() < 16
    scene.shlight.display_mode = "VISIBILITY"
    plan = viewport.prepare_frame(scene, dg, cull=True)
    assert not plan.culled
    assert np.all(plan.by_name()["Floor"].lists.counts == 16)
    assert np.all(plan.by_name()[body.name].lists.counts == 0)     # its own spheres are skipped


def test_panel_status_says_what_is_active_and_why_something_is_off(blank, monkeypatch):
    """The Viewport sub-panel's lines (``viewport.status_lines``): off when the toggle is off; the receiver and
    sphere counts (counted here from the objects' roles and kinds), order, method and light model; the wrong
    shading mode; a Static receiver without a PRT bake; after a frame, the spheres its lists use (each list
    entry checked against the plan) and the CPU / draw times."""
    import types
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
    assert not any("Switch to Solid" in t for t in text)
    ctx.space_data = types.SimpleNamespace(shading=types.SimpleNamespace(type="WIREFRAME"))
    assert "Switch to Solid or Material Preview shading" in [t for _i, t in viewport.status_lines(ctx)]
    ctx.space_data = None
    scene.frame_set(9)
    plan = viewport.prepare_frame(scene, bpy.context.evaluated_depsgraph_get(), True)
    plan.timings["draw_submit_ms"], plan.draws = 12.5, 7
    monkeypatch.setitem(viewport._state, "last", plan)
    used = set()
    for rp in plan.receivers:
        for c in range(len(rp.clusters)):
            used.update(int(i) for i in rp.lists.of(c) if i < len(plan.spheres))
    text = [t for _icon, t in viewport.status_lines(ctx)]
    line = next(t for t in text if t.startswith("Last frame:"))
    assert line.startswith("Last frame: %d of %d spheres in use" % (len(used), len(blockers))), line
    assert 0 < len(used) <= len(blockers)
    assert "CPU %.1f ms plan + 12.5 ms draw, 7 draws" % plan.timings["cpu_ms"] in text
