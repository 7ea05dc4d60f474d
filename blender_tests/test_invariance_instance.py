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
