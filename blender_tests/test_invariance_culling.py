"""Invariance 6 on real rooms: Backface Culling turned on for a closed mesh must not change the frame.

Scenes (``scene_fixtures_invariance``): the bundled demo room with two crates on its floor, and the shared
holodeck (``../shared/assets/scenes/holodeck``, imported as a user would, own camera / sun / sky) with two
crates. The crates are closed, outward-wound meshes: with Backface Culling on their material only the faces
turned away from the camera go, and those are hidden behind the front ones, so the frame drawn offscreen
differs by less than 1% of its mean pixel (no re-bake: culling is a material setting; the bake keeps both
sides and the draw uses the front one). Control (the test can fail): the same crate with its winding reversed
and culling on shows the camera only back faces, which go: the crate disappears from the frame.
"""
import bmesh
import bpy
import pytest

from scene_fixtures_invariance import bake_scene, demo_room, rel_diff, render
from shlight_addon.bake.ray_engine import embree_status
from test_invariance_shared_mesh import _holodeck_with_crates

pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex missing")

LIMIT = 0.01


def _reverse(ob):
    bm = bmesh.new()
    bm.from_mesh(ob.data)
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    bm.to_mesh(ob.data)
    bm.free()
    ob.data.update()


@pytest.mark.parametrize("scene_name", ["demo_room", "holodeck"])
def test_backface_culling_invariance(scene_name):
    crates = demo_room()[1] if scene_name == "demo_room" else _holodeck_with_crates()
    bake_scene()
    before, _ = render()
    crate = crates[0]
    crate.active_material.use_backface_culling = True
    bpy.context.view_layer.update()
    after, _ = render()
    # control: the crate wound inward (its camera-facing faces are back faces now) with culling on; its bake
    # keeps both sides, so only the culling can change the frame
    _reverse(crate)
    bake_scene()
    inward, _ = render()
    d, d_control = rel_diff(before, after), rel_diff(before, inward)
    print("%s: Backface Culling on a closed crate %.4f; the crate wound inward %.4f" % (scene_name, d, d_control))
    assert d < LIMIT, d
    assert d_control > 2 * LIMIT, d_control
