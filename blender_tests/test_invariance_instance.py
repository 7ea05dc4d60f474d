"""Invariance 3: a caster replaced by a collection instance of it must not change the frame.

Demo room and shared holodeck (``scene_fixtures_invariance``) with two crates; the first crate is moved into
a collection excluded from the view layer and placed again as a collection instance at the same place, and
the scene is baked again. The instance casts in the PRT bake as the crate did, and it gets a scene bake of its
own place (stored on its instancer), so it is shaded as the crate was. The frame differs by less than 1% of its
mean pixel. Control (the test can fail): the instance hidden and the scene baked again (the crate gone) differs
by more. (Lit like a moving object instead, volume + blockers with no volume in the room, the instance's own
faces lost the room's shadows: 14.1% on the demo room.)
"""
import bpy
import pytest

from scene_fixtures_invariance import bake_scene, demo_room, rel_diff, render, to_collection_instance
from shlight_addon.bake.ray_engine import embree_status
from test_invariance_shared_mesh import _holodeck_with_crates

pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex missing")

LIMIT = 0.01
#: the refined variant's split tolerance (the default 0.06 splits none of the crate's 0.23 m edges)
TOLERANCE = 0.02


@pytest.mark.parametrize("scene_name", ["demo_room", "holodeck"])
def test_collection_instance_invariance(scene_name):
    crates = demo_room()[1] if scene_name == "demo_room" else _holodeck_with_crates()
    bake_scene()
    before, _ = render()
    to_collection_instance(crates[0])
    bake_scene()
    after, report = render()
    # control: the crate gone (the instance hidden), baked again: its shadow and its pixels go
    bpy.data.objects["%s instance" % crates[0].name].hide_viewport = True
    bpy.context.view_layer.update()
    bake_scene()
    gone, _ = render()
    d, d_gone = rel_diff(before, after), rel_diff(before, gone)
    print("%s: caster -> collection instance %.4f; caster removed %.4f" % (scene_name, d, d_gone))
    assert d < LIMIT, d
    assert d_gone > 2 * LIMIT, d_gone


@pytest.mark.parametrize("scene_name", ["demo_room", "holodeck"])
def test_collection_instance_invariance_with_the_crate_refined(scene_name):
    """The same with Refine All Meshes on, so the crate (3 x 3 quads a side, no edge over Max Edge) is baked on a
    refined copy where its shadows vary, as an object and again as an instance: the instance's refined copy
    (``instance_storage`` entry ``refined``, more vertices than the crate's mesh) gives the same frame as the
    object's. The tolerance is lowered so that the crate is split (the default splits none of its edges); the shared
    scene is set to centimetres, as the bake's unit warning asks."""
    from shlight_addon.blender import prt_refined
    from shlight_addon.blender.instance_storage import KEY
    crates = demo_room()[1] if scene_name == "demo_room" else _holodeck_with_crates()
    scene = bpy.context.scene
    if scene_name == "holodeck":
        scene.unit_settings.scale_length = 0.01      # modelled in centimetres (the bake's warning says so)
    scene.shl_refine.all_meshes = True
    scene.shl_refine.tolerance = TOLERANCE
    bake_scene()
    crate = crates[1]                                # 5 cm (15 cm) from a wall: its shadows vary on its faces
    object_copy = prt_refined.drawn_copy(crate)
    assert object_copy is not None and _levels(object_copy) >= 1
    before, _ = render()
    empty = to_collection_instance(crate)
    bake_scene()
    entries = list((empty.get(KEY) or {}).values())
    assert len(entries) == 1 and entries[0].get("refined") is not None, entries
    inst_copy = entries[0]["refined"]
    assert _levels(inst_copy) >= 1 and len(inst_copy.vertices) > _corner_split_count(crate)
    after, report = render()
    empty.hide_viewport = True
    bpy.context.view_layer.update()
    bake_scene()
    gone, _ = render()
    d, d_gone = rel_diff(before, after), rel_diff(before, gone)
    print("%s, refined: caster -> collection instance %.4f; caster removed %.4f; crate copy %d vertices as an "
          "object, %d as an instance (mesh %d)" % (scene_name, d, d_gone, len(object_copy.vertices),
                                                  len(inst_copy.vertices), len(crate.data.vertices)))
    assert d < LIMIT, d
    assert d_gone > 2 * LIMIT, d_gone


def _levels(copy):
    from shlight_addon.blender import prt_storage
    return int((prt_storage.read_meta(copy) or {}).get("levels", 0))


def _corner_split_count(ob):
    """Vertices of ``ob``'s mesh split at corners whose normals differ (what a refined copy starts from)."""
    import numpy as np
    mesh = ob.data
    mesh.calc_loop_triangles()
    keys = {(lt.vertices[k], tuple(np.round(lt.split_normals[k], 4))) for lt in mesh.loop_triangles for k in range(3)}
    return len(keys)
