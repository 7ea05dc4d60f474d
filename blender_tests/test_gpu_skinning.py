"""GPU skinning of armature-deformed receivers (issue 20): Blender's evaluated mesh is the reference.

The walker (CesiumMan, as ``test_viewport_handler._walker_scene`` sets it up) comes with custom normals,
which Blender re-derives from each deformed pose (``gpu_skinning.skinning_problem``: read path); the tests
that skin it clear them first, so that Blender's own normals are the deformed mesh's vertex normals."""
import bpy
import numpy as np
import pytest

from helpers import require_gpu
from shlight_addon.blender import compat, draw, gpu_skinning, offscreen, viewport
from shlight_addon.blender.scene_arrays import matrix_to_numpy
from shlight_addon.shading import skinning as sk
from test_viewport_handler import _walker_scene

FRAMES = (1, 5, 9, 13, 17, 21, 25)


def _clear_custom_normals(obj, sharp=False):
    """No custom normals; ``sharp=False``: smooth vertex normals (the glTF import's sharp edges and flat faces
    removed too), else its sharp edges kept (corner normals by smooth fan)."""
    with bpy.context.temp_override(object=obj, active_object=obj, selected_objects=[obj]):
        bpy.ops.mesh.customdata_custom_splitnormals_clear()
    for name in () if sharp else ("sharp_edge", "sharp_face"):
        attr = obj.data.attributes.get(name)
        if attr is not None:
            obj.data.attributes.remove(attr)
    assert obj.data.normals_domain == ("CORNER" if sharp else "POINT")


def _walker(normals="smooth"):
    """The walker with ``normals`` "as imported" (custom normals), "smooth" or "sharp edges" (custom normals
    cleared, sharp edges kept)."""
    floor, body, carrier = _walker_scene()
    bpy.context.scene.shlight.skin_on_gpu = True         # (the shared scene tests the read path)
    if normals != "as imported":
        _clear_custom_normals(body, normals == "sharp edges")
    return floor, body


NORMALS = ["as imported", "smooth", "sharp edges"]


def _unreadable_custom_normals(body):
    """Before Blender 5.0 encoded custom normals cannot be read: the walker as imported takes the read path
    (checked here; True: the caller's test ends)."""
    if not body.data.has_custom_normals or compat.custom_normals_encoded(body.data):
        return False
    assert gpu_skinning.skinning_problem(body) == "custom normals not readable in this Blender version"
    return True


def _evaluated(body, depsgraph):
    ob = body.evaluated_get(depsgraph)
    me = ob.to_mesh()
    try:
        co = np.empty(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("co", co)
        cn = np.empty(len(me.loops) * 3, np.float32)
        me.corner_normals.foreach_get("vector", cn)
        cv = np.empty(len(me.loops), np.int32)
        me.loops.foreach_get("vertex_index", cv)
    finally:
        ob.to_mesh_clear()
    return co.reshape(-1, 3), cn.reshape(-1, 3), cv


def _normal_twin(me, rest):
    """``normals(points) -> (L, 3)``: the shader's corner normals for skinned positions, in numpy (vertex or fan
    normals; custom normals decoded in the frames found at the rest positions ``rest``)."""
    start, size, cv = gpu_skinning.face_corners(me)
    group, groups = gpu_skinning.normal_groups(me, start, size, cv)
    entries, first, count = sk.corner_adjacency(start, size, cv, len(me.vertices), group, groups)
    frames = None
    if me.has_custom_normals:
        cn = np.empty(len(me.loops) * 3, np.float32)
        me.corner_normals.foreach_get("vector", cn)
        frames = sk.custom_normal_frames(rest, start, size, cv, group, groups, compat.custom_normal_data(me),
                                         cn.reshape(-1, 3))
        nxt, prv, _opp = sk.face_neighbours(start, size, cv)
        edge_fan, edge_vert, _a, _b = sk.fan_edges(group, cv, nxt, prv, len(me.vertices))

    def normals(p):
        n = sk.vertex_normals(p, entries, first, count)
        if frames is not None:
            centre, ref, other, _extra, clnor, _err = frames
            n = sk.decode_custom_normals(p, centre, n, ref, other, edge_fan, edge_vert, clnor)
        return n[group]
    return normals


def _compare_with_evaluated(body, frames):
    """Worst (position error / coordinate scale, normal angle in degrees) of the numpy twin of the shader
    against Blender's evaluated mesh over ``frames``."""
    scene = bpy.context.scene
    skin, why = gpu_skinning.skinned(body, upload=False)
    assert skin is not None, why
    me = body.data
    rest = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", rest)
    rest = rest.reshape(-1, 3)
    twin = _normal_twin(me, rest)
    pos_err, ang_err, moved = 0.0, 0.0, 0.0
    for f in frames:
        scene.frame_set(f)
        dg = bpy.context.evaluated_depsgraph_get()
        mats = gpu_skinning.bone_matrices(skin, body.evaluated_get(dg), dg)
        p = sk.skin_points(rest, skin.weights, mats)
        co, cn, cv = _evaluated(body, dg)
        pos_err = max(pos_err, float(np.abs(p - co).max() / np.abs(co).max()))
        moved = max(moved, float(np.abs(p - rest).max()))
        n = twin(p)
        cos = np.einsum("ij,ij->i", n / np.linalg.norm(n, axis=1)[:, None], cn / np.linalg.norm(cn, axis=1)[:, None])
        ang_err = max(ang_err, float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max()))
    return skin, pos_err, ang_err, moved


# ------------------------------------------------------------------------------------------- core, no GPU

def test_weights_are_normalised_by_their_sum_and_unweighted_vertices_stay():
    # vertex 0: groups a (0.2) and b (0.6) -> 0.25 / 0.75; vertex 1: only a group with no bone -> rest;
    # vertex 2: weight 0 on a bone and 5e-5 on another (below Blender's 1e-4 contribution) -> rest
    w = sk.skin_weights(3, [0, 0, 1, 2, 2], [0, 1, 2, 0, 1], [0.2, 0.6, 0.9, 0.0, 5e-5], [4, 7, -1])
    np.testing.assert_allclose(w.weight[0, :2], [0.25, 0.75], rtol=1e-6)
    assert list(w.index[0, :2]) == [4, 7]
    assert np.all(w.weight[1] == 0) and np.all(w.weight[2] == 0)
    assert w.histogram()[:3] == [1, 1, 1]          # (the 5e-5 membership is an influence that moves nothing)
    m = np.stack([np.eye(4)] * 8)
    m[4, :3, 3] = (1.0, 0.0, 0.0)
    m[7, :3, 3] = (0.0, 2.0, 0.0)
    p = sk.skin_points(np.zeros((3, 3)), w, m)
    np.testing.assert_allclose(p, [[0.25, 1.5, 0.0], [0, 0, 0], [0, 0, 0]], atol=1e-7)


def test_more_influences_than_the_shader_blends_do_not_fit():
    w = sk.skin_weights(1, [0] * 5, [0, 1, 2, 3, 4], [0.2] * 5, [0, 1, 2, 3, 4])
    assert w.max_influences == 5 and not w.fits()


@pytest.mark.parametrize("normals", NORMALS)
def test_walker_skinned_positions_and_normals_match_blenders_evaluated_mesh(blank, normals):
    """The numpy twin of the shader (the same formula, the same per-frame bone read) against Blender's
    evaluated mesh over the walk: positions within float32, normals (vertex or fan normals recomputed from the
    skinned positions) within 0.05 degrees."""
    floor, body = _walker(normals)
    if _unreadable_custom_normals(body):
        return
    skin, pos_err, ang_err, _moved = _compare_with_evaluated(body, FRAMES)
    print("walker influences per vertex (0..4):", skin.weights.histogram())
    print("walker (%s): positions %.2e of the scale, normals worst %.4f deg"
          % (normals, pos_err, ang_err))
    assert pos_err <= 4 * np.finfo(np.float32).eps
    assert ang_err < 0.05


def _quad_rig(flat):
    """A 2 x 0.5 m cylinder of quads (32 x 8) on a two-bone armature, weights blended over its middle,
    the upper bone bent 50 degrees at frame 2; ``flat``: flat-shaded faces."""
    scene = bpy.context.scene
    bpy.ops.mesh.primitive_cylinder_add(vertices=32, radius=0.25, depth=2.0, location=(0, 0, 1.0),
                                        end_fill_type="TRIFAN")       # triangles at the ends, quads around
    cyl = bpy.context.active_object
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="DESELECT")
    bpy.ops.object.mode_set(mode="OBJECT")
    me = cyl.data
    # cut into rings: a loop-cut is an edit operator; add rings by a Subdivide of the side faces instead
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.mesh.subdivide(number_cuts=7)
    bpy.ops.object.mode_set(mode="OBJECT")
    if flat:
        me.shade_flat()
    else:
        me.shade_smooth()
    arm_data = bpy.data.armatures.new("Rig")
    arm = bpy.data.objects.new("Rig", arm_data)
    scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    lower = arm_data.edit_bones.new("Lower")
    lower.head, lower.tail = (0, 0, 0), (0, 0, 1)
    upper = arm_data.edit_bones.new("Upper")
    upper.head, upper.tail = (0, 0, 1), (0, 0, 2)
    upper.parent = lower
    bpy.ops.object.mode_set(mode="OBJECT")
    co = np.empty(len(me.vertices) * 3)
    me.vertices.foreach_get("co", co)
    z = co.reshape(-1, 3)[:, 2] + 1.0
    t = np.clip((z - 0.7) / 0.6, 0.0, 1.0)
    g_low, g_up = cyl.vertex_groups.new(name="Lower"), cyl.vertex_groups.new(name="Upper")
    for i, w in enumerate(t):
        if w < 1.0:
            g_low.add([i], float(1.0 - w), "REPLACE")
        if w > 0.0:
            g_up.add([i], float(w), "REPLACE")
    mod = cyl.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    cyl.shlight.role = "DYNAMIC"
    pb = arm.pose.bones["Upper"]
    pb.rotation_mode = "XYZ"
    pb.rotation_euler = (0.0, 0.0, 0.0)
    pb.keyframe_insert("rotation_euler", frame=1)
    pb.rotation_euler = (np.radians(50.0), 0.0, np.radians(20.0))
    pb.keyframe_insert("rotation_euler", frame=2)
    arm.location = (0.3, -0.2, 0.0)
    arm.rotation_euler = (0.0, 0.0, 0.4)
    return cyl


@pytest.mark.parametrize("flat", [False, True], ids=["smooth quads", "flat quads"])
def test_bent_quad_cylinder_matches_blenders_evaluated_mesh(blank, flat):
    """Quads (face normal from the diagonals), flat faces (fans of one corner), an armature moved and turned
    in the world (premat / postmat): the same comparison as the walker's at the rest and the bent pose."""
    cyl = _quad_rig(flat)
    _skin, pos_err, ang_err, moved = _compare_with_evaluated(cyl, (1, 2))
    print("cylinder (%s): positions %.2e of the scale, normals worst %.4f deg, bent by %.2f m"
          % ("flat" if flat else "smooth", pos_err, ang_err, moved))
    assert moved > 0.3
    assert pos_err <= 4 * np.finfo(np.float32).eps
    assert ang_err < 0.05


def test_a_rest_pose_change_reaches_the_skinning(blank):
    """A bone moved in the armature's edit mode (the rest pose): the skinning matrices follow (the rests are
    compared every frame), against Blender's evaluated mesh."""
    floor, body = _walker()
    scene = bpy.context.scene
    arm = body.modifiers[0].object
    _compare_with_evaluated(body, (5,))                      # cache made with the old rest pose
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    assert gpu_skinning.skinning_problem(body) == "armature in edit mode"
    bone = arm.data.edit_bones[2]
    bone.head.z += 0.1
    bone.tail.z += 0.1
    bpy.ops.object.mode_set(mode="OBJECT")
    _skin, pos_err, ang_err, _moved = _compare_with_evaluated(body, (5, 9))
    assert pos_err <= 4 * np.finfo(np.float32).eps
    assert ang_err < 0.05


# ------------------------------------------------------------------------------------------- paths, panel

def _problem_after(body, change):
    change(body)
    return gpu_skinning.skinning_problem(body)


@pytest.mark.parametrize("case, reason", [
    ("shape keys", "shape keys"),
    ("preserve volume", "preserve volume"),
    ("bbones", "B-Bones"),
    ("second modifier", "a second modifier"),
    ("edit mode", "edit mode"),
    ("envelopes", "bone envelopes"),
])
def test_fall_back_cases_take_the_read_path_and_say_why(blank, case, reason):
    floor, body = _walker()
    arm = body.modifiers[0].object
    if case == "shape keys":
        body.shape_key_add(name="Basis")
    elif case == "preserve volume":
        body.modifiers[0].use_deform_preserve_volume = True
    elif case == "bbones":
        arm.data.bones[0].bbone_segments = 4
    elif case == "second modifier":
        body.modifiers.new("Smooth", "SMOOTH")
    elif case == "envelopes":
        body.modifiers[0].use_bone_envelopes = True
    elif case == "edit mode":
        bpy.context.view_layer.objects.active = body
        bpy.ops.object.mode_set(mode="EDIT")
    try:
        assert reason in (gpu_skinning.skinning_problem(body) or "")
        text = gpu_skinning.path_text(body)
        assert text == "%s: mesh read each frame (%s)" % (body.name, gpu_skinning.skinning_problem(body))
        scene = bpy.context.scene
        assert body.name in _read_by_the_draw(scene)  # the draw reads its mesh
    finally:
        if case == "edit mode":
            bpy.ops.object.mode_set(mode="OBJECT")


def _read_by_the_draw(scene):
    """Names of the receivers whose meshes one viewport frame (as the handler draws it) read into the receiver
    cache (GPU-skinned receivers are not read)."""
    from shlight_addon.blender import receiver_cache
    from test_viewport_handler import draw_view, top_camera
    require_gpu()
    draw.clear_caches()
    draw_view(scene, *top_camera(), size=32)
    return {name for name, _uid in receiver_cache.entries()}


def test_a_skinned_walker_is_not_read_by_the_draw_and_the_panel_says_so(blank):
    floor, body = _walker()
    scene = bpy.context.scene
    assert gpu_skinning.path_text(body) == "%s: skinned on the GPU" % body.name
    read = _read_by_the_draw(scene)
    assert body.name not in read and "Floor" in read
    scene.shlight.skin_on_gpu = False                   # the scene's setting (the Shading panel's GPU Skinning)
    assert body.name in _read_by_the_draw(scene)
    scene.shlight.skin_on_gpu = True

    class Ctx:
        pass
    ctx = Ctx()
    ctx.scene, ctx.view_layer, ctx.space_data = scene, bpy.context.view_layer, None
    scene.shlight.viewport_enabled = True
    lines = [t for _i, t in viewport.status_lines(ctx)]
    assert "%s: skinned on the GPU" % body.name in lines


# ------------------------------------------------------------------------------------------- pictures

def _camera():
    from mathutils import Matrix, Vector
    eye, target = Vector((0.0, -2.4, 1.2)), Vector((0.0, 0.0, 0.75))
    rot = (target - eye).to_track_quat("-Z", "Y").to_matrix().to_4x4()
    view = (Matrix.Translation(eye) @ rot).inverted()
    proj = np.array([[1.8, 0, 0, 0], [0, 1.8, 0, 0], [0, 0, -1.002, -0.2002], [0, 0, -1, 0]])
    return np.array(view), proj


def _pictures(scene, size=192):
    view, proj = _camera()
    dg = bpy.context.evaluated_depsgraph_get()
    out = []
    for on in (True, False):
        settings = draw.DrawSettings.from_scene(scene)
        settings.skin_on_gpu = on
        rgba, _depth, report = offscreen.render_offscreen(dg, view, proj, size, size, settings)
        out.append(rgba[..., :3])
    return out


def _carry_to_centre(scene):
    carrier = bpy.data.objects["Carrier"]
    carrier.animation_data_clear()
    carrier.location = (0.0, 0.0, 0.0)


@pytest.mark.parametrize("normals", NORMALS)
def test_skinned_walker_picture_equals_the_read_path_over_the_walk(blank, normals):
    require_gpu()
    floor, body = _walker(normals)
    if _unreadable_custom_normals(body):
        return
    scene = bpy.context.scene
    _carry_to_centre(scene)
    worst = 0.0
    for f in FRAMES:
        scene.frame_set(f)
        gpu_pic, read_pic = _pictures(scene)
        if f == FRAMES[0]:                           # the walker fills part of the picture
            body.hide_viewport = True
            empty, _ = _pictures(scene)
            body.hide_viewport = False
            assert np.count_nonzero(np.any(np.abs(empty - read_pic) > 0.01, axis=2)) > 2000
            assert not np.array_equal(gpu_pic, read_pic)    # two paths (float rounding differs)
        top = float(read_pic.max())                  # the unoccluded (sunlit, no sphere) value
        assert top > 0.05
        covered = np.count_nonzero(np.any(read_pic != gpu_pic, axis=2))
        err = float(np.abs(gpu_pic - read_pic).max()) / top
        worst = max(worst, err)
        print("frame %d: max |GPU skinned - read path| %.2e of the unoccluded value (%d pixels differ)"
              % (f, err, covered))
        assert err <= 1e-3
    print("worst over the walk: %.2e" % worst)


def test_a_weight_edit_and_a_mesh_edit_reach_the_skinned_picture(blank):
    require_gpu()
    floor, body = _walker()
    scene = bpy.context.scene
    _carry_to_centre(scene)
    scene.frame_set(9)
    before, _ = _pictures(scene)
    # weight edit: the hips' group takes every vertex at full weight of the first group
    vg = body.vertex_groups[0]
    vg.add(list(range(len(body.data.vertices))), 1.0, "REPLACE")
    bpy.context.view_layer.update()
    gpu_pic, read_pic = _pictures(scene)
    assert float(np.abs(gpu_pic - before).max()) > 0.05            # the picture changed
    assert float(np.abs(gpu_pic - read_pic).max()) <= 1e-3 * float(read_pic.max())
    # mesh edit: the vertices move up 0.2 m in the mesh
    co = np.empty(len(body.data.vertices) * 3, np.float32)
    body.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    co[:, 2 if abs(matrix_to_numpy(body.matrix_world)[2, 2]) > 0.5 else 1] += 0.2
    body.data.vertices.foreach_set("co", co.ravel())
    body.data.update()
    bpy.context.view_layer.update()
    gpu_pic2, read_pic2 = _pictures(scene)
    assert float(np.abs(gpu_pic2 - gpu_pic).max()) > 0.05
    assert float(np.abs(gpu_pic2 - read_pic2).max()) <= 1e-3 * float(read_pic2.max())


def test_bent_flat_quad_cylinder_picture_equals_the_read_path(blank):
    """The shader's quad and flat-face paths: the bent cylinder of flat quads in the walker's set (walker hidden)."""
    require_gpu()
    floor, body = _walker()
    body.hide_viewport = True
    cyl = _quad_rig(flat=True)
    scene = bpy.context.scene
    for f in (1, 2):
        scene.frame_set(f)
        gpu_pic, read_pic = _pictures(scene)
        err = float(np.abs(gpu_pic - read_pic).max()) / float(read_pic.max())
        print("cylinder frame %d: max |GPU skinned - read path| %.2e of the unoccluded value" % (f, err))
        assert not np.array_equal(gpu_pic, read_pic)
        assert err <= 1e-3


def test_skinned_walker_sampling_a_volume_equals_the_read_path(blank):
    """A Dynamic receiver samples the SH volumes (the variant with the PRT slots and the volume lookup): the
    skinned walker inside a probe grid whose visibility varies across it, against the read path."""
    require_gpu()
    from shlight_addon.bake.probe_volume import ProbeGrid
    from shlight_addon.blender.volume_storage import write_grid
    from shlight_addon.sh.basis import SQRT_4PI
    floor, body = _walker()
    scene = bpy.context.scene
    _carry_to_centre(scene)
    empty = bpy.data.objects.new("SH Volume", None)
    scene.collection.objects.link(empty)
    empty.shlight.kind = "VOLUME"
    empty.empty_display_type = "CUBE"
    empty.location = (0.0, 0.0, 1.0)
    empty.scale = (1.0, 1.0, 1.0)
    bpy.context.view_layer.update()
    res = (4, 4, 4)
    x, y, z = np.meshgrid(*[np.linspace(-1, 1, n) for n in res], indexing="ij")
    coeffs = np.zeros(res + (16,))
    coeffs[..., 0] = (0.55 + 0.3 * x + 0.1 * z) * SQRT_4PI      # darker towards -x
    coeffs[..., 2] = 0.4 * (1.0 + 0.5 * y)                      # more open above (l = 1, m = 0)
    write_grid(empty, ProbeGrid(np.array(empty.matrix_world), res, 4, coeffs, np.ones(res, bool)), baked_at="t")
    for f in (5, 13):
        scene.frame_set(f)
        gpu_pic, read_pic = _pictures(scene)
        body.hide_viewport = True
        empty_pic, _ = _pictures(scene)
        body.hide_viewport = False
        assert np.count_nonzero(np.any(np.abs(empty_pic - read_pic) > 0.01, axis=2)) > 1000
        err = float(np.abs(gpu_pic - read_pic).max()) / float(read_pic.max())
        print("volume, frame %d: max |GPU skinned - read path| %.2e of the unoccluded value" % (f, err))
        assert not np.array_equal(gpu_pic, read_pic)
        assert err <= 1e-3
    bpy.data.objects.remove(empty)              # the volume matters: without it the walker's picture changes
    bpy.context.view_layer.update()
    unlit, _ = _pictures(scene)
    assert np.count_nonzero(np.any(np.abs(unlit - gpu_pic) > 0.01, axis=2)) > 500
