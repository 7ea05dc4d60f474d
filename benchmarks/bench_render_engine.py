"""What rendering through the SH Light engine costs on top of the draw module.

A floor with 8 moving sphere blockers under a sun and a constant world, 960 x 540, 6 frames:

* ``offscreen_s``: ``offscreen.render_offscreen`` per frame (the draw and the read-back alone);
* ``engine_png_s`` / ``engine_exr_s``: ``bpy.ops.render.render(animation=True)`` with the engine, per frame,
  writing PNG (colour managed) / OpenEXR (linear), world drawn behind: the draw, the world pass, the render
  result, Blender's colour management and writer;
* ``engine_draw_s``: the engine's own share of that (``render_engine.frame_stats``);
* ``visibility_pass_s``: per frame, the same PNG render with the Visibility pass on;
* ``movie_s``: per frame, H.264 in MPEG-4 through Blender's FFmpeg writer.

Run: ``.venv/bin/python benchmarks/bench_render_engine.py``; the last line is one JSON object.
"""
import json
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

W, H, FRAMES = 960, 540, 6


def build():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    import shlight_addon
    shlight_addon.register()
    scene = bpy.context.scene
    mesh = bpy.data.meshes.new("Floor")
    n = 41
    xs = np.linspace(-4, 4, n)
    gx, gy = np.meshgrid(xs, xs)
    verts = np.stack([gx.ravel(), gy.ravel(), np.zeros(n * n)], 1)
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    mesh.from_pydata(verts.tolist(), [], np.stack([a, a + 1, a + n + 1, a + n], 1).tolist())
    floor = bpy.data.objects.new("Floor", mesh)
    scene.collection.objects.link(floor)
    world = bpy.data.worlds.new("W")
    world.color = (0.3, 0.35, 0.4)
    scene.world = world
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.rotation_euler = (0.4, 0.2, 0.0)
    scene.collection.objects.link(sun)
    for k in range(8):
        b = bpy.data.objects.new("Ball%d" % k, None)
        b.empty_display_type = "SPHERE"
        b.empty_display_size = 0.3
        b.shlight.kind = "BLOCKER"
        scene.collection.objects.link(b)
        for f, dx in ((1, -1.0), (FRAMES, 1.0)):
            b.location = (-3 + k * 0.8 + dx, 0.5 * np.sin(k), 0.6)
            b.keyframe_insert("location", frame=f)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (0, -6, 4)
    cam.rotation_euler = (0.95, 0, 0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    r = scene.render
    r.engine = "SHLIGHT"
    r.resolution_x, r.resolution_y, r.resolution_percentage = W, H, 100
    scene.frame_start, scene.frame_end = 1, FRAMES
    return scene


def per_frame(fn):
    t = time.perf_counter()
    fn()
    return (time.perf_counter() - t) / FRAMES


def main():
    scene = build()
    from shlight_addon.blender import offscreen, render_engine
    from shlight_addon.blender.ops_render import set_file_format
    out = tempfile.mkdtemp(prefix="bench_render_engine_")
    bpy.ops.render.render(write_still=False)          # warm-up: GPU context, shaders

    def offscreen():
        for f in range(1, FRAMES + 1):
            scene.frame_set(f)
            dg = bpy.context.evaluated_depsgraph_get()
            view, proj = offscreen.camera_matrices(scene, dg, W, H)
            offscreen.render_offscreen(dg, view, proj, W, H)

    def engine(fmt, name):
        set_file_format(scene.render.image_settings, fmt)
        if fmt == "FFMPEG":
            scene.render.ffmpeg.format, scene.render.ffmpeg.codec = "MPEG4", "H264"
        scene.render.filepath = os.path.join(out, name + "_####")
        render_engine.frame_stats.clear()
        bpy.ops.render.render(animation=True)

    res = {"width": W, "height": H, "frames": FRAMES}
    res["offscreen_s"] = per_frame(offscreen)
    res["engine_png_s"] = per_frame(lambda: engine("PNG", "png"))
    res["engine_draw_s"] = float(np.mean([s["seconds"] for s in render_engine.frame_stats]))
    res["engine_exr_s"] = per_frame(lambda: engine("OPEN_EXR", "exr"))
    scene.view_layers[0].shlight_use_pass_visibility = True
    res["visibility_pass_s"] = per_frame(lambda: engine("PNG", "vis"))
    scene.view_layers[0].shlight_use_pass_visibility = False
    res["movie_s"] = per_frame(lambda: engine("FFMPEG", "movie"))
    res["engine_overhead_png_s"] = res["engine_png_s"] - res["offscreen_s"]
    res["gpu"] = "%s (%s)" % (__import__("gpu").platform.renderer_get(), __import__("gpu").platform.backend_type_get())
    print(json.dumps(res))


if __name__ == "__main__":
    main()
