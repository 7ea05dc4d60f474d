"""Bake everything shlight needs in the open .blend, then save it.

    blender --background scene.blend --python docs/examples/bake_all.py -- [--order 4] [--rays 256]
            [--probe-rays 256] [--spheres 24] [--no-save]

* PRT visibility for every Static mesh (scene mode) and every Static-moving mesh (self mode),
* every SH Volume empty,
* sphere proxies for every Dynamic and Static-moving mesh (``--spheres`` each),
* saves the file in place (unless ``--no-save``). Exits with status 1 if any step failed.
"""
import argparse
import os
import sys

import bpy

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _addon import ensure_shlight, script_args, select_only  # noqa: E402




def _meshes(role):
    return [ob for ob in bpy.context.scene.objects
            if ob.type == "MESH" and ob.shlight.kind == "NONE" and ob.shlight.resolved_role == role
            and ob.visible_get()]


def main(argv=None):
    p = argparse.ArgumentParser(prog="bake_all.py")
    p.add_argument("--order", type=int, default=4)
    p.add_argument("--rays", type=int, default=256)
    p.add_argument("--probe-rays", type=int, default=256)
    p.add_argument("--spheres", type=int, default=24)
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(script_args(argv))
    ensure_shlight()
    failed = []

    def step(label, op, **kw):
        print("bake_all: %s" % label, flush=True)
        try:
            result = op(**kw)
        except RuntimeError as exc:  # an operator that reports an error raises in scripts
            result = {"CANCELLED"}
            print("bake_all: %s" % str(exc).strip(), flush=True)
        if "FINISHED" not in result:
            failed.append(label)
            print("bake_all: FAILED %s" % label, flush=True)

    static = _meshes("STATIC")
    moving = _meshes("STATIC_MOVING")
    dynamic = _meshes("DYNAMIC")
    if static:
        select_only([])  # nothing selected = every Static object
        step("PRT visibility of %d Static objects" % len(static), bpy.ops.shlight.bake_visibility,
             order=args.order, rays=args.rays, mode="SCENE")
    if moving:
        select_only(moving)
        step("self PRT of %d Static-moving objects" % len(moving), bpy.ops.shlight.bake_visibility,
             order=args.order, rays=args.rays, mode="SELF")
    volumes = [ob for ob in bpy.context.scene.objects if ob.shlight.kind == "VOLUME"]
    if volumes:
        select_only([])
        step("%d SH volumes" % len(volumes), bpy.ops.shlight.bake_volume,
             order=args.order, rays=args.probe_rays)
    for ob in dynamic + moving:
        select_only([ob])
        step("sphere proxies for %s" % ob.name, bpy.ops.shlight.fit_spheres, count=args.spheres)
    if not args.no_save and bpy.data.filepath:
        bpy.ops.wm.save_mainfile()
        print("bake_all: saved %s" % bpy.data.filepath, flush=True)
    if failed:
        print("bake_all: %d step(s) failed: %s" % (len(failed), "; ".join(failed)), flush=True)
        sys.exit(1)
    print("bake_all: done", flush=True)


if __name__ == "__main__":
    main()
