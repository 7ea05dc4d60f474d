"""Invariance 4: the whole scene (objects, camera, lights and the world's rotation) moved by one rigid
transform must not change the frame.

The world turns through a Mapping node on its Environment Texture (Generated -> Mapping -> texture), which
``lighting_arrays`` honours: a first test checks that against an independent reference, the equirect image
rolled by whole pixel columns (a rotation about +z) and projected without any mapping. Then the demo room
(courtyard image world) and the shared holodeck (its image-less sky gets the same courtyard image so the
world's rotation matters) are baked and drawn, moved with their world, baked again and drawn: < 1% of the
mean pixel apart. Control (the test can fail): the same move with the world left unturned differs by more.
"""
import math

import bpy
import numpy as np
import pytest
from mathutils import Matrix

from helpers import demo_module
from scene_fixtures_invariance import (bake_scene, demo_room, move_scene, rel_diff, render, rigid_matrix,
                                       shared_scene)
from shlight_addon.bake.ray_engine import embree_status
from shlight_addon.blender import lighting_arrays
from shlight_addon.shading import lighting as shl

LIMIT = 0.01
#: the bake's ray directions are world-space sets, so a moved vertex is sampled along other directions: the
#: two bakes differ by their Monte-Carlo noise (measured 1.006% of the mean pixel on the demo room at 256 rays,
#: which is the noise, not the model); 1024 rays halve it
RIGID_RAYS = 1024


def _image_world(pixels):
    h, w, _c = pixels.shape
    img = bpy.data.images.new("Sky", w, h, float_buffer=True)
    img.pixels.foreach_set(pixels.astype(np.float32).ravel())
    world = bpy.data.worlds.new("W")
    if world.node_tree is None:
        world.use_nodes = True
    nodes, links = world.node_tree.nodes, world.node_tree.links
    env = nodes.new("ShaderNodeTexEnvironment")
    env.image = img
    links.new(env.outputs["Color"], nodes["Background"].inputs["Color"])
    return world, env


def test_world_mapping_rotation_matches_rolled_image(blank):
    rng = np.random.default_rng(3)
    h, w = 32, 64
    pix = np.ones((h, w, 4))
    pix[..., :3] = rng.random((h, w, 3)) ** 3 * 4.0
    world, env = _image_world(pix)
    nodes, links = world.node_tree.nodes, world.node_tree.links
    coord, mapping = nodes.new("ShaderNodeTexCoord"), nodes.new("ShaderNodeMapping")
    links.new(coord.outputs["Generated"], mapping.inputs["Vector"])
    links.new(mapping.outputs["Vector"], env.inputs["Vector"])
    shift = 8                                          # columns: 8 / 64 of a turn = 45 degrees
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, 2 * math.pi * shift / w)
    warnings = []
    sh = lighting_arrays.world_sh(world, 4, warnings)
    assert not warnings, warnings
    # the texture is looked up at Rz(theta) d: the radiance at azimuth phi is the image's at phi + theta, and the
    # image's u falls as the azimuth rises, so the rotated world is the image rolled by +shift columns
    rolled = shl.project_blender_equirect(np.roll(pix, shift, axis=1), 4)
    other = shl.project_blender_equirect(np.roll(pix, -shift, axis=1), 4)
    scale = np.max(np.abs(rolled))
    assert np.max(np.abs(sh - rolled)) < 1e-3 * scale, np.max(np.abs(sh - rolled)) / scale
    assert np.max(np.abs(sh - other)) > 0.05 * scale
    # the cap model's world cells: the same rotation (their irradiance on +x, +y, -x, -y faces)
    cells = lighting_arrays._from_source(lighting_arrays._world_source(world, []), "cells", 64)
    ref_world, _e = _image_world(np.roll(pix, shift, axis=1))
    ref = lighting_arrays._from_source(lighting_arrays._world_source(ref_world, []), "cells", 64)
    for n in ([1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1]):
        e = np.sum(cells.radiance * (cells.solid * np.maximum(cells.dirs @ n, 0))[:, None], 0)
        e_ref = np.sum(ref.radiance * (ref.solid * np.maximum(ref.dirs @ n, 0))[:, None], 0)
        assert np.allclose(e, e_ref, rtol=0.03), (n, e, e_ref)


def _courtyard_world():
    demo_module().add_world(1.0)


@pytest.mark.skipif(not embree_status()[0], reason="embreex missing")
@pytest.mark.parametrize("scene_name", [
    "demo_room",
    # the raw holodeck has wall vertices right behind its door's trim plate (7 mm in front of them): rounding after
    # the motion flipped some of their rays between hitting the plate and passing it (DC 0 <-> 0.62 at (50, 186.7,
    # 50) cm) and the large triangles spread it (1.47% at 1024 rays); as contact sides they are refitted to their
    # edges' visible parts (bake/two_sided.py): 0.77% (seed vs seed 0.28%)
    "holodeck",
])
def test_rigid_motion_invariance(scene_name):
    if scene_name == "demo_room":
        demo_room()
        T = rigid_matrix()
    else:
        shared_scene("holodeck")
        _courtyard_world()
        T = rigid_matrix(offset=(130.0, -70.0, 40.0))      # the holodeck is in centimetres
    bake_scene(rays=RIGID_RAYS)
    before, _ = render()
    move_scene(T)
    bake_scene(rays=RIGID_RAYS)
    after, report = render()
    assert not [w for w in report.warnings if "mapping" in w], report.warnings
    # control: the scene moved but the world not turned with it
    world = bpy.context.scene.world
    mapping = next(n for n in world.node_tree.nodes if n.type == "MAPPING")
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, 0.0)
    bpy.context.view_layer.update()
    unturned, _ = render()
    d, d_control = rel_diff(before, after), rel_diff(before, unturned)
    print("%s: rigid motion %.4f; world not turned %.4f" % (scene_name, d, d_control))
    assert d < LIMIT, d
    assert d_control > LIMIT, d_control
