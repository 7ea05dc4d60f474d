"""shlight demo driver (``make demo``): the walker in the room, baked, fitted and rendered with SH shadows.

    .venv/bin/python docs/examples/demo.py --out out                       (the bpy module)
    blender --background --python docs/examples/demo.py -- --out out      (a Blender install)

Steps, each printing a ``[demo]`` line (the long ones also print the operators' percentage lines):

1. register the add-on from this repository (skipped where an installed shlight is already enabled);
2. build the scene (``demo_scene.build_demo_scene``: holodeck room with its ceiling open, Cesium Man
   walking along +X over frames 0-48, courtyard world, 20 degree sun, warm lamp; room Static, walker
   Dynamic) and set the demo's view (camera a little lower so the open ceiling stays mostly out of frame);
3. bake PRT visibility of the room (``bpy.ops.shlight.bake_visibility``, scene mode, the panel's defaults: its
   large faces are baked on a refined copy, the room mesh stays as it comes);
4. add an SH volume around the walking path and bake it (``add_volume`` / ``bake_volume``);
5. fit ``--spheres`` sphere proxies to the walker at mid-walk, parented to its bones (``fit_spheres``);
6. save ``<out>/demo.blend`` (bakes, volume and spheres inside: open it with the add-on and play),
   ``<out>/demo_scene.json`` (the scene's names and frame range) and a Workbench still
   ``<out>/demo_scene.png`` of the fit frame (Blender's own look, beside the SH frames);
7. render the walk with the SH Light render engine (``SHLIGHT``, ``bpy.ops.render.render(animation=True)``)
   to ``<out>/demo/frame_0000.png`` ... (960 x 540 by default): Blender writes the frames through the
   scene's colour management, the engine draws the courtyard world behind the room where the open
   ceiling shows it; then ``<out>/demo/walk.mp4`` from those frames (``encode_movie``: an image strip in
   Blender's Video Sequencer, rendered with its FFmpeg writer, H.264; checked by reading it back as a movie
   clip), so the walk is drawn once;
8. ``<out>/demo/walk.gif`` (Pillow, half size) and ``<out>/demo/contact_sheet.png`` (six frames, 3 x 2);
9. accuracy on one frame against Cycles direct light (``demo_reference.compare_frame``; changes the
   scene's materials, so it runs after the save);
10. ``<out>/demo/report.json``: every timing, throughput and error above, measured in this run.

Exit status 0 on success, 1 with a message on failure.
"""
import argparse
import json
import math
import os
import sys
import time

import bpy
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))

#: world box around the walker's path (m): the SH volume (also the Cycles comparison's)
PATH_BOX = ((1.85, -0.65, 0.0), (4.45, 0.65, 1.95))
#: the demo's view: lower and further back than demo_scene's camera, so the floor and the walker fill
#: the frame and the open ceiling (no geometry: the bare sky) is a thin band at the top
VIEW_LOCATION = (6.6, -2.3, 1.4)
VIEW_TARGET = (3.0, 0.2, 0.8)
VIEW_LENS_MM = 21.0
#: the demo's sun: light travelling along this direction (world), so the walker's shadow falls towards the
#: camera's side of the floor (demo_scene's sun shines from behind the camera: the shadow hides behind the
#: walker); 6 W/m^2 and a 200 W lamp, so the sun's shadow is not drowned by the lamp's blob under the feet
SUN_DIRECTION = (-0.25, -0.6, -0.76)
SUN_STRENGTH = 6.0
LAMP_POWER_W = 200.0
CONTACT_FRAMES = 6
#: the room's albedo with --room-look clay (the holodeck's own material is nearly black)
ROOM_ALBEDO = 0.6


def log(msg):
    print("[demo] " + msg, flush=True)


def ensure_addon():
    """Register shlight from the repo unless a copy (e.g. the installed extension) is already active."""
    if hasattr(bpy.types.Object, "shlight"):
        return "already enabled"
    if REPO not in sys.path:
        sys.path.insert(0, REPO)
    import shlight_addon
    shlight_addon.register()
    return "registered from %s" % os.path.join(REPO, "shlight_addon")


def render_still(scene, path, frame):
    """Workbench render of ``frame`` to ``path`` (PNG); the scene's engine and output path are put back."""
    scene.frame_set(frame)
    saved = scene.render.engine, scene.render.filepath
    scene.render.engine, scene.render.filepath = "BLENDER_WORKBENCH", path
    try:
        bpy.ops.render.render(write_still=True, scene=scene.name)
    finally:
        scene.render.engine, scene.render.filepath = saved
    if not os.path.exists(path):
        raise RuntimeError("the render did not write %s" % path)


def parse_args(argv):
    if "--" in argv:  # blender --background --python demo.py -- --out out
        argv = argv[argv.index("--") + 1:]
    else:  # python demo.py --out out; inside a Blender binary without "--" the rest is Blender's
        argv = [] if any(a in ("--python", "-P") for a in argv) else argv[1:]
    p = argparse.ArgumentParser(description="Build, bake and render shlight's demo scene.")
    p.add_argument("--out", default=os.path.join(REPO, "out"), help="output folder (default out/)")
    p.add_argument("--order", type=int, default=4, help="SH order of bakes and shading (2-4)")
    p.add_argument("--prt-rays", type=int, default=256, help="rays per room vertex")
    p.add_argument("--probe-rays", type=int, default=256, help="rays per volume probe")
    p.add_argument("--probe-spacing", type=float, default=0.15, help="volume probe spacing (m)")
    p.add_argument("--spheres", type=int, default=24, help="sphere proxies for the walker")
    p.add_argument("--fit-frame", type=int, default=24, help="frame whose pose the spheres are fitted to")
    p.add_argument("--frames", type=int, nargs=2, default=None, metavar=("START", "END"),
                   help="frame range to render (default the scene's, 0 48)")
    p.add_argument("--frame-step", type=int, default=1, help="render every n-th frame of the range")
    p.add_argument("--size", type=int, nargs=2, default=(960, 540), metavar=("W", "H"))
    p.add_argument("--gif-scale", type=int, default=2, help="GIF downscale factor (box filter)")
    p.add_argument("--reference-frame", type=int, default=24)
    p.add_argument("--reference-size", type=int, nargs=2, default=(160, 90), metavar=("W", "H"))
    p.add_argument("--reference-samples", type=int, default=256, help="Cycles samples (0: skip the comparison)")
    p.add_argument("--exposure", type=float, default=-1.0, help="view exposure of the PNGs (stops)")
    p.add_argument("--room-look", choices=("clay", "holodeck"), default="clay",
                   help="clay: one light diffuse material on the room, so soft shadows read (default); "
                        "holodeck: the model's own black-and-orange grid, on which shadows show only on the lines")
    return p.parse_args(argv)


# ------------------------------------------------------------------------------------------- helpers

def _run(op, **kw):
    result = op(**kw)
    if "FINISHED" not in result:
        raise RuntimeError("%s(%s) did not finish: %s" % (op.idname_py(), kw, result))


def set_view(scene):
    """Place the scene camera at the demo's view (see VIEW_*)."""
    from mathutils import Vector
    cam = scene.camera
    cam.location = VIEW_LOCATION
    cam.rotation_euler = (Vector(VIEW_TARGET) - Vector(VIEW_LOCATION)).to_track_quat("-Z", "Y").to_euler()
    cam.data.lens = VIEW_LENS_MM


def set_lights(sun, lamp):
    """The demo's sun direction and strengths (see SUN_DIRECTION)."""
    from mathutils import Vector
    sun.rotation_euler = Vector(SUN_DIRECTION).normalized().to_track_quat("-Z", "Y").to_euler()
    sun.data.energy = SUN_STRENGTH
    if lamp is not None:
        lamp.data.energy = LAMP_POWER_W


def render_animation(scene, filepath, frames):
    """Render ``frames`` (start, end, step) of ``scene`` with the SH Light engine through Blender's pipeline
    (``bpy.ops.render.render(animation=True)``) to ``filepath`` (Blender's output path rules) as 8-bit RGBA
    PNGs. Returns the engine's per-frame stats."""
    from shlight_addon.blender import render_engine
    from shlight_addon.blender.ops_render import set_file_format
    r = scene.render
    r.engine = render_engine.ENGINE_ID
    r.film_transparent = False
    r.filepath = filepath
    r.use_file_extension = True
    set_file_format(r.image_settings, "PNG")
    r.image_settings.color_mode, r.image_settings.color_depth = "RGBA", "8"
    scene.frame_start, scene.frame_end, scene.frame_step = frames
    render_engine.frame_stats.clear()
    done = []

    def after_frame(sc, *_args):
        st = render_engine.frame_stats[-1] if render_engine.frame_stats else None
        done.append(sc.frame_current)
        if st is not None:
            log("  frame %d (%d): %.2f s, %d spheres" % (st["frame"], len(done), st["seconds"], st["spheres"]))

    bpy.app.handlers.render_write.append(after_frame)
    try:
        bpy.ops.render.render(animation=True, scene=scene.name)
    finally:
        bpy.app.handlers.render_write.remove(after_frame)
    return list(render_engine.frame_stats)


def encode_movie(paths, filepath, fps, fps_base=1.0):
    """H.264 MPEG-4 movie of the PNG frames at ``paths`` (one sequence in one folder, numbered in order)
    through Blender's Video Sequencer: a temporary scene with one image strip of the frames, rendered with
    ``bpy.ops.render.render(animation=True)`` and Blender's FFmpeg writer (nothing is drawn again). The
    frames are display-referred PNGs, so the scene's view is Standard (no second view transform). Writes
    ``filepath`` (``.mp4``) and returns its path; the scene is removed."""
    from shlight_addon.blender.ops_render import set_file_format
    folder = os.path.dirname(filepath)
    stem = os.path.splitext(os.path.basename(filepath))[0]
    img = bpy.data.images.load(paths[0], check_existing=False)
    size = tuple(img.size)
    bpy.data.images.remove(img)
    sc = bpy.data.scenes.new("shlight demo movie")
    try:
        se = sc.sequence_editor_create()
        strips = se.strips if hasattr(se, "strips") else se.sequences      # (``sequences`` before 4.4)
        strip = strips.new_image("frames", paths[0], 1, 1)
        for p in paths[1:]:
            strip.elements.append(os.path.basename(p))
        r = sc.render
        r.resolution_x, r.resolution_y = size
        r.resolution_percentage = 100
        r.fps, r.fps_base = int(fps), float(fps_base)
        sc.frame_start, sc.frame_end, sc.frame_step = 1, len(paths), 1
        r.use_sequencer = True
        sc.view_settings.view_transform, sc.view_settings.look = "Standard", "None"
        sc.view_settings.exposure, sc.view_settings.gamma = 0.0, 1.0
        r.filepath = os.path.join(folder, stem)
        r.use_file_extension = True
        set_file_format(r.image_settings, "FFMPEG")
        r.ffmpeg.format, r.ffmpeg.codec = "MPEG4", "H264"
        r.ffmpeg.constant_rate_factor = "HIGH"
        for name in os.listdir(folder):            # an earlier run's movie
            if name.startswith(stem) and name.endswith(".mp4"):
                os.remove(os.path.join(folder, name))
        bpy.ops.render.render(animation=True, scene=sc.name)
    finally:
        bpy.data.scenes.remove(sc)
    written = [n for n in os.listdir(folder) if n.startswith(stem) and n.endswith(".mp4")]
    if not written:
        raise RuntimeError("Blender's FFmpeg writer wrote no .mp4 into %s" % folder)
    os.replace(os.path.join(folder, written[0]), filepath)   # Blender names it <stem><start>-<end>.mp4
    return filepath


def contact_sheet(paths, cols=3, scale=2, gap=6):
    """Pillow image: the frames at ``paths`` downscaled by ``scale`` and tiled ``cols`` per row with
    ``gap`` px dark borders."""
    from PIL import Image
    tiles = [Image.open(p).convert("RGB").reduce(scale) for p in paths]
    tw, th = tiles[0].size
    rows = int(math.ceil(len(tiles) / cols))
    sheet = Image.new("RGB", (cols * tw + (cols + 1) * gap, rows * th + (rows + 1) * gap), (24, 24, 24))
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet.paste(t, (gap + c * (tw + gap), gap + r * (th + gap)))
    return sheet


def write_gif(paths, fps, scale, path):
    """Animated GIF of the PNG frames at ``paths`` (Pillow: box-filter downscale, adaptive palette per
    frame, looping); returns its frame count and size."""
    from PIL import Image
    frames = [Image.open(p).convert("RGB").reduce(scale) for p in paths]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(round(1000.0 / fps)), loop=0)
    return {"frames": len(frames), "width": frames[0].size[0], "height": frames[0].size[1]}


def movie_frames(path):
    """Frame count of a movie file as Blender reads it back (``bpy.data.movieclips.load``)."""
    clip = bpy.data.movieclips.load(path)
    try:
        return int(clip.frame_duration)
    finally:
        bpy.data.movieclips.remove(clip)


# ---------------------------------------------------------------------------------------------- steps

def run(args):
    """The demo pipeline; returns the report dict (also written to ``<out>/demo/report.json``)."""
    t_total = time.perf_counter()
    out = os.path.abspath(args.out)
    demo_dir = os.path.join(out, "demo")
    os.makedirs(demo_dir, exist_ok=True)
    for name in os.listdir(demo_dir):  # stale frames of an earlier, longer run would mislead
        if name.startswith("frame_") and name.endswith(".png"):
            os.remove(os.path.join(demo_dir, name))
    for p in (HERE, REPO, os.path.join(REPO, "tools")):
        if p not in sys.path:
            sys.path.insert(0, p)
    from _addon import select_only
    from demo_scene import build_demo_scene
    import demo_reference
    n_steps = 10
    report = {"order": args.order, "timings_s": {}}
    tm = report["timings_s"]

    if not hasattr(bpy.types.Object, "shlight"):  # factory settings would unregister an add-on registered earlier
        bpy.ops.wm.read_factory_settings(use_empty=True)
    log("step 1/%d: add-on %s" % (n_steps, ensure_addon()))
    from shlight_addon.bake.ray_engine import embree_status, thread_count
    from shlight_addon.blender.render_engine import ENGINE_ID
    from shlight_addon.blender.prt_storage import read_meta
    from shlight_addon.blender.volume_storage import KEY as VOLUME_KEY
    from shlight_addon.blender.ops_spheres import REPORT_KEY, collection_name, read_blockers
    ok, why = embree_status()
    if not ok:
        raise RuntimeError("baking is unavailable: %s" % why)
    report["threads"] = thread_count()

    t = time.perf_counter()
    log("step 2/%d: building the scene" % n_steps)
    params = build_demo_scene(progress=lambda m: log("  " + m))
    scene = bpy.context.scene
    room = bpy.data.objects[params["room"]]
    walker = bpy.data.objects[params["walker"]]
    report["room_vertices_original"] = len(room.data.vertices)
    set_view(scene)
    set_lights(bpy.data.objects[params["sun"]], bpy.data.objects.get(params["lamp"] or ""))
    if args.room_look == "clay":
        room.data.materials.clear()
        room.data.materials.append(demo_reference.white_diffuse(ROOM_ALBEDO, "DemoRoomClay"))
    scene.shlight.order = args.order
    scene.view_settings.exposure = args.exposure
    scene.render.resolution_x, scene.render.resolution_y = args.size
    scene.render.resolution_percentage = 100
    start, end = args.frames if args.frames else (scene.frame_start, scene.frame_end)
    if end < start or args.frame_step < 1:
        raise ValueError("frame range %d..%d step %d is empty" % (start, end, args.frame_step))
    frame_list = list(range(start, end + 1, args.frame_step))
    tm["scene"] = time.perf_counter() - t

    t = time.perf_counter()
    log("step 3/%d: PRT visibility bake of %s (order %d, %d rays per vertex)"
        % (n_steps, room.name, args.order, args.prt_rays))
    scene.frame_set(start)
    select_only([room])
    _run(bpy.ops.shlight.bake_visibility, order=args.order, rays=args.prt_rays, mode="SCENE", refine=True)
    holder = room.data.shl_refined or room.data        # the refined copy holds the bake of a large-faced room
    meta = read_meta(holder)
    report["room_vertices"] = len(holder.vertices)
    log("  room baked on a refined copy: %d -> %d vertices" % (report["room_vertices_original"],
                                                                report["room_vertices"]))
    report["prt"] = {"object": room.name, "vertices": int(meta["vertices"]), "rays": int(meta["rays"]),
                     "rays_traced": int(meta["rays_traced"]), "bake_seconds": float(meta["seconds"]),
                     "rays_per_second": float(meta["rays_traced"]) / max(float(meta["seconds"]), 1e-9),
                     "operator_seconds": time.perf_counter() - t}
    tm["prt_bake"] = report["prt"]["operator_seconds"]
    log("  %d vertices, %.2f Mrays/s" % (report["prt"]["vertices"], report["prt"]["rays_per_second"] / 1e6))

    t = time.perf_counter()
    log("step 4/%d: SH volume around the walking path (spacing %.2f m, %d rays per probe)"
        % (n_steps, args.probe_spacing, args.probe_rays))
    select_only([walker])
    _run(bpy.ops.shlight.add_volume)
    vol = bpy.context.view_layer.objects.active
    lo, hi = np.array(PATH_BOX[0]), np.array(PATH_BOX[1])
    vol.location, vol.scale = tuple((lo + hi) / 2), tuple((hi - lo) / 2)
    vol.shlight.volume_use_spacing = True
    vol.shlight.volume_spacing = args.probe_spacing
    bpy.context.view_layer.update()
    select_only([vol])
    _run(bpy.ops.shlight.bake_volume, order=args.order, rays=args.probe_rays)
    data = vol[VOLUME_KEY]
    res = [int(x) for x in data["resolution"]]
    probes = int(np.prod(res))
    report["volume"] = {"object": vol.name, "resolution": res, "probes": probes, "invalid": int(data["invalid"]),
                        "rays": int(data["rays"]), "bake_seconds": float(data["seconds"]),
                        "rays_per_second": probes * int(data["rays"]) / max(float(data["seconds"]), 1e-9),
                        "operator_seconds": time.perf_counter() - t}
    tm["volume_bake"] = report["volume"]["operator_seconds"]
    log("  %s probes (%d inside geometry), %.2f Mrays/s"
        % ("x".join(map(str, res)), report["volume"]["invalid"], report["volume"]["rays_per_second"] / 1e6))

    t = time.perf_counter()
    log("step 5/%d: fitting %d spheres to %s at frame %d" % (n_steps, args.spheres, walker.name, args.fit_frame))
    scene.frame_set(args.fit_frame)
    select_only([walker])
    _run(bpy.ops.shlight.fit_spheres, count=args.spheres)
    fit = dict(bpy.data.collections[collection_name(walker.name)][REPORT_KEY])
    blockers = read_blockers(scene)
    parents = [ob.parent_type for ob in bpy.data.collections[collection_name(walker.name)].objects]
    report["spheres"] = {k: (float(v) if isinstance(v, float) else v) for k, v in fit.items()}
    report["spheres"].update(fit_seconds=time.perf_counter() - t, bone_parented=parents.count("BONE"),
                             radius_min=float(blockers.radii.min()), radius_max=float(blockers.radii.max()))
    tm["sphere_fit"] = report["spheres"]["fit_seconds"]
    log("  outside volume %.3f, uncovered %.4f, %d bone-parented"
        % (fit["outside_volume"], fit["uncovered"], parents.count("BONE")))

    t = time.perf_counter()
    blend = os.path.join(out, "demo.blend")
    log("step 6/%d: saving %s" % (n_steps, blend))
    scene.frame_set(start)
    select_only([walker])
    # F12 / Ctrl F12 in demo.blend: the SH Light engine, frames where make demo writes them
    scene.render.engine = ENGINE_ID
    scene.render.filepath = "//demo/frame_####"
    scene.frame_start, scene.frame_end, scene.frame_step = start, end, args.frame_step
    bpy.ops.wm.save_as_mainfile(filepath=blend, check_existing=False)
    with open(os.path.join(out, "demo_scene.json"), "w") as fh:
        json.dump(params, fh, indent=1)
    still = os.path.join(out, "demo_scene.png")
    log("  Workbench still of frame %d (for comparison with the SH frames): %s" % (args.fit_frame, still))
    try:
        render_still(scene, still, args.fit_frame)
    except RuntimeError as exc:
        raise RuntimeError("%s. Rendering headless needs a GPU context: install Mesa EGL "
                           "(apt-get install libegl1 libgl1-mesa-dri)" % exc) from exc
    scene.frame_set(start)
    tm["save"] = time.perf_counter() - t

    t = time.perf_counter()
    w, h = args.size
    log("step 7/%d: rendering %d frames (%d-%d, step %d) with the SH Light engine at %dx%d"
        % (n_steps, len(frame_list), start, end, args.frame_step, w, h))
    stats = render_animation(scene, os.path.join(demo_dir, "frame_####"), (start, end, args.frame_step))
    paths = [os.path.join(demo_dir, "frame_%04d.png" % f) for f in frame_list]
    missing = [p for p in paths if not os.path.exists(p)]
    if missing or len(stats) != len(frame_list):
        raise RuntimeError("the engine rendered %d of %d frames (missing %s)" % (len(stats), len(frame_list), missing[:3]))
    warnings = sorted({wmsg for st in stats for wmsg in st["warnings"]})
    for wmsg in warnings:
        log("  warning: %s" % wmsg)
    per_frame = [st["seconds"] for st in stats]
    tm["render"] = time.perf_counter() - t
    t = time.perf_counter()
    mp4 = os.path.join(demo_dir, "walk.mp4")
    log("  walk.mp4: the frames through Blender's Video Sequencer and FFmpeg writer (H.264)")
    encode_movie(paths, mp4, scene.render.fps, scene.render.fps_base)
    mp4_frames = movie_frames(mp4)
    if mp4_frames != len(frame_list):
        raise RuntimeError("walk.mp4 reads back as %d frames, not %d" % (mp4_frames, len(frame_list)))
    tm["mp4"] = time.perf_counter() - t
    report["render"] = {"frames": len(paths), "width": w, "height": h, "order": args.order, "exp_method": "HDE",
                        "engine": scene.render.engine,
                        "frame_seconds_mean": float(np.mean(per_frame)), "frame_seconds_max": float(np.max(per_frame)),
                        "frame_seconds": [float(x) for x in per_frame], "warnings": warnings,
                        "gpu": _gpu_name(), "world_drawn": not scene.render.film_transparent}
    report["mp4"] = {"path": mp4, "frames": mp4_frames, "seconds": tm["mp4"]}

    t = time.perf_counter()
    log("step 8/%d: walk.gif, contact sheet" % n_steps)
    gif_path = os.path.join(demo_dir, "walk.gif")
    report["gif"] = write_gif(paths, scene.render.fps / scene.render.fps_base, args.gif_scale, gif_path)
    pick = np.unique(np.round(np.linspace(0, len(paths) - 1, min(CONTACT_FRAMES, len(paths)))).astype(int))
    sheet_path = os.path.join(demo_dir, "contact_sheet.png")
    contact_sheet([paths[i] for i in pick], scale=2 if w >= 640 else 1).save(sheet_path)
    report["contact_sheet_frames"] = [frame_list[int(i)] for i in pick]
    tm["gif_sheet"] = time.perf_counter() - t

    if args.reference_samples > 0:
        t = time.perf_counter()
        rw, rh = args.reference_size
        log("step 9/%d: accuracy on frame %d against Cycles direct light (%dx%d, %d samples)"
            % (n_steps, args.reference_frame, rw, rh, args.reference_samples))
        scene.frame_set(args.reference_frame)
        report["accuracy"] = demo_reference.compare_frame(room.name, walker.name, demo_dir, rw, rh,
                                                          args.reference_samples, args.order)
        report["accuracy"]["frame"] = args.reference_frame
        tm["reference"] = time.perf_counter() - t
        log("  MAE %.1f%% of the mean pixel (Cycles noise floor %.1f%%)"
            % (100 * report["accuracy"]["mae_rel"], 100 * report["accuracy"]["cycles_noise_floor"]))
    else:
        log("step 9/%d: accuracy against Cycles skipped (--reference-samples 0)" % n_steps)
        report["accuracy"] = None

    tm["total"] = time.perf_counter() - t_total
    report["outputs"] = {"blend": blend, "workbench_still": still, "frames": paths, "gif": gif_path, "mp4": mp4, "contact_sheet": sheet_path}
    report["settings"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()}
    report["blender"] = bpy.app.version_string
    path = os.path.join(demo_dir, "report.json")
    log("step 10/%d: %s" % (n_steps, path))
    with open(path, "w") as fh:
        json.dump(report, fh, indent=1)
    return report


def _gpu_name():
    try:
        import gpu
        return "%s (%s)" % (gpu.platform.renderer_get(), gpu.platform.backend_type_get())
    except Exception:  # informative only
        return "unknown"


def main(argv=None):
    args = parse_args(sys.argv if argv is None else argv)
    try:
        report = run(args)
    except Exception as exc:  # one clear line for the user, status 1 for make
        log("FAILED: %s: %s" % (type(exc).__name__, exc))
        return 1
    log("done in %.1f s (%d frames, %.2f s each): %s" % (report["timings_s"]["total"], report["render"]["frames"],
                                                        report["render"]["frame_seconds_mean"],
                                                        os.path.dirname(report["outputs"]["gif"])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
