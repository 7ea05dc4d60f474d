"""What the viewport frame keeps per receiver (``receiver_items``: slots with the role, skinning verdict, albedo and
an in-place ``ShdObject`` block; ``gpu_skinning.upload_bones``: in-place bone blocks, rest poses compared once per
edit): every change shows in the next frame.

Reference: the same frame drawn with every cache dropped first (``draw.clear_caches``: nothing kept, every block
made new), within 1e-3 of the unoccluded value (the brightest pixel of the sun-lit floor bounds it from below);
each change must also show (the frame differs from the one before it)."""
import bpy
import numpy as np

from helpers import make_mesh_object, require_gpu
from test_frame_cache import _fresh, _frame, _look_at, _room, _top_view
from test_viewport_handler import grid_floor


def _assert_kept_equals_fresh(scene, view, proj, before, what):
    kept, rep, _lists = _frame(scene, view, proj)
    fresh = _fresh(scene, view, proj)
    scale = float(fresh[..., :3].max())
    assert scale > 0.0, what
    err = float(np.abs(kept - fresh)[..., :3].max()) / scale
    assert err < 1e-3, (what, err)
    if before is not None:
        assert np.count_nonzero(np.abs(kept - before)[..., :3] > 1e-3 * scale) > 20, what
    return kept, rep


def _skinned_walker():
    """The GPU-skinned walker (smooth normals) at the centre, walking in place; a view of it."""
    from test_gpu_skinning import _carry_to_centre, _walker
    _floor, body = _walker("smooth")
    scene = bpy.context.scene
    _carry_to_centre(scene)
    return (scene, body) + tuple(_look_at((0.0, -2.6, 1.4), (0.0, 0.0, 0.75)))


def test_kept_skinned_frames_follow_the_walk_a_posed_bone_and_a_moved_carrier(blank):
    """The GPU-skinned walker over frames of its walk with the frame's caches kept (slots, bone blocks updated in
    place, rest poses compared once), then a bone posed by hand and the walker carried aside (a pure transform:
    nothing is dropped): each frame equals the uncached one."""
    require_gpu()
    scene, body, view, proj = _skinned_walker()
    scene.frame_set(1)
    before, rep = _assert_kept_equals_fresh(scene, view, proj, None, "first frame")
    assert rep.objects == 2
    _frame(scene, view, proj)                         # a kept frame: the slots are in use from here on
    for f in (5, 13):
        scene.frame_set(f)
        before, _rep = _assert_kept_equals_fresh(scene, view, proj, before, "frame %d" % f)
        _frame(scene, view, proj)
    arm = next(m.object for m in body.modifiers if m.type == "ARMATURE")
    bone = max(arm.pose.bones, key=lambda b: b.length)
    bone.rotation_mode = "XYZ"
    bone.rotation_euler = (0.6, 0.0, 0.4)
    before, _rep = _assert_kept_equals_fresh(scene, view, proj, before, "posed bone")
    _frame(scene, view, proj)
    bpy.data.objects["Carrier"].location = (0.35, 0.1, 0.0)
    _assert_kept_equals_fresh(scene, view, proj, before, "moved carrier")


def test_kept_receivers_follow_a_move_an_addition_a_new_material_and_a_removal(blank):
    """A receiver moved (its block updated in place), a receiver added, given another material, mirrored and
    removed: each shows in the next frame, which equals the uncached frame."""
    require_gpu()
    scene, floor, sun, mat, spheres = _room(world=(0.05, 0.05, 0.05))
    view, proj = _top_view()
    before = _frame(scene, view, proj)[0]
    _frame(scene, view, proj)
    v, t = grid_floor(4, 0.4)
    tile = make_mesh_object("Tile", v + np.array([0.6, 0.7, 0.25]), t)
    tile.shlight.role = "DYNAMIC"
    tile.data.materials.append(mat)
    before, rep = _assert_kept_equals_fresh(scene, view, proj, before, "added")
    assert rep.objects == 2
    _frame(scene, view, proj)
    tile.location = (-1.1, -0.6, 0.1)
    before, _rep = _assert_kept_equals_fresh(scene, view, proj, before, "moved")
    _frame(scene, view, proj)
    red = bpy.data.materials.new("Red")
    red.use_nodes = True
    red.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.9, 0.1, 0.1, 1.0)
    tile.data.materials[0] = red
    before, _rep = _assert_kept_equals_fresh(scene, view, proj, before, "new material")
    _frame(scene, view, proj)
    tile.rotation_euler = (0.0, 0.5, 0.0)
    tile.scale = (-1.0, 1.0, 1.0)                     # mirrored: its winding turns on screen
    before, _rep = _assert_kept_equals_fresh(scene, view, proj, before, "rotated and mirrored")
    _frame(scene, view, proj)
    bpy.data.objects.remove(tile)
    _kept, rep = _assert_kept_equals_fresh(scene, view, proj, before, "removed")
    assert rep.objects == 1


def test_kept_scene_and_sphere_blocks_follow_a_turned_sun_a_moved_sphere_and_the_strength(blank):
    """The kept ``ShdScene`` / ``ShdCaps`` blocks (made again only for a new lighting or other settings) and the
    ``ShdSpheres`` block (updated in place): a sun turned, a sphere moved and the shadow strength changed each
    show in the next frame, which equals the uncached frame."""
    require_gpu()
    scene, floor, sun, mat, spheres = _room(world=(0.05, 0.05, 0.05))
    view, proj = _top_view()
    before = _frame(scene, view, proj)[0]
    _frame(scene, view, proj)
    sun_ob = next(o for o in scene.objects if o.type == "LIGHT")
    sun_ob.rotation_euler = (0.5, 0.2, 0.0)
    before, _rep = _assert_kept_equals_fresh(scene, view, proj, before, "turned sun")
    _frame(scene, view, proj)
    spheres[0].location = (-0.4, 0.9, 0.5)
    before, _rep = _assert_kept_equals_fresh(scene, view, proj, before, "moved sphere")
    _frame(scene, view, proj)
    scene.shlight.shadow_strength = 0.4
    _assert_kept_equals_fresh(scene, view, proj, before, "strength")


def test_kept_skinned_frame_follows_a_rest_pose_edit(blank):
    """A bone's rest head moved in edit mode (an armature edit: the kept cache and its rest-pose comparisons are
    dropped) shows in the next frame, which equals the uncached frame."""
    require_gpu()
    scene, body, view, proj = _skinned_walker()
    scene.frame_set(5)
    before = _frame(scene, view, proj)[0]
    _frame(scene, view, proj)
    arm = next(m.object for m in body.modifiers if m.type == "ARMATURE")
    name = max(arm.data.bones, key=lambda b: b.length).name
    with bpy.context.temp_override(active_object=arm, object=arm, selected_objects=[arm]):
        bpy.context.view_layer.objects.active = arm
        bpy.ops.object.mode_set(mode="EDIT")
        eb = arm.data.edit_bones[name]
        eb.head = eb.head + (eb.tail - eb.head) * 0.3
        bpy.ops.object.mode_set(mode="OBJECT")
    _assert_kept_equals_fresh(scene, view, proj, before, "rest pose edit")
