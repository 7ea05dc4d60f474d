"""The walker in the room (docs/examples/demo_scene.py) against Cycles, direct light only.

Pipeline (all through the add-on's operators, as a user would): build the demo scene, bake the room's
PRT (``bake_visibility``), add + bake an SH volume around the walker's path (``add_volume`` /
``bake_volume``), fit 24 spheres to the walker (``fit_spheres``). For the comparison every mesh gets one
white Diffuse BSDF (albedo 0.8), Cycles renders with max bounces 0 (same courtyard world, 20 degree
sun, warm point lamp), the spheres as real UV-sphere meshes hidden from the camera
(``visible_camera = False``) and the walker mesh not casting (``visible_shadow = False``); the
"end-to-end" variant swaps these (the real walker casts, no spheres). Metric: mean absolute error over
pixels both cover, relative to Cycles' mean pixel (``test_shading_cycles.compare``).
"""
import os
import sys

import bpy
import numpy as np

from helpers import demo_module, require_gpu, select_only
from shlight_addon.bake.ray_engine import embree_status
from test_shading_cycles import compare, render_cycles

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "docs", "examples"))
import demo_reference  # noqa: E402
from demo_reference import noise_floor, refine_mesh, white_diffuse  # noqa: E402,F401  (also used by benchmarks)
FRAME = 24                                      # mid-walk
PATH_BOX = ((1.85, -0.65, 0.0), (4.45, 0.65, 1.95))  # world box around the walker's path (m)


def prepare_demo(spheres=24, prt_rays=256, volume_spacing=0.15, volume_rays=256, frame=FRAME, max_edge=0.25):
    """Build and bake the demo scene in the open session; returns the ``build_demo_scene`` dict
    (plus ``volume``, the SH volume's name, and ``room_vertices`` after :func:`refine_mesh`)."""
    info = demo_module().build_demo_scene(progress=None)
    scene = bpy.context.scene
    room = bpy.data.objects[info["room"]]
    info["room_vertices"] = refine_mesh(room, max_edge)
    walker = bpy.data.objects[info["walker"]]
    select_only([room])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=prt_rays) == {"FINISHED"}
    select_only([walker])
    assert bpy.ops.shlight.add_volume() == {"FINISHED"}
    vol = bpy.context.view_layer.objects.active
    lo, hi = np.array(PATH_BOX[0]), np.array(PATH_BOX[1])
    vol.location, vol.scale = tuple((lo + hi) / 2), tuple((hi - lo) / 2)
    vol.shlight.volume_use_spacing = True
    vol.shlight.volume_spacing = volume_spacing
    bpy.context.view_layer.update()
    select_only([vol])
    assert bpy.ops.shlight.bake_volume(order=4, rays=volume_rays) == {"FINISHED"}
    scene.frame_set(frame)
    select_only([walker])
    assert bpy.ops.shlight.fit_spheres(count=spheres) == {"FINISHED"}
    scene.frame_set(frame)
    info["volume"] = vol.name
    return info


def setup_comparison(info, width=160, height=90):
    """``demo_reference.setup_comparison`` for the walker named in ``info``; returns the sphere meshes."""
    return demo_reference.setup_comparison(info["walker"], width, height)


def walker_pixels(info, width, height):
    """``(H, W) bool``: pixels whose camera ray first hits the walker mesh (Embree, bottom-up rows).

    Excluded from the spheres-variant metric: in Cycles the walker sits *inside* its sphere meshes and is
    black, while shlight skips a receiver's own spheres (the table's "log blockers" do not self-shadow).
    """
    from shlight_addon.blender import draw, offscreen
    from test_shading_gpu import camera_hits
    scene = bpy.context.scene
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, width, height)
    hits = camera_hits([bpy.data.objects[info["room"]], bpy.data.objects[info["walker"]]], view, proj,
                       width, height)
    out = np.zeros(width * height, bool)
    out[hits["pix"][hits["own"] == 1]] = True
    return out.reshape(height, width)


def mae_rel(scene, cycles_rgba, order=4, exclude=None, exp_method="HDE", light_model=None):
    """(MAE / mean Cycles pixel, mean, pixel count) over pixels both cover, minus ``exclude`` (H, W);
    ``light_model`` default: the scene's."""
    from shlight_addon.blender import draw, offscreen
    dg = bpy.context.evaluated_depsgraph_get()
    w, h = scene.render.resolution_x, scene.render.resolution_y
    view, proj = offscreen.camera_matrices(scene, dg, w, h)
    st = draw.DrawSettings(order, exp_method, "SHADED", light_model or scene.shlight.light_model)
    ours, depth, _ = offscreen.render_offscreen(dg, view, proj, w, h, st)
    mask = (depth < 1.0) & (cycles_rgba[..., 3] > 0.999)
    if exclude is not None:
        mask &= ~exclude
    mean = float(cycles_rgba[..., :3][mask].mean())
    return float(np.abs(ours[..., :3] - cycles_rgba[..., :3])[mask].mean() / mean), mean, int(mask.sum())


def real_walker_casts(info, meshes, on=True):
    """End-to-end variant: the walker mesh casts in Cycles and the sphere meshes do not (``on``)."""
    bpy.data.objects[info["walker"]].visible_shadow = on
    for m in meshes:
        m.visible_shadow = not on


def test_demo_scene_against_cycles(blank, tmp_path):
    """Order 2..4 against Cycles on the walker in the room, both light models.

    With the cap model (default) the benchmark measures about 5.0% at order 4 against one 256-sample
    Cycles render and 4.7% against two (the issue's target is 5%); the SH light model 8.3%. At the 64
    samples used here Cycles' own noise adds to both. Asserted: the error falls with the order, the cap
    model beats the SH model by a clear margin on the same Cycles image, and order 4 stays under 7.5%
    (a regression guard above the noise; the benchmark reports the figures).
    """
    require_gpu()
    ok, why = embree_status()
    assert ok, why
    info = prepare_demo()
    meshes = setup_comparison(info)
    scene = bpy.context.scene
    assert len(meshes) == 24
    cyc = render_cycles(scene, str(tmp_path / "demo.exr"), samples=64, seed=0)
    own = walker_pixels(info, 160, 90)
    assert 20 < own.sum() < 0.1 * own.size
    mae = {o: mae_rel(scene, cyc, o, own, light_model="CAPS") for o in (2, 3, 4)}
    sh4 = mae_rel(scene, cyc, 4, own, light_model="SH")[0]
    print("demo vs Cycles 64 spp, order 2/3/4 caps: %.4f %.4f %.4f, order 4 SH model %.4f"
          % (mae[2][0], mae[3][0], mae[4][0], sh4))
    n, mean = mae[4][2], mae[4][1]
    assert n > 0.5 * 160 * 90 and mean > 0.05, (n, mean)
    assert mae[4][0] < mae[3][0] < mae[2][0], mae
    assert mae[4][0] < 0.8 * sh4, (mae[4][0], sh4)
    assert mae[4][0] < 0.075, mae
    render_plan_is_exact(scene)


def render_plan_is_exact(scene):
    """The exact tile lists (``DrawSettings.culling`` 'EXACT': per 16 px tile the spheres that may
    cover a cap sun first, nothing folded) draw the same image as every sphere at every pixel ('NONE'), under
    both light models, on the baked demo (PRT room, volume-sampled walker, 24 spheres, sun, lamp, HDR)."""
    from shlight_addon.blender import draw, offscreen
    dg = bpy.context.evaluated_depsgraph_get()
    w, h = scene.render.resolution_x, scene.render.resolution_y
    view, proj = offscreen.camera_matrices(scene, dg, w, h)
    for model in ("CAPS", "SH"):
        st = draw.DrawSettings(4, "HDE", "SHADED", model, culling="EXACT")
        listed, depth, rep = offscreen.render_offscreen(dg, view, proj, w, h, st)
        counts, suns, _idx = rep.tile_lists.read_lists()
        whole, _depth, _rep0 = offscreen.render_offscreen(dg, view, proj, w, h, draw.DrawSettings(
            4, "HDE", "SHADED", model, culling="NONE"))
        cov = depth < 1.0
        rel = np.abs(listed[..., :3] - whole[..., :3])[cov].max() / float(whole[..., :3][cov].max())
        print("exact tile lists (%s): %.1f spheres per tile, %.1f for the sun, max difference %.2e of the "
              "brightest pixel" % (model, counts[counts > 0].mean(), suns[counts > 0].mean(), rel))
        assert rel < 1e-5
        if model == "CAPS":                            # the sun loops test fewer spheres than the frame has
            assert suns[counts > 0].mean() < rep.spheres
