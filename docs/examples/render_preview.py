"""Render a frame range of the open .blend with the SH Light render engine (no GPU window needed).

    blender --background scene.blend --python docs/examples/render_preview.py -- \
            [--out //preview_####] [--start 1] [--end 1] [--format PNG|OPEN_EXR|OPEN_EXR_MULTILAYER] \
            [--light-model CAPS|SH]

The same as ``blender -b scene.blend -E SHLIGHT -o //preview_#### -s 1 -e 1 -a`` plus the light model: the
script calls ``bpy.ops.shlight.render_preview``, which renders through Blender's pipeline with the engine.
Frames go to ``--out`` ('#' are replaced by the frame number, '//' is the .blend's folder).
Uses the scene camera and render resolution; ``--light-model`` sets ``Scene.shlight.light_model`` for the
render (default: the file's). Exits with status 1 if the render failed.
"""
import argparse
import os
import sys

import bpy

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _addon import ensure_shlight, script_args  # noqa: E402


def main(argv=None):
    scene = bpy.context.scene
    p = argparse.ArgumentParser(prog="render_preview.py")
    p.add_argument("--out", default="//preview_####")
    p.add_argument("--start", type=int, default=scene.frame_start)
    p.add_argument("--end", type=int, default=None)
    p.add_argument("--format", default="PNG", choices=("PNG", "OPEN_EXR", "OPEN_EXR_MULTILAYER"))
    p.add_argument("--light-model", default=None, choices=("CAPS", "SH"))
    args = p.parse_args(script_args(argv))
    ensure_shlight()
    if args.light_model:
        scene.shlight.light_model = args.light_model
    end = args.start if args.end is None else args.end
    try:
        result = bpy.ops.shlight.render_preview(filepath=args.out, frame_start=args.start, frame_end=end,
                                                file_format=args.format)
    except RuntimeError as exc:  # the operator reported an error (no camera, bad range, GPU, file)
        print("render_preview: %s" % str(exc).strip(), flush=True)
        result = {"CANCELLED"}
    if "FINISHED" not in result:
        print("render_preview: FAILED", flush=True)
        sys.exit(1)
    print("render_preview: done", flush=True)


if __name__ == "__main__":
    main()
