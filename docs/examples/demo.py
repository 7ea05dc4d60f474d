"""shlight demo driver (``make demo``): builds the bundled scene and writes its results under ``--out``.

    .venv/bin/python docs/examples/demo.py --out out                       (the bpy module)
    blender --background --python docs/examples/demo.py -- --out out      (a Blender install)

Steps, each printing a ``[demo]`` line:
1. register the add-on from this repository (skipped where an installed shlight is already enabled),
2. build the scene (``demo_scene.build_demo_scene``: holodeck room, Cesium Man walking, camera,
   courtyard world, lights, frame range 0-48 at 24 fps),
3. save ``<out>/demo.blend`` (and ``<out>/demo_scene.json``: the scene parameters),
4. render ``<out>/demo_scene.png`` with Workbench (needs a GPU context: Mesa EGL when headless).
Exit status 0 on success, 1 with a message on failure.
"""
import argparse
import json
import os
import sys
import time

import bpy

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))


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
    """Workbench render of ``frame`` to ``path`` (PNG)."""
    scene.frame_set(frame)
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True, scene=scene.name)
    if not os.path.exists(path):
        raise RuntimeError("the render did not write %s" % path)


def parse_args(argv):
    if "--" in argv:  # blender --background --python demo.py -- --out out
        argv = argv[argv.index("--") + 1:]
    else:  # python demo.py --out out; inside a Blender binary without "--" the rest is Blender's
        argv = [] if any(a in ("--python", "-P") for a in argv) else argv[1:]
    parser = argparse.ArgumentParser(description="Build and render shlight's demo scene.")
    parser.add_argument("--out", default=os.path.join(REPO, "out"), help="output folder (default out/)")
    parser.add_argument("--frame", type=int, default=24, help="frame to render (default 24, mid-walk)")
    return parser.parse_args(argv)


def main(argv=None):
    args = parse_args(sys.argv if argv is None else argv)
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    t0 = time.time()
    if HERE not in sys.path:
        sys.path.insert(0, HERE)
    from demo_scene import build_demo_scene
    try:
        # factory settings first: they would unregister an add-on registered before them
        if not hasattr(bpy.types.Object, "shlight"):
            bpy.ops.wm.read_factory_settings(use_empty=True)
        log("step 1/4: add-on %s" % ensure_addon())
        log("step 2/4: building the scene")
        params = build_demo_scene(progress=lambda m: log("  " + m))
        scene = bpy.context.scene
        blend = os.path.join(out, "demo.blend")
        log("step 3/4: saving %s" % blend)
        bpy.ops.wm.save_as_mainfile(filepath=blend, check_existing=False)
        with open(os.path.join(out, "demo_scene.json"), "w") as fh:
            json.dump(params, fh, indent=1)
        png = os.path.join(out, "demo_scene.png")
        log("step 4/4: Workbench render of frame %d to %s (%dx%d)"
            % (args.frame, png, scene.render.resolution_x, scene.render.resolution_y))
        try:
            render_still(scene, png, args.frame)
        except RuntimeError as exc:
            raise RuntimeError("%s. Rendering headless needs a GPU context: install Mesa EGL "
                               "(apt-get install libegl1 libgl1-mesa-dri)" % exc) from exc
    except Exception as exc:  # one clear line for the user, status 1 for make
        log("FAILED: %s: %s" % (type(exc).__name__, exc))
        return 1
    log("done in %.1f s: %s, %s" % (time.time() - t0, blend, png))
    return 0


if __name__ == "__main__":
    sys.exit(main())
