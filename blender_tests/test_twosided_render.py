"""Two-sided PRT through the draw module (the one the viewport and the offscreen render use): surfaces seen
from behind, flipped windings, Backface Culling.

References: the closed form of an open hemisphere under a uniform world (a white surface shows exactly the
world's radiance C; under the SH light model the order-4 integral of a hemisphere indicator against the
clamped cosine is exact), and invariance (the same frame before and after a change that must not change it).
"""
import bpy
import numpy as np
import pytest

from helpers import require_gpu, select_only
from scene_fixtures_twosided import (box_mesh, flip_random_half, grey_material, grid_mesh, look_at_camera,
                                     set_flat, uniform_world)
from shlight_addon.bake.ray_engine import embree_status
from shlight_addon.blender import draw, offscreen

pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex not available")
C = 0.2


def render(scene, w=48, h=36, model="SH"):
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, w, h)
    rgba, depth, report = offscreen.render_offscreen(dg, view, proj, w, h, draw.DrawSettings(4, "HDE", "SHADED", model))
    return rgba[..., :3].astype(np.float64), depth, report


def bake(*objs, rays=64):
    select_only(objs)
    assert bpy.ops.shlight.bake_visibility(order=4, rays=rays) == {"FINISHED"}


@pytest.mark.parametrize("model", ["SH", "CAPS"])
def test_plane_facing_down_seen_from_above_shows_the_sky(blank, model):
    """A single-sided floor whose faces point down, seen from above under a uniform sky of radiance C: every
    pixel is albedo x C, as for the floor facing up (the one-sided bake gave the upper side no visibility:
    black)."""
    require_gpu()
    scene = blank
    uniform_world(scene, C)
    scene.shlight.light_model = model
    plane = grid_mesh("Down", 6, 4.0, down=True)
    plane.shlight.role = "STATIC"
    grey_material(plane, 1.0)
    look_at_camera(scene, (0.3, -1.2, 2.5), (0, 0, 0))
    bake(plane, rays=2048)  # (the band-1..3 coefficients of the open hemisphere are ray estimates)
    rgba, depth, report = render(scene, model=model)
    on = depth < 1
    assert on.mean() > 0.9 and report.objects == 1
    tol = 0.01 if model == "SH" else 0.03   # the cap model sharpens V_s at the world cells
    np.testing.assert_allclose(rgba[on], C, rtol=tol)


def _small_room():
    """A floor with a box on it and a wall beside it, all Static, flat shaded, under a sky and a sun."""
    floor = grid_mesh("Floor", 13, 4.0)
    box = box_mesh("Box", (-0.4, -0.3, 0.0), (0.4, 0.5, 0.7))
    wall = grid_mesh("Wall", 7, 3.0)
    wall.rotation_euler = (np.pi / 2, 0, 0)
    wall.location = (0, 1.4, 1.5)
    bpy.context.view_layer.update()
    for o in (floor, box, wall):
        o.shlight.role = "STATIC"
        grey_material(o, 0.8)
        set_flat(o)
    return [floor, box, wall]


def _sun(scene, strength=3.0):
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = strength
    sun.data.angle = np.radians(10)
    sun.rotation_euler = (np.radians(40), 0, np.radians(30))
    scene.collection.objects.link(sun)
    return sun


def _mean_rel_diff(a, b, on):
    return float(np.abs(a - b)[on].mean() / a[on].mean())


@pytest.mark.parametrize("model", ["CAPS", "SH"])
def test_flipping_half_the_faces_does_not_change_the_frame(blank, model):
    """Invariance test 1 (small scene): a random half of every Static mesh's faces flipped, re-baked: the frame
    differs by < 1% of the mean pixel (the one-sided bake left the flipped faces unlit or black)."""
    require_gpu()
    scene = blank
    uniform_world(scene, C)
    _sun(scene)
    scene.shlight.light_model = model
    objs = _small_room()
    look_at_camera(scene, (2.6, -3.2, 2.4), (0, 0.3, 0.4))
    bake(*objs)
    before, depth, _ = render(scene, model=model)
    for i, o in enumerate(objs):
        flip_random_half(o, seed=10 + i)
    bake(*objs)
    after, depth2, _ = render(scene, model=model)
    on = (depth < 1) & (depth2 < 1)
    assert on.mean() > 0.6
    assert _mean_rel_diff(before, after, on) < 0.01


def test_backface_culling_on_a_closed_mesh_does_not_change_the_frame(blank):
    """Invariance test 6: Backface Culling on the box's material (a closed mesh: its back faces are never
    seen) leaves the frame as it was."""
    require_gpu()
    scene = blank
    uniform_world(scene, C)
    _sun(scene)
    objs = _small_room()
    look_at_camera(scene, (2.6, -3.2, 2.4), (0, 0.3, 0.4))
    bake(*objs)
    before, depth, _ = render(scene, model="CAPS")
    objs[1].active_material.use_backface_culling = True
    after, depth2, _ = render(scene, model="CAPS")
    on = (depth < 1) & (depth2 < 1)
    assert (depth == depth2).mean() > 0.999
    assert _mean_rel_diff(before, after, on) < 0.01


def test_backface_culling_keeps_one_side(blank):
    """A plane with Backface Culling seen from behind is not drawn (as in Blender); without it, it is."""
    require_gpu()
    scene = blank
    uniform_world(scene, C)
    plane = grid_mesh("Down", 4, 4.0, down=True)
    plane.shlight.role = "STATIC"
    grey_material(plane, 1.0, backface_culling=True)
    look_at_camera(scene, (0.0, -0.5, 2.5), (0, 0, 0))
    bake(plane)
    _, depth, _ = render(scene)
    assert (depth < 1).mean() == 0.0
    plane.active_material.use_backface_culling = False
    _, depth, _ = render(scene)
    assert (depth < 1).mean() > 0.9


def test_rotated_receiver_picks_its_side_in_object_space(blank):
    """The same world geometry (a floor under a box hovering above it) made two ways: the floor built facing up,
    and built facing down and turned 180 degrees about X (so facing up again). Scene bakes trace in world
    space; the stored axes are object-space and the draw compares them with the object-space winding, so
    both frames are the same (comparing world axes with object-space faces would pick the floor's open
    lower side for the turned one)."""
    require_gpu()
    scene = blank
    uniform_world(scene, C)
    look_at_camera(scene, (1.6, -2.2, 2.2), (0, 0, 0))
    box = box_mesh("Box", (-0.8, -0.8, 0.4), (0.8, 0.8, 0.6))
    box.shlight.role = "STATIC"
    grey_material(box, 0.8)
    frames = []
    for turned in (False, True):
        floor = grid_mesh("Floor", 9, 4.0, down=turned)
        if turned:
            floor.rotation_euler = (np.pi, 0, 0)
            bpy.context.view_layer.update()
        floor.shlight.role = "STATIC"
        grey_material(floor, 0.8)
        set_flat(floor)
        bake(floor, box, rays=128)
        frames.append(render(scene, model="CAPS"))
        bpy.data.objects.remove(floor)
    (a, da, _), (b, db, _) = frames
    on = (da < 1) & (db < 1)
    assert on.mean() > 0.5
    assert _mean_rel_diff(a, b, on) < 0.01
