"""Invariance test 1 on real rooms: the bundled demo room (docs/examples/demo_scene.py) and the shared holodeck
(``../shared/assets/scenes/holodeck``, imported as a user would, seen from outside: its walls are single
sided, so the camera looks at their back faces). A random half of every Static mesh's faces is flipped and
the scene re-baked: the frame (the draw module's offscreen render) differs by < 1% of the mean pixel.

Both are made flat shaded first: with smooth shading Blender's own vertex normals change with a flipped
face (they are the sum of the neighbouring faces' normals), in Cycles as in shlight.
"""
import os
import sys

import bpy
import numpy as np
import pytest

from helpers import require_gpu, select_only, shared_asset
from scene_fixtures_twosided import flip_random_half, look_at_camera, set_flat
from shlight_addon.bake.ray_engine import embree_status
from test_twosided_render import _mean_rel_diff, render

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "docs", "examples"))
pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex not available")


def _bake(objs, rays):
    select_only(objs)
    assert bpy.ops.shlight.bake_visibility(order=4, rays=rays) == {"FINISHED"}


def _flip_invariance(scene, statics, rays=64, w=96, h=54):
    for o in statics:
        set_flat(o)
    _bake(statics, rays)
    before, depth, _ = render(scene, w, h, model="CAPS")
    for i, o in enumerate(statics):
        flip_random_half(o, seed=100 + i)
    _bake(statics, rays)
    after, depth2, _ = render(scene, w, h, model="CAPS")
    on = (depth < 1) & (depth2 < 1)
    assert on.mean() > 0.3
    return _mean_rel_diff(before, after, on), before, after, on


def test_demo_room_flip_invariance(blank):
    require_gpu()
    import demo_scene
    from demo_reference import refine_mesh
    info = demo_scene.build_demo_scene(progress=None)
    room = bpy.data.objects[info["room"]]
    refine_mesh(room, 0.5)
    statics = [o for o in bpy.context.scene.objects if o.type == "MESH" and o.shlight.role == "STATIC"]
    assert room in statics
    diff, before, after, on = _flip_invariance(bpy.context.scene, statics)
    print("demo room: half the faces flipped %.4f" % diff)
    assert diff < 0.01, diff


def test_shared_holodeck_flip_invariance_seen_from_outside(blank):
    require_gpu()
    path = shared_asset("scenes", "holodeck", "holodeck.obj")
    scene = blank
    bpy.ops.wm.obj_import(filepath=path)
    statics = [o for o in scene.objects if o.type == "MESH"]
    for o in statics:
        o.shlight.role = "STATIC"
    # a sky and a sun (as the demo's), camera outside above a corner
    world = bpy.data.worlds.new("Sky")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.5
    scene.world = world
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (np.radians(35), 0, np.radians(40))
    scene.collection.objects.link(sun)
    bbox = np.array([np.array(o.matrix_world) @ np.r_[c[:], 1.0] for o in statics for c in o.bound_box])[:, :3]
    lo, hi = bbox.min(0), bbox.max(0)
    centre, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    cam = look_at_camera(scene, tuple(centre + np.array([0.55, -0.7, 0.5]) * size), tuple(centre))
    cam.data.clip_start, cam.data.clip_end = 0.01 * size, 10.0 * size
    diff, before, after, on = _flip_invariance(scene, statics)
    print("holodeck: half the faces flipped %.4f" % diff)
    assert diff < 0.01, diff
