"""Invariance 5: a receiver split into two objects along a plane must not change the frame.

The demo room (one mesh) is cut by the plane x = 3.3 m into two objects (faces by the side of their centre;
the vertices on the cut are duplicated, UVs, materials and custom normals kept), both Static; the shared holodeck likewise at
its middle. Baked again, the frame differs by less than 1% of its mean pixel (the bake sees the same
casters; only the per-vertex ray sets are dealt out anew). Control (the test can fail): the two halves baked
each without the other (the other half Ignore while baking) differ by more.
"""
import bpy
import pytest

from scene_fixtures_invariance import (bake_scene, demo_room, rel_diff, render, shared_scene, split_object,
                                       world_bounds)
from shlight_addon.bake.ray_engine import embree_status

pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex missing")

LIMIT = 0.01
#: both bakes at this many rays: the cut deals the per-vertex ray sets out anew, so the two differ by the bake's
#: Monte-Carlo noise (seed vs seed, holodeck: 0.65% of the mean pixel at 1024 rays, 0.22% at 4096)
SPLIT_RAYS = 1024


@pytest.mark.parametrize("scene_name", [
    "demo_room",
    # the raw holodeck: 0.71% at 1024 rays (seed vs seed 0.28%; the rest is the vertices on the cut, whose copies
    # each take the axis and the neighbours of their own half). The halves keep their custom normals
    # (``split_object``): decoded again around the cut's new fans they turned a wall by 1.5 degrees, 0.49% with
    # the unsplit bake's own values drawn on both halves (0.001% with the normals kept)
    "holodeck",
])
def test_split_receiver_invariance(scene_name):
    if scene_name == "demo_room":
        room = demo_room()[0]
    else:
        room = shared_scene("holodeck")[0]
    lo, hi = world_bounds([room])
    cut = (0.45 * lo + 0.55 * hi)
    bake_scene(rays=SPLIT_RAYS)
    before, _ = render()
    a, b = split_object(room, cut, (1.0, 0.0, 0.0))
    assert len(a.data.polygons) and len(b.data.polygons)
    bake_scene(rays=SPLIT_RAYS)
    after, _ = render()
    # control: each half baked without the other casting
    for half, other in ((a, b), (b, a)):
        other.shlight.role = "IGNORE"
        bake_scene([half], rays=SPLIT_RAYS)
        other.shlight.role = "STATIC"
    alone, _ = render()
    d, d_alone = rel_diff(before, after), rel_diff(before, alone)
    print("%s: split %.4f; halves baked alone %.4f" % (scene_name, d, d_alone))
    assert d < LIMIT, d
    assert d_alone > LIMIT, d_alone
