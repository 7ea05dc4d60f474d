"""Role "Auto" (the default): resolved from what the object is, by the one resolver every reader uses.

The expected roles come from how each object is built here (an imported rigged character, a keyframed
rigid box, a plain mesh, a camera...), not from the resolver; the readers (the Static caster soup of the
bakes, the viewport's receivers, the panel's label) are checked to follow them.
"""
import bpy
import numpy as np
import pytest

from helpers import make_mesh_object, shared_asset
from shlight_addon.blender import roles, scene_arrays, viewport
from shlight_addon.blender.roles import ROLE_ITEMS

CUBE_V = [(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)]
CUBE_F = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]


def _cube(name, offset=(0, 0, 0)):
    return make_mesh_object(name, np.array(CUBE_V, float) + offset, CUBE_F)


@pytest.fixture
def scene(blank):
    bpy.ops.import_scene.gltf(filepath=shared_asset("characters", "CesiumMan_single_action.glb"))
    man = bpy.data.objects["Cesium_Man"]
    assert any(m.type == "ARMATURE" and m.object is not None for m in man.modifiers)
    car = _cube("Car", (5, 0, 0))
    car.keyframe_insert("location", frame=1)
    car.location.x += 3
    car.keyframe_insert("location", frame=20)
    wheel = _cube("Wheel", (5, 2, 0))         # parented to the moving car: moves with it
    wheel.parent = car
    room = _cube("Room", (-5, 0, 0))
    blob = _cube("Blob", (0, 6, 0))           # shape keys deform it
    blob.shape_key_add(name="Basis")
    blob.shape_key_add(name="Squash")
    wavy = _cube("Wavy", (0, -6, 0))          # an animated modifier setting
    mod = wavy.modifiers.new("Displace", "DISPLACE")
    mod.strength = 0.0
    wavy.keyframe_insert('modifiers["Displace"].strength', frame=1)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
    for ob in (cam, lamp):
        blank.collection.objects.link(ob)
    bpy.context.view_layer.update()
    return blank


EXPECTED = {"Cesium_Man": "DYNAMIC", "Car": "STATIC_MOVING", "Wheel": "STATIC_MOVING", "Room": "STATIC",
            "Blob": "DYNAMIC", "Wavy": "DYNAMIC", "Cam": "IGNORE", "Lamp": "IGNORE"}


def test_auto_is_the_default_and_resolves_from_the_object(scene):
    for name, role in EXPECTED.items():
        ob = bpy.data.objects[name]
        assert ob.shlight.role == "AUTO", name
        assert roles.resolved_role(ob) == role, (name, roles.auto_role(ob))
        assert ob.shlight.resolved_role == role, name            # the read-only property scripts use
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    assert roles.resolved_role(arm) == "IGNORE"


def test_the_readers_follow_the_resolved_roles(scene):
    """The bakes' Static casters and the viewport's receivers: the rigged walker is no longer baked into the
    room as a Static caster (its old default), the camera and the lamp take no part."""
    static = {o.name for o in scene_arrays.objects_with_role(scene, "STATIC")}
    assert static == {"Room"}
    moving = {o.name for o in scene_arrays.objects_with_role(scene, "STATIC_MOVING")}
    assert moving == {"Car", "Wheel"}
    receivers = {o.name for o in viewport.receiver_objects(scene)}
    assert receivers == {n for n, r in EXPECTED.items() if r != "IGNORE"}
    _parts, objects, _skipped = scene_arrays.static_caster_parts(scene, bpy.context.evaluated_depsgraph_get())
    assert {o.name for o in objects} == {"Room"}


def test_explicit_roles_are_kept_and_old_files_keep_theirs(scene, tmp_path):
    man, room = bpy.data.objects["Cesium_Man"], bpy.data.objects["Room"]
    man.shlight.role = "STATIC"                      # an explicit choice wins over what Auto would say
    assert roles.resolved_role(man) == "STATIC"
    # a file from before Auto stored the roles as the numbers 0..3 (Static, Static moving, Dynamic, Ignore)
    room.shlight["role"] = 2
    assert room.shlight.role == "DYNAMIC"
    assert {i[0]: i[-1] for i in ROLE_ITEMS if i[0] != "AUTO"} == {"STATIC": 0, "STATIC_MOVING": 1,
                                                                 "DYNAMIC": 2, "IGNORE": 3}
    path = str(tmp_path / "roles.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    assert bpy.data.objects["Cesium_Man"].shlight.role == "STATIC"
    assert bpy.data.objects["Room"].shlight.role == "DYNAMIC"
    assert bpy.data.objects["Car"].shlight.role == "AUTO"
    assert bpy.data.objects["Car"].shlight.resolved_role == "STATIC_MOVING"


def test_set_role_sets_every_selected_object(scene):
    for ob in bpy.context.view_layer.objects:
        ob.select_set(ob.name in ("Room", "Car", "Cam"))
    assert bpy.ops.shlight.set_role(role="IGNORE") == {"FINISHED"}
    assert [bpy.data.objects[n].shlight.role for n in ("Room", "Car", "Cam")] == ["IGNORE"] * 3
    assert bpy.data.objects["Blob"].shlight.role == "AUTO"
    for ob in bpy.context.view_layer.objects:
        ob.select_set(False)
    with pytest.raises(RuntimeError, match="Select the objects"):
        bpy.ops.shlight.set_role(role="STATIC")
