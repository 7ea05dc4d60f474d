"""The GPU tile cull on curved receivers (``glsl/tile_cull.glsl``: receiver layers, sphere groups tested against
each pixel's tangent plane): a ball among far spheres in every direction, the culled frame against every sphere
at every pixel (the exact path the offscreen render and the CPU reference agree on)."""
import bpy
import numpy as np
import pytest

from helpers import make_mesh_object, require_gpu
from shlight_addon.blender import compat, gpu_frame
from test_viewport_handler import draw_view, grid_floor
from test_viewport_tiles import _look_at

SIZE = 128


def _ball(radius, n_lon=48, n_lat=24):
    """``(vertices, triangles)`` of a UV sphere at the origin."""
    th = np.linspace(0.0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    v = radius * np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    v = np.concatenate([v, [[0, 0, radius], [0, 0, -radius]]])
    top, bottom = len(v) - 2, len(v) - 1
    tris = []
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            c, d = a + n_lon, b + n_lon
            tris += [(a, c, d), (a, d, b)]
    for j in range(n_lon):
        tris.append((top, (j + 1) % n_lon, j))
        k = (n_lat - 2) * n_lon
        tris.append((bottom, k + j, k + (j + 1) % n_lon))
    return v, np.array(tris)


def _scene(light_model):
    """A 1 m ball standing 1.5 m above a floor, 60 spheres (0.12 m) on a 4.5 m shell around it in every
    direction (no receiver's own), a sun straight down and the 0.05 grey world, order 4."""
    scene = bpy.context.scene
    make_mesh_object("Ball", *_ball(1.0)).location.z = 1.5
    v, t = grid_floor(32, 7.0)
    make_mesh_object("Floor", v, t)
    for ob in (scene.objects["Ball"], scene.objects["Floor"]):
        ob.shlight.role = "STATIC"
    rng = np.random.default_rng(7)
    d = rng.normal(size=(60, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for i, c in enumerate(4.5 * d + [0.0, 0.0, 1.5]):
        e = bpy.data.objects.new("Sphere.%02d" % i, None)
        scene.collection.objects.link(e)
        e.empty_display_type = "SPHERE"
        e.empty_display_size = 0.12
        e.shlight.kind = "BLOCKER"
        e.location = c
    sun = bpy.data.lights.new("Sun", "SUN")
    sun.energy, sun.angle = 3.0, np.radians(30.0)
    scene.collection.objects.link(bpy.data.objects.new("Sun", sun))
    scene.world = compat.new_world("World")
    scene.shlight.order = 4
    scene.shlight.light_model = light_model
    return scene


@pytest.mark.parametrize("light_model", ["CAPS", "SH"])
def test_ball_among_far_spheres_groups_them_and_matches_unculled(blank, light_model):
    """The ball's tiles have normal cones up to a hemisphere wide: far spheres there are folded where they are
    above every tangent plane of the tile and grouped otherwise (each group's cone tested against the pixel's
    plane). The culled frame is within 1% of the unoccluded value of every sphere at every pixel, the spheres
    shadow the ball, its pixels use groups and list fewer spheres than the frame has."""
    require_gpu()
    scene = _scene(light_model)
    view, proj = _look_at((0.0, -3.2, 1.5), (0.0, 0.0, 1.5), fov=np.radians(60.0))
    culled, rep = draw_view(scene, view, proj, SIZE)
    listed, groups = rep.tile_lists.pixel_list_lengths()
    full, _ = draw_view(scene, view, proj, SIZE, gpu_frame.FrameOptions("NONE"))
    for b in [o for o in scene.objects if o.shlight.kind == "BLOCKER"]:
        b.shlight.blocker_enabled = False
    open_sky, _ = draw_view(scene, view, proj, SIZE, gpu_frame.FrameOptions("NONE"))
    covered = open_sky[..., 3] > 0.5
    assert covered.mean() > 0.3
    rel = np.abs(culled[..., 1] - full[..., 1])[covered] / open_sky[..., 1][covered]
    shadow = 1.0 - full[..., 1][covered] / open_sky[..., 1][covered]
    print("ball among far spheres (%s): max %.3f%%, shadow up to %.3f, %.1f listed and %.2f groups per pixel "
          "(%d spheres)" % (light_model, 100 * rel.max(), shadow.max(), listed[covered].mean(),
                            groups[covered].mean(), rep.spheres))
    assert shadow.max() > 0.01
    assert rel.max() < 0.01
    assert (groups[covered] > 0).mean() > 0.1
    assert listed[covered].mean() < 0.5 * rep.spheres
