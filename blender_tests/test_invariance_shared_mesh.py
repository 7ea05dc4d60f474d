"""Invariance 2: two single-user copies replaced by two objects sharing one mesh must not change the frame.

Scenes (``scene_fixtures_invariance``): the bundled demo room with two crates on its floor, and the shared
holodeck scene (``../shared/assets/scenes/holodeck``, imported as is, own camera / sun / sky) with two crates.
Before: two crates with a mesh each, all Static baked in Scene mode. After: the second crate takes the first
one's mesh (Alt+D), and the scene is baked again with Make Single User (the user's consent). Frame 1 drawn
offscreen; the two differ by less than 1% of the mean pixel. The same change baked the way the bake did
before shared meshes were handled (one shared set of attributes, so one crate shows the other's
visibility; the draw now drops that bake on the crate it does not fit and says so) differs by more (the test
can fail).
"""
import bpy
import numpy as np
import pytest

from scene_fixtures_invariance import (add_crate, bake_scene, crate_mesh, demo_room, rel_diff, render,
                                       shared_scene, world_bounds)
from shlight_addon.bake.ray_engine import embree_status

pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex missing")

LIMIT = 0.01


def _holodeck_with_crates():
    objects = shared_scene("holodeck")
    lo, hi = world_bounds(objects)
    size = hi - lo
    s = 0.1 * float(min(size[0], size[1]))
    crates = [add_crate("Crate%d" % i, (lo[0] + f[0] * size[0], lo[1] + f[1] * size[1], lo[2]), crate_mesh("C%d" % i, s))
              for i, f in enumerate(((0.45, 0.55), (0.6, 0.92)))]   # the second 15 cm from a wall
    bpy.context.view_layer.update()
    return crates


def _share(crates):
    a, b = crates
    old = b.data
    b.data = a.data
    bpy.data.meshes.remove(old)
    bpy.context.view_layer.update()


@pytest.mark.parametrize("scene_name", ["demo_room", "holodeck"])
def test_shared_mesh_invariance(scene_name):
    crates = demo_room()[1] if scene_name == "demo_room" else _holodeck_with_crates()
    bake_scene()
    before, _ = render()
    _share(crates)
    # the old behaviour: the shared mesh holds one place's bake (the first crate's); the draw now drops it on the
    # other crate (another place: hash of its world matrix), which still is not the single-user picture
    a, b = bpy.data.objects[crates[0].name], bpy.data.objects[crates[1].name]
    assert a.data == b.data
    old_way, old_report = render()
    assert any("is shared with other objects" in w and b.name in w for w in old_report.warnings), old_report.warnings
    bake_scene(make_single_user=True)
    a, b = bpy.data.objects[crates[0].name], bpy.data.objects[crates[1].name]
    assert a.data != b.data
    after, _ = render()
    d_new, d_old = rel_diff(before, after), rel_diff(before, old_way)
    print("%s: single-user copies -> shared mesh + Make Single User %.4f; one shared bake %.4f"
          % (scene_name, d_new, d_old))
    assert d_new < LIMIT, d_new
    assert d_old > LIMIT, d_old
