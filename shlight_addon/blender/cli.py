"""``blender -c shlight <command>``: bake, volumes, fit, render or all of them on a .blend, headless.

    blender -c shlight all scene.blend --out //shlight_####
    blender -c shlight bake scene.blend --order 4 --rays 256
    blender -c shlight render scene.blend --start 1 --end 48
    blender -c shlight <command> --help

Registered with ``bpy.utils.register_cli_command`` (Blender 4.2+) by :func:`register`; Blender calls
:func:`cli_main` with the arguments after ``-c shlight`` and exits with its return value. Each command opens
the file (``wm.open_mainfile``), runs shlight's operators (``bpy.ops.shlight.*``, which print their own
progress lines in background mode), and saves the file in place (``wm.save_mainfile``; ``--save-as`` for
another path, ``--no-save`` to keep it untouched) only when every step succeeded. Exit status: 0 done,
1 a step failed (the message says which and why; nothing is saved), 2 bad arguments.
"""
import argparse
import os

import bpy

from .scene_arrays import objects_with_role

PROG = "blender -c shlight"
COMMANDS = ("bake", "volumes", "fit", "render", "all")

_handle = None  # what bpy.utils.register_cli_command returned


class CommandError(Exception):
    """A command cannot run or a step failed; the message is printed as it is."""


def say(message):
    print("shlight: %s" % message, flush=True)


# --------------------------------------------------------------------------- arguments

def _add_save(p):
    g = p.add_mutually_exclusive_group()
    g.add_argument("--save-as", metavar="PATH", help="save the result here instead of over FILE.blend")
    g.add_argument("--no-save", action="store_true", help="do not save (a dry run of the steps)")


def _add_order(p):
    p.add_argument("--order", type=int, default=4, choices=range(2, 7), metavar="{2..6}",
                   help="SH order of the bakes (bands; default 4)")


def _add_bake(p, rays_flag="--rays"):
    _add_order(p)
    p.add_argument(rays_flag, dest="rays", type=int, default=256, metavar="N",
                   help="rays per vertex of the visibility bake (default 256)")
    p.add_argument("--per-vertex", action="store_true",
                   help="bake every mesh per vertex (default: as the panel does, the file's Refine Large Faces: "
                        "meshes with edges over Max Edge are baked on refined copies)")


def _add_volumes(p, rays_flag="--rays"):
    p.add_argument(rays_flag, dest="probe_rays", type=int, default=256, metavar="N",
                   help="rays per probe of the SH volume bake (default 256)")


def _add_fit(p):
    p.add_argument("--spheres", type=int, default=24, metavar="N",
                   help="shadow spheres per Dynamic or Static-moving mesh (default 24)")


def _add_render(p):
    p.add_argument("--out", default="//shlight_####", metavar="PATH",
                   help="output path; '#' become the frame number, '//' is the .blend's folder "
                        "(default //shlight_####)")
    p.add_argument("--start", type=int, default=None, metavar="FRAME", help="first frame (default: the scene's)")
    p.add_argument("--end", type=int, default=None, metavar="FRAME",
                   help="last frame (default: the first frame, one image)")
    p.add_argument("--format", default="PNG", choices=("PNG", "OPEN_EXR"),
                   help="PNG (8-bit, the scene's view transform) or OPEN_EXR (32-bit linear)")
    p.add_argument("--light-model", default=None, choices=("CAPS", "SH"),
                   help="distant-light model for the render (default: the file's setting)")


def build_parser():
    parser = argparse.ArgumentParser(
        prog=PROG, description="Bake and render shlight's SH soft shadows headless. Run "
                               "'%s COMMAND --help' for a command's options." % PROG)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    specs = (
        ("bake", "PRT visibility of every Static mesh and self PRT of every Static-moving mesh; then save",
         "Bake SH visibility as the panel's Bake Scene / Bake Self do: every Static mesh against the Static "
         "scene, every Static-moving mesh against itself, large-faced meshes on refined copies when the file's "
         "Refine Large Faces is on (the default). Then save the file.", (_add_bake, _add_save)),
        ("volumes", "bake every SH volume; then save",
         "Bake the probes of every SH Volume empty in the scene. Then save the file.",
         (_add_order, _add_volumes, _add_save)),
        ("fit", "fit shadow spheres to every Dynamic and Static-moving mesh; then save",
         "Fit shadow spheres (parented to the bones) to every Dynamic and Static-moving mesh. Then save the "
         "file.", (_add_fit, _add_save)),
        ("render", "render frames with SH shading from the scene camera",
         "Render frames with shlight's SH shading (offscreen, from the scene camera at the scene's "
         "resolution). The .blend is not changed.", (_add_render,)),
        ("all", "bake, volumes, fit, save, then render",
         "Run bake, volumes and fit, save the file, then render. Checks first that the scene has a camera, so "
         "a file that cannot be rendered is not baked.",
         (_add_bake, lambda p: _add_volumes(p, "--probe-rays"), _add_fit, _add_render, _add_save)),
    )
    for name, short, long, adders in specs:
        p = sub.add_parser(name, help=short, description=long)
        p.add_argument("blend", metavar="FILE.blend", help="the .blend file to open")
        for add in adders:
            add(p)
    return parser


# --------------------------------------------------------------------------- steps

def _select_only(objects):
    view_layer = bpy.context.view_layer
    for ob in view_layer.objects:
        ob.select_set(False)
    for ob in objects:
        ob.select_set(True)
    view_layer.objects.active = objects[0] if objects else None


def _run(label, op, **kwargs):
    """Run one operator; raises :class:`CommandError` with the operator's own message when it fails."""
    say(label)
    try:
        result = op(**kwargs)
    except RuntimeError as exc:  # an operator that reports an error raises it in scripts
        raise CommandError("%s failed: %s" % (label, str(exc).replace("Error: ", "", 1).strip())) from None
    if "FINISHED" not in result:
        raise CommandError("%s did not finish (%s)" % (label, ", ".join(sorted(result))))


def step_bake(scene, args):
    refine = {"refine": False} if getattr(args, "per_vertex", False) else {}   # unset: the scene's setting
    static = objects_with_role(scene, "STATIC")
    moving = objects_with_role(scene, "STATIC_MOVING")
    if not static and not moving:
        say("bake: no Static or Static-moving mesh, nothing to bake")
    if static:
        _select_only([])  # nothing selected: every Static object
        _run("bake: PRT visibility of %d Static mesh(es)" % len(static), bpy.ops.shlight.bake_visibility,
             mode="SCENE", order=args.order, rays=args.rays, **refine)
    if moving:
        _select_only(moving)
        _run("bake: self PRT of %d Static-moving mesh(es)" % len(moving), bpy.ops.shlight.bake_visibility,
             mode="SELF", order=args.order, rays=args.rays, **refine)


def step_volumes(scene, args):
    n = sum(1 for ob in scene.objects if ob.shlight.kind == "VOLUME")
    if not n:
        say("volumes: no SH volume in the scene, nothing to bake")
        return
    _select_only([])  # nothing selected: every volume
    _run("volumes: %d SH volume(s)" % n, bpy.ops.shlight.bake_volume, order=args.order, rays=args.probe_rays)


def step_fit(scene, args):
    meshes = objects_with_role(scene, "DYNAMIC") + objects_with_role(scene, "STATIC_MOVING")
    if not meshes:
        say("fit: no Dynamic or Static-moving mesh, nothing to fit")
    for i, ob in enumerate(meshes):
        _select_only([ob])
        _run("fit: %d spheres for %s (%d/%d)" % (args.spheres, ob.name, i + 1, len(meshes)),
             bpy.ops.shlight.fit_spheres, count=args.spheres)


def check_render(scene):
    if scene.camera is None:
        raise CommandError("the scene '%s' has no camera to render from: add a camera and make it the scene "
                           "camera (Scene Properties > Camera)" % scene.name)


def step_render(scene, args):
    check_render(scene)
    start = scene.frame_start if args.start is None else args.start
    end = start if args.end is None else args.end
    if end < start:
        raise CommandError("--end %d is before --start %d" % (end, start))
    if args.light_model:
        scene.shlight.light_model = args.light_model
    _run("render: frames %d to %d to %s" % (start, end, args.out), bpy.ops.shlight.render_preview,
         filepath=args.out, frame_start=start, frame_end=end, file_format=args.format)


STEPS = {"bake": (step_bake,), "volumes": (step_volumes,), "fit": (step_fit,), "render": (step_render,),
         "all": (step_bake, step_volumes, step_fit)}


def _save(args):
    path = os.path.abspath(args.save_as) if args.save_as else bpy.data.filepath
    try:
        if args.save_as:
            bpy.ops.wm.save_as_mainfile(filepath=path, check_existing=False)
        else:
            bpy.ops.wm.save_mainfile()
    except RuntimeError as exc:  # a read-only folder, a full disk
        raise CommandError("cannot save %s: %s" % (path, str(exc).replace("Error: ", "", 1).strip())) from None
    args.saved = path
    say("saved %s" % path)


def run_command(args):
    """Open the file and run ``args.command``; raises :class:`CommandError` on failure."""
    path = os.path.abspath(args.blend)
    if not os.path.isfile(path):
        raise CommandError("no such file: %s" % path)
    say("opening %s" % path)
    try:
        bpy.ops.wm.open_mainfile(filepath=path)
    except RuntimeError as exc:
        raise CommandError("cannot open %s: %s" % (path, str(exc).strip())) from None
    scene = bpy.context.scene
    if args.command == "all":
        check_render(scene)  # before any bake: a file that cannot be rendered is left as it was
    for step in STEPS[args.command]:
        step(scene, args)
    if args.command != "render" and not args.no_save:
        _save(args)
    if args.command == "all":
        step_render(bpy.context.scene, args)


def cli_main(argv):
    """The entry point of ``blender -c shlight``: ``argv`` are the arguments after it; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(list(argv))
    except SystemExit as exc:  # --help (0) or a usage error (2): argparse has printed why
        return exc.code if isinstance(exc.code, int) else 2
    args.saved = None       # the saved file's path, set by the save step
    try:
        run_command(args)
    except CommandError as exc:
        say("error: %s" % exc)
        if args.command != "render" and not args.saved:
            say("nothing was saved")
        return 1
    say("%s: done" % args.command)
    return 0


def register():
    """Register ``blender -c shlight`` (again after an earlier :func:`register`)."""
    global _handle
    unregister()
    _handle = bpy.utils.register_cli_command("shlight", cli_main)


def unregister():
    global _handle
    if _handle is not None:
        bpy.utils.unregister_cli_command(_handle)
        _handle = None
