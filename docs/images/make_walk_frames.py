"""Render the walk of the demo scene with ``bpy.ops.shlight.render_preview`` into docs/images/.

Run: ``.venv/bin/python docs/images/make_walk_frames.py`` (bpy wheel; Blender's GPU module on Mesa
llvmpipe headless). Prepares the demo as the Cycles comparison does (room PRT on the refined room, an SH
volume around the path, 24 spheres fitted to the walker: ``blender_tests/test_shading_demo_cycles.py``),
renders at 480x270 (PNG through the scene's view transform):

* ``walk_XX.png``: frames 0, 24, 48 with the scene's own materials (the holodeck's black-and-orange grid,
  on which a shadow shows only along the orange lines);
* ``walk_clay_XX.png``: frames 0, 12, 24, 36, 48 with one light grey diffuse material on every mesh, so the
  soft shadows (walker on the floor, room on itself) are readable (exposure -1 stop), and
  ``walk_clay_strip.png`` of them.
Transparent pixels are the sky seen through the open ceiling (the SH pass draws receivers only).
"""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path[:0] = [ROOT, os.path.join(ROOT, "blender_tests")]

import bpy  # noqa: E402
import numpy as np  # noqa: E402

bpy.ops.wm.read_factory_settings(use_empty=True)
import shlight_addon  # noqa: E402

shlight_addon.register()
import test_shading_demo_cycles as demo  # noqa: E402

FRAMES = (0, 12, 24, 36, 48)
TEXTURED_FRAMES = (0, 24, 48)
SIZE = (480, 270)


def _load(path):
    img = bpy.data.images.load(path, check_existing=False)
    w, h = img.size
    px = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    return px.reshape(h, w, 4)


def strip(paths, out, scale=2):
    """Frames side by side, each downscaled by ``scale`` (box filter), 4 px white gaps."""
    tiles = []
    for p in paths:
        a = _load(p)
        h, w = a.shape[0] // scale * scale, a.shape[1] // scale * scale
        tiles.append(a[:h, :w].reshape(h // scale, scale, w // scale, scale, 4).mean(axis=(1, 3)))
        tiles.append(np.ones((h // scale, 4, 4), np.float32))
    arr = np.concatenate(tiles[:-1], axis=1)
    img = bpy.data.images.new("strip", arr.shape[1], arr.shape[0], alpha=True)
    img.pixels.foreach_set(arr.ravel())
    img.filepath_raw = out
    img.file_format = "PNG"
    img.save()
    bpy.data.images.remove(img)


def main():
    info = demo.prepare_demo()
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = SIZE
    scene.render.resolution_percentage = 100
    scene.shlight.order = 4
    def render(frames, prefix):
        paths = []
        for f in frames:
            path = os.path.join(HERE, "%s_%02d.png" % (prefix, f))
            assert bpy.ops.shlight.render_preview(filepath=path, frame_start=f, frame_end=f,
                                                  file_format="PNG") == {"FINISHED"}
            paths.append(path)
        return paths

    paths = render(TEXTURED_FRAMES, "walk")
    clay = demo.white_diffuse(0.7)
    for ob in scene.objects:
        if ob.type == "MESH":
            ob.data.materials.clear()
            ob.data.materials.append(clay)
    scene.view_settings.exposure = -1.0  # the demo's lights are bright: one stop down keeps the shadows readable
    paths += render(FRAMES, "walk_clay")
    strip(paths[len(TEXTURED_FRAMES):], os.path.join(HERE, "walk_clay_strip.png"))
    print("rendered", paths, "room", info["room"])


if __name__ == "__main__":
    main()
