"""``make demo`` in small: the whole demo pipeline (docs/examples/demo.py) at low settings, and its GIF writer.

The pipeline test runs ``demo.main`` in this process with 5 frames (0, 12, ..., 48) at 192 x 108, few rays,
8 spheres and a tiny Cycles reference, then checks what it wrote against facts that do not come from the
demo's own report: the saved .blend (room vertex count, volume resolution, bone-parented spheres), the PNGs
(size, frames differ), the GIF and the MP4 (read back by Blender's FFmpeg reader: frame count, size, their
first frames against the first PNG), the saved engine settings, and the walker's shadow: the SH
render with the spheres on minus the render with them off, on the floor, unprojected to world space, must
sit next to the walker and travel with it along +X by the scene's walk distance.
"""
import json
import math
import os
import sys

import bpy
import numpy as np

from helpers import ROOT, require_gpu

EXAMPLES = os.path.join(ROOT, "docs", "examples")
if EXAMPLES not in sys.path:
    sys.path.insert(0, EXAMPLES)

FAST = ["--frames", "0", "48", "--frame-step", "12", "--size", "192", "108", "--prt-rays", "32",
        "--probe-rays", "32", "--probe-spacing", "0.3", "--spheres", "8",
        "--reference-size", "64", "36", "--reference-samples", "4"]


def _load_rgba(path):
    img = bpy.data.images.load(str(path), check_existing=False)
    w, h = img.size
    px = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    return px.reshape(h, w, 4)


def _movie(path):
    """(frame count, (w, h), first frame (H, W, 3) top-down) of a movie or GIF through Blender's FFmpeg reader."""
    img = bpy.data.images.load(str(path), check_existing=False)
    try:
        assert img.source == "MOVIE"
        w, h = img.size
        px = np.empty(w * h * 4, np.float32)
        img.pixels.foreach_get(px)
        return img.frame_duration, (w, h), px.reshape(h, w, 4)[::-1, :, :3]
    finally:
        bpy.data.images.remove(img)


def _world_points(depth, view, proj):
    """World positions (H, W, 3) of an OpenGL depth buffer (window depth in [0, 1], rows bottom-up)."""
    h, w = depth.shape
    gx, gy = np.meshgrid((np.arange(w) + 0.5) / w * 2 - 1, (np.arange(h) + 0.5) / h * 2 - 1)
    ndc = np.stack([gx, gy, depth * 2 - 1, np.ones_like(gx)], -1).reshape(-1, 4)
    p = ndc @ np.linalg.inv(proj @ view).T
    return (p[:, :3] / p[:, 3:]).reshape(h, w, 3)


def _shadow_centroid(scene, room, walker, spheres, w, h):
    """World XY centroid of the floor pixels the walker's spheres darken (SH render on minus off)."""
    from demo_reference import first_hit_owner
    from shlight_addon.blender import draw, offscreen
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, w, h)
    settings = draw.DrawSettings(4, "HDE", "SHADED")
    renders = []
    for on in (True, False):
        for s in spheres:
            s.shlight.blocker_enabled = on
        dg = bpy.context.evaluated_depsgraph_get()
        rgba, depth, _ = offscreen.render_offscreen(dg, view, proj, w, h, settings)
        renders.append((rgba, depth))
    for s in spheres:
        s.shlight.blocker_enabled = True
    (on_rgba, depth), (off_rgba, _) = renders
    own = first_hit_owner([room, walker], view, proj, w, h)
    pts = _world_points(depth, view, proj)
    darker = (off_rgba[..., :3] - on_rgba[..., :3]).mean(-1)
    floor = (own == 0) & (depth < 1.0) & (np.abs(pts[..., 2]) < 0.02)
    mask = floor & (darker > 0.1 * darker[floor].max())
    assert mask.sum() > 10, "no shadow of the walker on the floor"
    wts = darker[mask]
    return (pts[..., :2][mask] * wts[:, None]).sum(0) / wts.sum(), int(mask.sum())


def test_demo_fast_pipeline(blank, tmp_path):
    require_gpu()
    import demo
    from demo_scene import WALK_DISTANCE
    out = tmp_path / "out"
    assert demo.main(["demo.py", "--out", str(out)] + FAST) == 0
    d = out / "demo"
    frames = [0, 12, 24, 36, 48]
    pngs = [d / ("frame_%04d.png" % f) for f in frames]
    assert all(p.exists() for p in pngs)
    imgs = [_load_rgba(p) for p in pngs]
    assert all(i.shape == (108, 192, 4) for i in imgs)
    assert all(np.abs(a - b).max() > 0.05 for a, b in zip(imgs, imgs[1:]))  # frames differ
    assert all(0.05 < np.median(i[..., :3]) < 0.95 for i in imgs)  # neither black nor blown out
    assert all((i[..., 3] > 0.99).all() for i in imgs)  # the sky is drawn behind the room

    n, size, first = _movie(d / "walk.gif")
    assert n == 5 and size == (96, 54)
    png0 = imgs[0][::-1, :, :3].reshape(54, 2, 96, 2, 3).mean(axis=(1, 3))      # the GIF is half size
    assert np.abs(first - png0).mean() < 0.03                                      # (palette, box filter)
    clip = bpy.data.movieclips.load(str(d / "walk.mp4"))
    assert clip.frame_duration == 5 and tuple(clip.size) == (192, 108)
    bpy.data.movieclips.remove(clip)
    n, size, first = _movie(d / "walk.mp4")             # made from the PNGs: no second view transform
    assert n == 5 and size == (192, 108)
    mp4_err = np.abs(first - imgs[0][::-1, :, :3]).mean()
    print("walk.mp4 first frame vs frame_0000.png: mean abs %.4f" % mp4_err)
    assert mp4_err < 0.015, mp4_err   # H.264 here 0.0074; a second view transform (AgX) adds 0.023 at 960 x 540
    sheet = _load_rgba(d / "contact_sheet.png")
    assert sheet.shape[:2] == (2 * 108 + 3 * 6, 3 * 192 + 4 * 6)

    rep = json.loads((d / "report.json").read_text())
    bpy.ops.wm.open_mainfile(filepath=str(out / "demo.blend"))
    scene = bpy.context.scene
    room, walker = bpy.data.objects["Holodeck"], bpy.data.objects["Cesium_Man"]
    from shlight_addon.blender import ops_volume, prt_storage
    prt = rep["prt"]
    # the room as it comes (2,085 vertices); its bake on a refined copy of it
    copy = room.data.shl_refined
    assert len(room.data.vertices) == rep["room_vertices_original"] == 2085
    assert copy is not None and prt["vertices"] == len(copy.vertices) == rep["room_vertices"] > 2085
    # both sides of every baked point (the copy's vertices and the refinement's tested midpoints): its 2 x 32
    # pool directions split by the axis, plus one hemisphere of 32 per edge sample point of the buried and
    # contact sides' fit (two_sided FIT)
    meta = prt_storage.read_meta(copy)
    baked, fit_points = int(meta["baked_points"]), int(meta["fit_points"])
    assert baked >= prt["vertices"]
    assert prt["rays"] == 32 and 0.99 * baked * 64 <= prt["rays_traced"] <= 1.01 * (baked * 64 + fit_points * 32)
    assert prt_storage.bake_status(room, 4)[0]
    vol = next(o for o in scene.objects if o.shlight.kind == "VOLUME")
    assert rep["volume"]["resolution"] == ops_volume.volume_resolution(vol).tolist()
    assert rep["volume"]["probes"] == int(np.prod(rep["volume"]["resolution"]))
    spheres = [o for o in scene.objects if o.shlight.kind == "BLOCKER"]
    assert len(spheres) == 8 == rep["spheres"]["count"] == rep["spheres"]["bone_parented"]
    assert all(s.parent_type == "BONE" for s in spheres)
    for key in ("outside_volume", "mean_protrusion", "max_protrusion"):
        assert math.isfinite(rep["spheres"][key]) and rep["spheres"][key] >= 0
    for section, key in (("prt", "rays_per_second"), ("volume", "rays_per_second"), ("prt", "bake_seconds"),
                         ("volume", "bake_seconds"), ("spheres", "fit_seconds")):
        assert math.isfinite(rep[section][key]) and rep[section][key] > 0, (section, key)
    assert scene.render.engine == "SHLIGHT" and rep["render"]["engine"] == "SHLIGHT"
    assert rep["mp4"]["frames"] == 5
    r = rep["render"]
    assert r["frames"] == 5 and len(r["frame_seconds"]) == 5 and all(t > 0 for t in r["frame_seconds"])
    assert sum(r["frame_seconds"]) <= rep["timings_s"]["render"] + 1e-6
    assert rep["order"] == r["order"] == 4 and not r["warnings"]
    acc = rep["accuracy"]
    assert 0.0 < acc["mae_rel"] < 1.0 and acc["pixels"] > 0.3 * 64 * 36 and acc["frame"] == 24
    steps = sum(v for k, v in rep["timings_s"].items() if k != "total")
    assert steps <= rep["timings_s"]["total"] + 1e-6

    # the walker's shadow lies beside it on the floor and moves with it
    root = bpy.data.objects["Walker"]
    cents = {}
    for f in (0, 48):
        scene.frame_set(f)
        c, n = _shadow_centroid(scene, room, walker, spheres, 192, 108)
        root_xy = np.array(root.matrix_world.translation[:2])
        assert np.linalg.norm(c - root_xy) < 1.0, (f, c, root_xy, n)
        cents[f] = c
    moved = cents[48] - cents[0]
    assert abs(moved[0] - WALK_DISTANCE) < 0.4 and abs(moved[1]) < 0.3, moved


def test_room_darkens_the_walker_through_the_volume(blank, tmp_path):
    """"A darker walker where the room occludes the sky": the walker (Dynamic) gets its static visibility
    from the SH volume. Removing the volume must brighten exactly the walker's pixels (the Static room ignores
    volumes), and by a clear margin, because seen from the walker's chest most of the sky is occluded by the
    room — checked independently by casting rays against the room with Embree."""
    require_gpu()
    import demo
    from demo_reference import first_hit_owner
    from shlight_addon.bake.ray_engine import RayScene
    from shlight_addon.blender import draw, offscreen
    from shlight_addon.blender.scene_arrays import evaluated_mesh_arrays
    from shlight_addon.sh.sampling import fibonacci_sphere
    out = tmp_path / "out"
    fast = FAST + ["--frames", "24", "24", "--frame-step", "1", "--reference-samples", "0"]
    assert demo.main(["demo.py", "--out", str(out)] + fast) == 0
    bpy.ops.wm.open_mainfile(filepath=str(out / "demo.blend"))
    scene = bpy.context.scene
    scene.frame_set(24)
    room, walker = bpy.data.objects["Holodeck"], bpy.data.objects["Cesium_Man"]
    dg = bpy.context.evaluated_depsgraph_get()
    # independent premise: from the walker's chest, the room hides most of the upper hemisphere
    wa = evaluated_mesh_arrays(walker, dg, "WORLD")
    chest = np.array([wa.vertices[:, 0].mean(), wa.vertices[:, 1].mean(),
                      wa.vertices[:, 2].min() + 0.6 * np.ptp(wa.vertices[:, 2])])
    ra = evaluated_mesh_arrays(room, dg, "WORLD")
    dirs = fibonacci_sphere(4000)
    up = dirs[dirs[:, 2] > 0]
    escapes = ~RayScene(ra.vertices, ra.triangles).occluded(np.tile(chest, (len(up), 1)), up)
    print("sky escape fraction at the walker's chest: %.3f" % escapes.mean())
    assert escapes.mean() < 0.6, escapes.mean()

    w, h = 192, 108
    view, proj = offscreen.camera_matrices(scene, dg, w, h)
    settings = draw.DrawSettings(4, "HDE", "SHADED")
    with_volume, depth, _ = offscreen.render_offscreen(dg, view, proj, w, h, settings)
    vol = next(o for o in scene.objects if o.shlight.kind == "VOLUME")
    bpy.data.objects.remove(vol)
    draw.clear_caches()
    dg = bpy.context.evaluated_depsgraph_get()
    without, _, _ = offscreen.render_offscreen(dg, view, proj, w, h, settings)
    own = first_hit_owner([room, walker], view, proj, w, h)
    walker_px = (own == 1) & (depth < 1.0)
    assert walker_px.sum() > 50
    lum_with = with_volume[..., :3].mean(-1)
    lum_without = without[..., :3].mean(-1)
    # room pixels: untouched by the volume
    room_px = (own == 0) & (depth < 1.0)
    assert np.abs(lum_with[room_px] - lum_without[room_px]).max() < 1e-4
    # walker pixels: darker with the volume, clearly so on average
    ratio = lum_with[walker_px].sum() / lum_without[walker_px].sum()
    print("walker brightness with / without the volume: %.3f" % ratio)
    assert ratio < 0.85, ratio
