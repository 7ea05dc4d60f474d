"""GPU tile culling (``shading/tile_cull.py``, ``blender/gpu_cull.py``): the culled picture against the unculled
one (every sphere at every pixel), and the cone test against brute-force rays."""
import bpy
import numpy as np
import pytest

from helpers import require_gpu
from shlight_addon.blender import draw, offscreen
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
    rgba, _depth, report = offscreen.render_offscreen(dg, view, proj, SIZE, SIZE, settings)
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


def test_glsl_files_are_shipped():
    """The GLSL the shaders load lives in ``shading/glsl/`` and no ``paths_exclude_pattern`` of the manifest
    leaves it out of the extension build (the zip test checks the built zip where the wheels are at hand)."""
    import fnmatch
    import os
    import re
    import tomllib
    from helpers import ROOT
    from shlight_addon.shading import glsl_files
    names = glsl_files.names()
    assert {"tile_cull.glsl", "tile_lists.glsl", "draw_vertex.glsl", "draw_fragment.glsl", "draw_surface.glsl",
            "cap_overlap.glsl", "plain_fragment.glsl", "depth_fragment.glsl"} <= set(names)
    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as fh:
        patterns = tomllib.load(fh)["build"]["paths_exclude_pattern"]
    for n in names:
        rel = "shlight_addon/shading/glsl/" + n
        assert not any(fnmatch.fnmatch(rel, p.strip("/")) or fnmatch.fnmatch(n, p) or p.strip("/") in rel.split("/")
                       for p in patterns), (n, patterns)
        assert re.search(r"\b(void|float|int|bool|vec[234])\s+\w+\s*\(", glsl_files.source(n)), n   # a function


def test_viewport_frame_reports_the_gpu_cull_in_the_panel(blank):
    """The handler's frame (``viewport.draw_view``: ``gpu_frame.draw_frame``) and the Viewport box's line about it: the spheres and that
    they were culled on the GPU; a bad culling option is refused with a plain message."""
    import types
    import gpu
    from shlight_addon.blender import gpu_frame, viewport
    from test_viewport_handler import _walker_scene
    require_gpu()
    _walker_scene()
    scene = bpy.context.scene
    scene.frame_set(5)
    view, proj = _look_at((0.0, -5.0, 4.0), (0.0, 0.0, 0.5))
    off = gpu.types.GPUOffScreen(64, 64, format="RGBA32F")
    try:
        with off.bind():
            gpu.state.active_framebuffer_get().clear(color=(0, 0, 0, 0), depth=1.0)
            rep = viewport.draw_view(scene, bpy.context.evaluated_depsgraph_get(), view, proj)
            with pytest.raises(ValueError, match="culling must be"):
                gpu_frame.draw_frame(scene, bpy.context.evaluated_depsgraph_get(), view, proj,
                                     gpu_frame.FrameOptions("CLUSTERS"))
    finally:
        off.free()
    blockers = [o for o in scene.objects if o.shlight.kind == "BLOCKER"]
    assert rep.culling == "TILES" and rep.spheres == len(blockers) and rep.objects == 2
    last = viewport.last_frame()                         # what the draw handler keeps of its last frame
    assert (last.culling, last.spheres, last.draws, last.frame_ms) == (rep.culling, rep.spheres, rep.draws, rep.frame_ms)
    scene.shlight.viewport_enabled = True
    ctx = types.SimpleNamespace(scene=scene, view_layer=bpy.context.view_layer, space_data=None)
    text = [t for _i, t in viewport.status_lines(ctx)]
    assert any(t.startswith("Last frame: %d spheres, culled on the GPU per 16 px tile" % len(blockers)) for t in text)


def test_off_screen_receivers_are_left_out_and_the_frame_is_the_same(blank):
    """Three walkers on a floor, top view of the floor around the first two: the third walker's body is
    outside the view, so the tile-culled frame leaves it out (not read or drawn) and is the frame drawn with
    that body hidden (its spheres cast in both); the bounds test against projected bounding boxes."""
    require_gpu()
    from shlight_addon.blender import draw as draw_mod, offscreen
    crowd_scene([(0.0, 0.0), (3.0, 0.0), (0.0, -9.0)], 32, 4.0)
    scene = bpy.context.scene
    scene.frame_set(5)
    view = np.eye(4)
    view[2, 3] = -10.0                                   # orthographic, looking down from z = 10
    proj = np.diag([1 / 4.0, 1 / 4.0, -2.0 / 19.9, 1.0])
    proj[2, 3] = -(20.0 + 0.1) / 19.9
    vp = proj @ view
    bodies = sorted((o for o in scene.objects if o.type == "MESH" and o.shlight.role == "DYNAMIC"),
                    key=lambda o: o.name)
    dg = bpy.context.evaluated_depsgraph_get()
    far = [b for b in bodies if draw_mod.outside_view(b.evaluated_get(dg), vp)]
    assert len(far) == 1
    ev = far[0].evaluated_get(dg)
    m = np.array(ev.matrix_world)
    corners = np.array([tuple(c) for c in ev.bound_box]) @ m[:3, :3].T + m[:3, 3]
    assert corners[:, 1].max() < -4.0                    # really beyond the view's lower edge
    with_far, rep = _render(scene, view, proj, "TILES")
    far[0].hide_viewport = True
    hidden, rep_h = _render(scene, view, proj, "TILES")
    assert rep.off_screen == 1 and rep_h.off_screen == 0 and rep.objects == rep_h.objects
    assert np.array_equal(with_far, hidden)
