"""Write 8-bit PNGs from numpy pixels through Blender's image API (no PIL in Blender's Python)."""
import bpy
import numpy as np


def save_png(path, pixels):
    """Write ``(H, W, 3|4) uint8`` top-down pixels as an 8-bit PNG (a byte image: no colour transform)."""
    pixels = np.asarray(pixels)
    h, w = pixels.shape[:2]
    rgba = pixels if pixels.shape[2] == 4 else np.concatenate(
        [pixels[..., :3], np.full((h, w, 1), 255, np.uint8)], -1)
    img = bpy.data.images.new("shlight_png", w, h, alpha=True)
    try:
        img.pixels.foreach_set((rgba[::-1].astype(np.float32) / 255.0).ravel())
        img.filepath_raw = path
        img.file_format = "PNG"
        img.save()
    finally:
        bpy.data.images.remove(img)
