"""Viewport frame cost: one walker (16 spheres) vs a crowd of 16 walkers (256 spheres) on one floor.

512x512 float offscreen on this machine's GPU (Mesa llvmpipe here), perspective view of the floor.
Per configuration and frame: CPU ms of the frame plan (spheres, skinned receivers, clusters, culling)
and frame ms (plan + draw + read-back of one pixel, i.e. GPU work finished), with and without
culling, measured side by side in this run. Prints one JSON object last.
"""
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "blender_tests"))

import bpy  # noqa: E402

bpy.ops.wm.read_factory_settings(use_empty=True)
import shlight_addon  # noqa: E402

shlight_addon.register()
from helpers import make_mesh_object, require_gpu  # noqa: E402
from shlight_addon.blender import viewport  # noqa: E402
from test_viewport_culling import grid_floor  # noqa: E402

ASSET = os.path.join(ROOT, "..", "shared", "assets", "characters", "CesiumMan_single_action.glb")
SIZE = 512
FRAMES = (1, 9, 17)


def add_walker(scene, x, y, tag):
    before = set(scene.objects)
    bpy.ops.import_scene.gltf(filepath=ASSET)
    new = [o for o in scene.objects if o not in before]
    arm = next(o for o in new if o.type == "ARMATURE")
    body = next(o for o in new if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers))
    for o in new:
        if o.type == "MESH" and o is not body:
            o.hide_viewport = True
    root = arm
    while root.parent is not None:
        root = root.parent
    carrier = bpy.data.objects.new("Carrier" + tag, None)
    scene.collection.objects.link(carrier)
    root.parent = carrier
    carrier.location = (x - 0.5, y, 0.0)
    carrier.keyframe_insert("location", frame=1)
    carrier.location = (x + 0.5, y, 0.0)
    carrier.keyframe_insert("location", frame=25)
    body.shlight.role = "DYNAMIC"
    for i, bone in enumerate(sorted(arm.data.bones, key=lambda b: -b.length)[:16]):
        e = bpy.data.objects.new("Sphere%s.%02d" % (tag, i), None)
        scene.collection.objects.link(e)
        e.empty_display_type = "SPHERE"
        e.empty_display_size = max(0.06, min(0.16, 0.45 * bone.length * arm.matrix_world.to_scale()[0]))
        e.shlight.kind = "BLOCKER"
        e.shlight.proxy_source = body.name
        e.parent, e.parent_type, e.parent_bone = arm, "BONE", bone.name
        e.location = (0.0, -0.5 * bone.length, 0.0)


def build(walkers):
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    for k, (x, y) in enumerate(walkers):
        add_walker(scene, x, y, "_%02d" % k)
    v, t = grid_floor(96, 7.5)
    make_mesh_object("Floor", v, t).shlight.role = "STATIC"
    sun = bpy.data.lights.new("Sun", "SUN")
    sun.energy, sun.angle = 3.0, np.radians(30.0)
    scene.collection.objects.link(bpy.data.objects.new("Sun", sun))
    world = bpy.data.worlds.new("World")
    world.color = (0.1, 0.1, 0.1)
    scene.world = world
    scene.shlight.order = 4
    return scene


def camera():
    from mathutils import Matrix, Vector
    eye, target = Vector((0.0, -13.0, 11.0)), Vector((0.0, 0.0, 0.0))
    rot = (target - eye).to_track_quat("-Z", "Y").to_matrix().to_4x4()
    view = (Matrix.Translation(eye) @ rot).inverted()
    f, n, fa = 1.0 / np.tan(np.radians(25.0)), 0.1, 100.0
    proj = np.array([[f, 0, 0, 0], [0, f, 0, 0], [0, 0, (fa + n) / (n - fa), 2 * fa * n / (n - fa)], [0, 0, -1, 0]])
    return np.array(view), proj


def measure(scene, cull):
    import gpu
    view, proj = camera()
    off = gpu.types.GPUOffScreen(SIZE, SIZE, format="RGBA32F")
    cpu, frame, spp = [], [], []
    try:
        for rep, fr in enumerate((FRAMES[0],) + FRAMES):   # first pass warms shaders and caches
            scene.frame_set(fr)
            with off.bind():
                fb = gpu.state.active_framebuffer_get()
                fb.clear(color=(0, 0, 0, 0), depth=1.0)
                t0 = time.perf_counter()
                plan = viewport.draw_frame(scene, bpy.context.evaluated_depsgraph_get(), view, proj, cull)
                fb.read_color(SIZE // 2, SIZE // 2, 1, 1, 4, 0, "FLOAT")
                dt = time.perf_counter() - t0
            if rep:
                cpu.append(plan.timings["cpu_ms"])
                frame.append(1e3 * dt)
                spp.append(plan.mean_spheres_per_triangle())
    finally:
        off.free()
    return {"cpu_ms": float(np.median(cpu)), "frame_ms": float(np.median(frame)),
            "spheres": len(plan.spheres), "mean_spheres_per_triangle": float(np.mean(spp)),
            "culling_ms": float(plan.timings["culling_ms"]), "receivers_ms": float(plan.timings["receivers_ms"])}


def main():
    require_gpu_ok = True
    try:
        require_gpu()
    except BaseException as exc:  # pytest.skip raises outside pytest too
        require_gpu_ok = str(exc)
    out = {"benchmark": "viewport", "size": [SIZE, SIZE], "frames": list(FRAMES),
           "device_gpu": "not lent to this task", "gpu": None}
    if require_gpu_ok is not True:
        out["error"] = "no GPU: %s" % require_gpu_ok
        print(json.dumps(out))
        return
    import gpu
    out["gpu"] = gpu.platform.renderer_get()
    results = {}
    one = build([(0.0, 0.0)])
    results["one_walker"] = {"culled": measure(one, True), "unculled": measure(one, False)}
    gx, gy = np.meshgrid(np.arange(4) * 3.5 - 5.25, np.arange(4) * 3.5 - 5.25)
    crowd = build(list(zip(gx.ravel(), gy.ravel())))
    results["crowd_16x16"] = {"culled": measure(crowd, True), "unculled": measure(crowd, False)}
    out.update(results)
    out["crowd_over_one_culled"] = results["crowd_16x16"]["culled"]["frame_ms"] / results["one_walker"]["culled"]["frame_ms"]
    out["crowd_over_one_unculled"] = (results["crowd_16x16"]["unculled"]["frame_ms"]
                                      / results["one_walker"]["unculled"]["frame_ms"])
    out["target_crowd_over_one_culled"] = 2.0
    out["target_met"] = bool(out["crowd_over_one_culled"] <= 2.0)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
