"""CPU cost of packing the draw layer's uniform blocks (``shading/draw_blocks.py``), per call.

Inputs as in ``blender_tests/test_draw_blocks.py``: the demo scene's cap-model lighting at order 4 with an
area light and 18 point lights added (``ShdScene``, ``ShdCaps``), the demo's SH-model lighting (``ShdScene``),
the 3 x 3 crowd's 144 spheres (``ShdSpheres``), a plain and a SELF-rotated object (``ShdObject``), the blocker
table row (``ShdTable``). Each packer is timed beside the hand-written packer it replaced (kept in that test as
its reference), in the same process: microseconds per call, the minimum over 5 repeats of N calls, and the
load average (the machine is shared). Prints one JSON object last.
"""
import json
import os
import sys
import timeit

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "blender_tests"))

import bpy  # noqa: E402

bpy.ops.wm.read_factory_settings(use_empty=True)
import shlight_addon  # noqa: E402

shlight_addon.register()
import test_draw_blocks as ref  # noqa: E402
from shlight_addon.shading import draw_blocks  # noqa: E402


def per_call_us(fn, number):
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def main():
    out = {"load_average_start": list(os.getloadavg())}
    lightings = ref._demo_lightings()
    caps, sh = lightings["more/CAPS/4"], lightings["demo/SH/4"]
    bpy.ops.wm.read_homefile(use_empty=True)
    spheres, ids = ref._crowd_spheres()
    rows = np.zeros(len(spheres), np.float32)
    model = np.eye(4)
    model[:3, :3] = np.diag([1.0, 2.0, 3.0])
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    opacity = np.ones(1, np.float32)
    cases = {
        "scene_caps_more_lights": (lambda: draw_blocks.pack_scene(caps, 4, 24), lambda: ref._old_scene(caps, 4, 24), 300),
        "scene_sh_demo": (lambda: draw_blocks.pack_scene(sh, 4, 24), lambda: ref._old_scene(sh, 4, 24), 300),
        "spheres_crowd_144": (lambda: draw_blocks.pack_spheres(spheres, ids, rows),
                              lambda: ref._old_spheres(spheres, ids, rows), 300),
        "object_plain": (lambda: draw_blocks.pack_object((0.8, 0.8, 0.8), False, True, 1.0, None, False, model),
                         lambda: ref._old_object((0.8, 0.8, 0.8), False, True, 1.0, None, 4, False, model), 1000),
        "object_self_rotated": (lambda: draw_blocks.pack_object((0.8, 0.8, 0.8), False, True, 1.0, rot, False, model),
                                lambda: ref._old_object((0.8, 0.8, 0.8), False, True, 1.0, rot, 4, False, model), 100),
        "caps_order4": (lambda: draw_blocks.pack_caps(caps, 4), lambda: ref._old_caps(caps, 4), 50),
        "table_order4": (lambda: draw_blocks.pack_table(4, opacity), lambda: ref._old_table(4, opacity), 50),
    }
    out["us_per_call"] = {}
    for name, (new, old, number) in cases.items():
        assert new() == old(), name
        out["us_per_call"][name] = {"draw_blocks": per_call_us(new, number), "hand_written": per_call_us(old, number)}
    out["load_average_end"] = list(os.getloadavg())
    print(json.dumps(out))


if __name__ == "__main__":
    main()
