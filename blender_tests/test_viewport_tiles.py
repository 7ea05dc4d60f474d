"""GPU tile culling (``shading/tile_cull.py``, ``blender/gpu_cull.py``): the culled picture against the unculled
one (every sphere at every pixel), and the cone test against brute-force rays."""
import bpy
import numpy as np
import pytest

from helpers import require_gpu
from shlight_addon.blender import draw
from shlight_addon.shading import tile_cull
from test_viewport_handler import crowd_scene

SIZE = 256


def _crowd(light_model, lamp):
    g = np.array([-3.0, 0.0, 3.0])
    gx, gy = np.meshgrid(g, g)
    crowd_scene(np.stack([gx.ravel(), gy.ravel()], 1), 48, 4.5)
    scene = bpy.context.scene
    scene.shlight.light_model = light_model
    if lamp:
        pl = bpy.data.lights.new("Lamp", "POINT")
        pl.energy, pl.shadow_soft_size = 400.0, 0.15
        ob = bpy.data.objects.new("Lamp", pl)
        ob.location = (1.5, 1.4, 1.2)
        scene.collection.objects.link(ob)
    scene.frame_set(9)
    return scene


def _look_at(eye, target, fov=np.radians(50.0), near=0.1, far=60.0):
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, [0.0, 0.0, 1.0])
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = s, u, -f
    view[:3, 3] = -view[:3, :3] @ eye
    t = 1.0 / np.tan(fov / 2)
    proj = np.zeros((4, 4))
    proj[0, 0] = proj[1, 1] = t
    proj[2, 2] = -(far + near) / (far - near)
    proj[2, 3] = -2 * far * near / (far - near)
    proj[3, 2] = -1.0
    return view, proj


def _render(scene, view, proj, culling):
    dg = bpy.context.evaluated_depsgraph_get()
    settings = draw.DrawSettings.from_scene(scene)
    settings.culling = culling
    rgba, _depth, report = draw.render_offscreen(dg, view, proj, SIZE, SIZE, settings)
    return rgba, report


@pytest.mark.parametrize("light_model, lamp", [("CAPS", False), ("SH", False), ("CAPS", True), ("SH", True)])
def test_tile_culled_crowd_matches_unculled_within_one_percent(blank, light_model, lamp):
    """3 x 3 walkers (144 spheres) on a 9 m floor in perspective: the GPU tile cull's frame (lists per 16 px
    tile, far spheres folded per tile) against every sphere at every pixel, < 1% of the unoccluded value at
    every covered pixel, while a tile lists far fewer spheres than the frame has."""
    require_gpu()
    scene = _crowd(light_model, lamp)
    view, proj = _look_at((6.0, -7.0, 6.5), (0.0, 0.0, 0.0))
    culled, report = _render(scene, view, proj, "TILES")
    counts, suns, _idx = report.tile_lists.read_lists()
    full, _ = _render(scene, view, proj, "NONE")
    for b in [o for o in scene.objects if o.shlight.kind == "BLOCKER"]:
        b.shlight.blocker_enabled = False
    open_sky, _ = _render(scene, view, proj, "NONE")
    covered = open_sky[..., 3] > 0.5
    assert covered.mean() > 0.5
    rel = np.abs(culled[..., 1] - full[..., 1])[covered] / open_sky[..., 1][covered]
    shadowed = full[..., 1][covered] < 0.9 * open_sky[..., 1][covered]
    live = counts[counts > 0]
    print("tile cull (%s%s): max %.3f%% mean %.4f%%, spheres per tile %.1f (median %d, max %d) of %d, sun "
          "spheres %.1f" % (light_model, " + lamp" if lamp else "", 100 * rel.max(), 100 * rel.mean(), live.mean(),
                            np.median(live), live.max(), report.spheres, suns[counts > 0].mean()))
    assert shadowed.mean() > 0.02
    assert rel.max() < 0.01
    assert np.median(live) < 0.5 * report.spheres      # it culls: most tiles list fewer than half


def test_cone_meets_contains_every_ray_that_hits():
    """Rays from random points of a ball within a cone of directions: every sphere one of them hits is
    reported (conservative), and spheres far off the cone are not."""
    rng = np.random.default_rng(3)
    for half in (np.radians(0.5), np.radians(15.0), np.radians(40.0)):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        rho = 0.3
        centres = rng.uniform(-4, 4, size=(400, 3))
        radii = rng.uniform(0.05, 0.4, size=400)
        meets = tile_cull.cone_meets(centres, radii, rho, d, half)
        # brute force: points in the ball, directions in the cone, ray-sphere hits
        p = rng.normal(size=(3000, 3))
        p *= (rho * rng.uniform(0, 1, 3000) ** (1 / 3) / np.linalg.norm(p, axis=1))[:, None]
        w = rng.normal(size=(3000, 3))
        w -= (w @ d)[:, None] * d
        w /= np.linalg.norm(w, axis=1)[:, None]
        ang = np.arccos(1 - rng.uniform(0, 1, 3000) * (1 - np.cos(half)))
        w = np.cos(ang)[:, None] * d + np.sin(ang)[:, None] * w
        oc = centres[None] - p[:, None]                        # (R, S, 3)
        t = np.maximum(np.einsum("rsk,rk->rs", oc, w), 0.0)
        dist = np.linalg.norm(oc - t[..., None] * w[:, None], axis=2)
        hit = np.any(dist <= radii[None], axis=0)
        assert np.all(meets[hit]), half
        assert hit.any() and (~meets).sum() > 0.3 * len(meets)
