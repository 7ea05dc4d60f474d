"""Cost of refining at contacts (``Scene.shl_refine.contacts``) and of Refine All Meshes: bake wall time.

Scenes (order 4, 256 rays, Scene mode through ``bpy.ops.shlight.bake_visibility``, nothing else changed):

* ``demo``: the demo's room baked as ``make demo`` bakes it (the room selected; its large faces refined);
* ``demo_crates``: the invariance tests' demo room with its two crates on the floor, every Static mesh;
* ``floor_box``: ``blender_tests/test_buried_cycles.py``'s 10 cm floor with a box pushed into it;
* ``demo_edge_split_flat``: the demo room with its edges split to 0.5 m and flat shading (5,962 vertices, no edge
  over Max Edge: baked per vertex, then refined at its many contacts: the worst case here).

Settings: ``contacts`` (the default), ``per_vertex_small`` (Contacts off: the default before it), ``all_meshes``
(Refine All Meshes on). Each scene and setting is baked ``--repeats`` times (default 2), the settings interleaved;
``bake_s`` is the median wall time, ``vertices`` what the refined copies (or meshes) hold after it. Run with
``--settings per_vertex_small`` on a checkout without Contacts for its figures. The last line is one JSON object
``{"scenes": {scene: {setting: {"bake_s", "bake_s_repeats", "vertices", "refined"}}}, "load_average": ...}``.
"""
import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "blender_tests"))
sys.path.insert(0, os.path.join(ROOT, "docs", "examples"))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

bpy.ops.wm.read_factory_settings(use_empty=True)

import shlight_addon  # noqa: E402

shlight_addon.register()

SETTINGS = ("contacts", "per_vertex_small", "all_meshes")


def _apply(scene, setting):
    refine = scene.shl_refine
    refine.all_meshes = setting == "all_meshes"
    if "contacts" in refine.bl_rna.properties:          # a checkout without Contacts has only the old default
        refine.contacts = setting == "contacts"
    elif setting == "contacts":
        raise SystemExit("this checkout has no Contacts setting: run with --settings per_vertex_small,all_meshes")


def _demo():
    import demo_scene
    info = demo_scene.build_demo_scene(progress=None)
    return [bpy.data.objects[info["room"]]]


def _demo_crates():
    from scene_fixtures_invariance import demo_room
    demo_room()
    return []


def _floor_box():
    bpy.ops.wm.read_homefile(use_empty=True)
    from test_buried_cycles import build
    return list(build(bpy.context.scene))


def _demo_edge_split_flat():
    import demo_scene
    from demo_reference import refine_mesh
    from scene_fixtures_twosided import set_flat
    info = demo_scene.build_demo_scene(progress=None)
    room = bpy.data.objects[info["room"]]
    refine_mesh(room, 0.5)
    set_flat(room)
    return [room]


SCENES = {"demo": _demo, "demo_crates": _demo_crates, "floor_box": _floor_box,
          "demo_edge_split_flat": _demo_edge_split_flat}


def _held(obj):
    copy = obj.data.shl_refined
    return (len(copy.vertices), True) if copy is not None else (len(obj.data.vertices), False)


def bake_once(name, setting):
    selected = SCENES[name]()
    scene = bpy.context.scene
    _apply(scene, setting)
    for o in scene.objects:
        o.select_set(o in selected)
    t0 = time.perf_counter()
    result = bpy.ops.shlight.bake_visibility(order=4, rays=256, mode="SCENE")
    seconds = time.perf_counter() - t0
    assert result == {"FINISHED"}, result
    baked = [o for o in scene.objects if o.type == "MESH" and o.shlight.role in ("STATIC", "AUTO")
             and (o.data.shl_refined is not None or "shl_vis_meta" in o.data)]
    held = {o.name: _held(o) for o in baked}
    return seconds, sum(v for v, _r in held.values()), sorted(n for n, (_v, r) in held.items() if r)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--repeats", type=int, default=2)
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    args = ap.parse_args(argv)
    out = {}
    load_start = os.getloadavg()[0]
    for name in [s for s in args.scenes.split(",") if s]:
        runs = {s: [] for s in args.settings.split(",") if s}
        for _ in range(args.repeats):
            for setting in runs:
                runs[setting].append(bake_once(name, setting))
        out[name] = {s: {"bake_s": float(np.median([r[0] for r in rs])),
                         "bake_s_repeats": [round(r[0], 3) for r in rs], "vertices": rs[-1][1],
                         "refined": rs[-1][2]} for s, rs in runs.items()}
        print(name, json.dumps(out[name]), flush=True)
    print(json.dumps({"scenes": out, "load_average_start": load_start, "load_average": os.getloadavg()[0]}))


if __name__ == "__main__":
    main()
