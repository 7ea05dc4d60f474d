"""Scenes a user brings: every scene under ``../shared/assets/scenes`` and the bundled demo room, against Cycles.

Per scene, as a user would:

1. import it (File > Import > Wavefront OBJ; the bundled demo room through ``docs/examples/demo_scene.py``,
   without the walker) and set every imported mesh's role to Static (the panel's Role field);
2. what the shared files lack (``blender_tests/scene_fixtures_invariance.py``): their ceilings are opened to
   daylight (``open_top``: faces in the top 2% of the height facing down; the rooms are closed boxes a sun and
   sky could not enter), a camera inside the bounds at 85% of the way to a top corner looking across to the
   opposite lower quarter (24 mm), a 20 degree sun of 3 W/m^2 (Euler 35, 0, 40 degrees) and a constant sky
   (0.35, 0.42, 0.55); the demo room keeps its own camera, courtyard sky, sun and warm lamp;
3. bake the PRT scene bake as the panel's Bake Scene does (order 4, 256 rays, Refine Large Faces on: the
   meshes are baked as they come, large-faced ones on refined copies; ``bake_s``), draw frame 1 at 320x180 with the draw module (cap
   model, order 4), render Cycles direct light at the same size (CPU, 64 samples, max bounces 0), every mesh
   one white Diffuse BSDF (albedo 0.8) for both; ``cycles_mae_rel`` = mean |shlight - Cycles| / mean Cycles
   pixel over the pixels both cover (``docs/examples/demo_reference.mae_rel``);
3b. where that bake warns that the scene is mis-scaled (it was then baked per vertex), do what the warning says:
   set Scene Properties > Units > Unit Scale (to the unit the scene's own notes state, "Scale by 0.003 to get
   meters", else to the one the warning suggests) and bake again; the top-level figures are then these, the
   first ones go to ``as_imported`` (with its own ``flipped_mae_rel``), with ``scale_warning``,
   ``suggested_unit_scale``, ``known_unit_scale`` and ``fix``. One Cycles image serves both (Cycles does not
   read the Unit Scale; the shared scenes have a sun and a sky only);
4. flip the winding of a random half of the faces of every Static mesh (seed 0), bake and draw again:
   ``flipped_mae_rel`` against the same Cycles image (Cycles shades both sides of a diffuse face alike);
5. where ``cycles_mae_rel`` is above 5%: the error per light (the sun alone, the sky alone, the lamps alone,
   against Cycles renders with the same light alone; ``mae_rel_of_full`` is over the full image's mean pixel,
   so the lights' shares add up), per surface (the five objects whose pixels carry the most absolute error, and
   the share on pixels where the camera sees a face's back: flipped or single-sided walls, issue 18 trap 1),
   and ``refined``: the same with the meshes' edges split to 3% of the scene's diagonal (how much the per-vertex
   visibility's interpolation over large triangles carries), so the note can say which light or surface
   carries it. Every scene also reports ``fully_blocked_vertices`` and ``buried_vertices`` (vertices whose rays
   mostly start inside geometry, issue 18 trap 4: they bake as fully blocked and darken their triangles).

``--scenes a,b`` limits the run; ``--samples`` sets Cycles' samples. Prints ONE JSON object as the last line:
``{"scenes": {name: {"cycles_mae_rel", "flipped_mae_rel", "bake_s", "as_imported": {...}, ...}}, ...}`` (Cycles' own output goes to
stderr).
"""
import argparse
import json
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "blender_tests"), os.path.join(ROOT, "docs", "examples")]

import bpy  # noqa: E402

bpy.ops.wm.read_factory_settings(use_empty=True)
import shlight_addon  # noqa: E402

shlight_addon.register()
import numpy as np  # noqa: E402

import scene_fixtures_invariance as fx  # noqa: E402
from demo_reference import first_hit_owner, mae_rel, render_cycles, white_diffuse  # noqa: E402
from helpers import _init_gpu, select_only, shared_asset  # noqa: E402
from shlight_addon.blender import draw, offscreen  # noqa: E402

SIZE = (320, 180)
ORDER, RAYS = 4, 256
TARGET = 0.05


def scene_names():
    folder = os.path.dirname(fx.shared_scene_path("holodeck"))
    root = os.path.dirname(folder)
    return ["demo_room"] + sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d)))


def load(name):
    """Build scene ``name``; returns its Static mesh objects."""
    if name == "demo_room":
        room, _crates = fx.demo_room(crates=())
        return [room]
    return fx.shared_scene(name)


def flip_half(objects, seed=0):
    """Reverse the winding of a random half of the faces of each mesh (bmesh, normals follow)."""
    import bmesh
    rng = np.random.default_rng(seed)
    for ob in objects:
        bm = bmesh.new()
        bm.from_mesh(ob.data)
        faces = [f for f, pick in zip(bm.faces, rng.random(len(bm.faces)) < 0.5) if pick]
        bmesh.ops.reverse_faces(bm, faces=faces)
        bm.to_mesh(ob.data)
        bm.free()
        ob.data.update()
    bpy.context.view_layer.update()


def bake(objects):
    select_only([])
    t = time.perf_counter()
    # the panel's Bake Scene: meshes with edges over 1 m are baked on refined copies (no edge splitting here)
    assert bpy.ops.shlight.bake_visibility(order=ORDER, rays=RAYS, mode="SCENE") == {"FINISHED"}   # the scene's setting
    return time.perf_counter() - t


def ours():
    scene = bpy.context.scene
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, *SIZE)
    st = draw.DrawSettings(ORDER, "HDE", "SHADED", "CAPS")
    rgba, depth, report = offscreen.render_offscreen(dg, view, proj, SIZE[0], SIZE[1], st)
    return rgba, depth, report


def lights_only(kind):
    """Keep only the sun (``SUN``), only the sky (``WORLD``) or only the lamps (``LAMPS``); returns an undo."""
    scene = bpy.context.scene
    saved = []
    for ob in scene.objects:
        if ob.type == "LIGHT":
            keep = (ob.data.type == "SUN") == (kind == "SUN") and kind != "WORLD"
            saved.append((ob, ob.data.energy))
            if not keep:
                ob.data.energy = 0.0
    bg = scene.world.node_tree.nodes.get("Background") if scene.world else None
    strength = bg.inputs["Strength"].default_value if bg is not None else None
    if bg is not None and kind != "WORLD":
        bg.inputs["Strength"].default_value = 0.0

    def restore():
        for ob, e in saved:
            ob.data.energy = e
        if bg is not None:
            bg.inputs["Strength"].default_value = strength
    return restore


def error_by_light(tmp, samples, full_mean):
    """Per light (alone in both renderers): its error as a share of the full image's mean pixel
    (``mae_rel_of_full``: the lights' shares add up to about the scene's error) and against its own mean."""
    out = {}
    scene = bpy.context.scene
    for kind in ("SUN", "WORLD", "LAMPS"):
        if kind == "LAMPS" and not any(o.type == "LIGHT" and o.data.type != "SUN" for o in scene.objects):
            continue
        restore = lights_only(kind)
        try:
            cyc = render_cycles(scene, os.path.join(tmp, "light.exr"), samples=samples, seed=0)
            rgba, depth, _r = ours()
            mask = (depth < 1.0) & (cyc[..., 3] > 0.999)
            out[kind.lower()] = {
                "mae_rel_of_full": round(float(np.abs(rgba[..., :3] - cyc[..., :3])[mask].mean()) / full_mean, 4),
                "mae_rel_own": round(mae_rel(rgba, depth, cyc)[0], 4)}
        finally:
            restore()
    return out


def error_by_surface(objects, rgba, depth, cyc, top=5):
    scene = bpy.context.scene
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, *SIZE)
    own = first_hit_owner(objects, view, proj, *SIZE)
    mask = (depth < 1.0) & (cyc[..., 3] > 0.999)
    err = np.abs(rgba[..., :3] - cyc[..., :3]).mean(-1)
    total = float(err[mask].sum()) or 1.0
    rows = []
    for i in np.unique(own[mask & (own >= 0)]):
        m = mask & (own == i)
        rows.append((float(err[m].sum()) / total, objects[i].name, int(m.sum()),
                     float(err[m].mean() / max(cyc[..., :3][m].mean(), 1e-12))))
    rows.sort(reverse=True)
    out = [{"object": n, "share_of_error": round(s, 3), "pixels": p, "mae_rel_own": round(r, 4)}
           for s, n, p, r in rows[:top]]
    back = back_facing_pixels(objects, view, proj) & mask
    facing = {"back_facing_pixels": int(back.sum()),
              "share_of_error_on_back_faces": round(float(err[back].sum()) / total, 3),
              "mae_rel_back_faces": round(float(err[back].mean() / max(cyc[..., :3][back].mean(), 1e-12)), 4)
              if back.any() else None,
              "mae_rel_front_faces": round(float(err[mask & ~back].mean()
                                                 / max(cyc[..., :3][mask & ~back].mean(), 1e-12)), 4)}
    return out, facing


def back_facing_pixels(objects, view, proj):
    """``(H, W) bool``: the camera sees the back of the face its ray hits first (Embree, the evaluated meshes)."""
    from demo_reference import camera_rays
    from shlight_addon.bake.ray_engine import RayScene
    from shlight_addon.blender.scene_arrays import concatenate, evaluated_mesh_arrays
    dg = bpy.context.evaluated_depsgraph_get()
    v, t, _o = concatenate([evaluated_mesh_arrays(ob, dg) for ob in objects])
    origins, dirs = camera_rays(view, proj, *SIZE)
    prim, _t, back = RayScene(v, t).intersect(origins, dirs)
    return (back & (prim >= 0)).reshape(SIZE[1], SIZE[0])


def refined_error(objects, cyc):
    """The same comparison with the meshes' edges split to at most 3% of the scene's diagonal
    (``demo_reference.refine_mesh``, as ``make demo`` does to its room): how much of the error the per-vertex
    visibility's interpolation over large triangles carries. Leaves the meshes as they were."""
    from demo_reference import refine_mesh
    lo, hi = fx.world_bounds(objects)
    edge = 0.03 * float(np.linalg.norm(hi - lo))
    saved = [(ob, ob.data) for ob in objects]
    for ob in objects:
        ob.data = ob.data.copy()
        refine_mesh(ob, edge)
    bake_s = bake(objects)
    rgba, depth, _r = ours()
    out = {"max_edge": round(edge, 3), "vertices": int(sum(len(o.data.vertices) for o in objects)),
           "bake_s": round(bake_s, 2), "cycles_mae_rel": round(mae_rel(rgba, depth, cyc)[0], 4)}
    for ob, mesh in saved:
        ob.data = mesh
    bake(objects)
    return out


def vertex_health(objects, rays=64):
    """Of the baked vertices: the share baked fully blocked (open fraction < 1%) and the share that is buried
    (more than half of ``rays`` full-sphere rays from it first hit a back face: inside other geometry, issue 18
    trap 4), measured with Embree on the evaluated meshes."""
    from shlight_addon.bake.ray_engine import RayScene
    from shlight_addon.blender import prt_storage
    from shlight_addon.blender.scene_arrays import concatenate, evaluated_mesh_arrays
    from shlight_addon.sh.basis import SQRT_4PI
    from shlight_addon.sh.sampling import fibonacci_sphere
    dg = bpy.context.evaluated_depsgraph_get()
    arrays = [evaluated_mesh_arrays(ob, dg) for ob in objects]
    v, t, _o = concatenate(arrays)
    # the bake's holder: a refined copy (large faces) or the mesh itself
    dc = np.concatenate([prt_storage.read_visibility(getattr(ob.data, "shl_refined", None) or ob.data)[:, 0]
                         for ob in objects]) / SQRT_4PI
    normals = np.concatenate([a.normals for a in arrays])
    scene = RayScene(v, t)
    dirs = fibonacci_sphere(rays)
    buried = 0
    for lo in range(0, len(v), 4096):
        p = v[lo:lo + 4096] + 1e-4 * float(np.ptp(v, axis=0).max()) * normals[lo:lo + 4096]
        _prim, _t, back = scene.intersect(np.repeat(p, rays, 0), np.tile(dirs, (len(p), 1)))
        buried += int((back.reshape(len(p), rays).mean(1) > 0.5).sum())
    return {"fully_blocked_vertices": round(float(np.mean(dc < 0.01)), 4),
            "buried_vertices": round(buried / max(len(v), 1), 4)}


def scale_warning():
    """The mis-scale warning the panel's Bake Scene would give the selection (None: none), and the Unit Scale it
    suggests (``prt_refined.scale_problem``'s "try X")."""
    import re
    from shlight_addon.blender import prt_refined
    from shlight_addon.blender.ops_bake import make_bake_job
    job = make_bake_job(bpy.context, "SCENE", ORDER, RAYS, refine=prt_refined.scene_options(bpy.context.scene))
    for level, text in job.notes:
        m = re.search(r"Unit Scale to its metres per unit \(try ([0-9.eE+-]+):", text)
        if level == "WARNING" and m:
            return text, float(m.group(1))
    return None, None


def known_unit(name):
    """Metres per unit stated in the scene folder's own notes ("Scale by 0.003 to get meters"), else None."""
    import re
    if name == "demo_room":
        return None
    folder = os.path.dirname(fx.shared_scene_path(name))
    for f in sorted(os.listdir(folder)):
        if f.endswith(".txt"):
            with open(os.path.join(folder, f), errors="replace") as fh:
                m = re.search(r"[Ss]cale by ([0-9.]+) to get met(?:er|re)s", fh.read())
            if m:
                return float(m.group(1))
    return None


def measure(objects, cyc):
    """Bake (the panel's Bake Scene), draw frame 1; returns (figures, rgba, depth)."""
    bake_s = bake(objects)
    rgba, depth, report = ours()
    err, mean, n = mae_rel(rgba, depth, cyc)
    out = {"cycles_mae_rel": round(err, 4), "bake_s": round(bake_s, 2), "mean_cycles_pixel": round(mean, 5),
           "pixels": n, "unit_scale": bpy.context.scene.unit_settings.scale_length,
           "refined_copies": sum(1 for o in objects if getattr(o.data, "shl_refined", None) is not None),
           "drawn_vertices": int(sum(len((getattr(o.data, "shl_refined", None) or o.data).vertices)
                                     for o in objects)),
           "draw_warnings": sorted(set(report.warnings))[:8]}
    out.update(vertex_health(objects))
    return out, rgba, depth, mean


def flipped(objects, cyc):
    bake_s = bake(objects)
    frgba, fdepth, _r = ours()
    return round(mae_rel(frgba, fdepth, cyc)[0], 4), round(bake_s, 2)


def run_scene(name, tmp, samples):
    """As imported; where the bake warns that the scene is mis-scaled, again at the Unit Scale the scene's own
    notes state (else the one the warning suggests): the top-level figures are the ones the user ends up with,
    ``as_imported`` the first ones. Cycles ignores the Unit Scale (sun and sky only in the shared scenes), so
    one Cycles image serves both."""
    t0 = time.perf_counter()
    objects = load(name)
    scene = bpy.context.scene
    white = white_diffuse()
    for ob in objects:
        ob.data.materials.clear()
        ob.data.materials.append(white)
    scene.render.resolution_x, scene.render.resolution_y = SIZE
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.exposure = 0.0
    select_only([])
    warning, suggested = scale_warning()
    t_c = time.perf_counter()
    cyc = render_cycles(scene, os.path.join(tmp, "%s.exr" % name), samples=samples, seed=0)
    cycles_s = time.perf_counter() - t_c
    first, rgba, depth, mean = measure(objects, cyc)
    common = {"cycles_s": round(cycles_s, 1), "vertices": int(sum(len(o.data.vertices) for o in objects)),
              "triangles": int(sum(sum(len(p.vertices) - 2 for p in o.data.polygons) for o in objects)),
              "objects": len(objects)}
    out = dict(first)
    if warning:
        known = known_unit(name)
        fix = known or suggested
        out = {"as_imported": first, "scale_warning": warning, "suggested_unit_scale": suggested,
               "known_unit_scale": known, "fix": "Unit Scale %g (%s)" % (
                   fix, "the scene's notes" if known else "the warning's suggestion")}
        scene.unit_settings.scale_length = fix
        assert scale_warning()[0] is None, "still warned at Unit Scale %g" % fix
        fixed, rgba, depth, mean = measure(objects, cyc)
        out.update(fixed)
    out.update(common)
    if out["cycles_mae_rel"] > TARGET:
        out["error_by_surface"], out["error_by_facing"] = error_by_surface(objects, rgba, depth, cyc)
        out["error_by_light"] = error_by_light(tmp, samples, mean)
        out["refined"] = refined_error(objects, cyc)
    flip_half(objects)
    out["flipped_mae_rel"], out["flipped_bake_s"] = flipped(objects, cyc)
    if warning:
        scene.unit_settings.scale_length = 1.0
        out["as_imported"]["flipped_mae_rel"], out["as_imported"]["flipped_bake_s"] = flipped(objects, cyc)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", default="")
    ap.add_argument("--samples", type=int, default=64)
    args = ap.parse_args()
    _init_gpu()
    names = [s for s in args.scenes.split(",") if s] or scene_names()
    saved = os.dup(1)
    os.dup2(2, 1)
    results = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for name in names:
                results[name] = run_scene(name, tmp, args.samples)
                print("bench_scenes: %s %s" % (name, json.dumps(results[name])), file=sys.stderr)
    finally:
        os.dup2(saved, 1)
    print(json.dumps({"device": "llvmpipe (CPU GL), Cycles CPU", "size": list(SIZE), "order": ORDER,
                      "rays": RAYS, "cycles_samples": args.samples, "light_model": "CAPS",
                      "metric": "mean |shlight - Cycles| / mean Cycles pixel, linear RGB, direct light only",
                      "scenes": results}))


if __name__ == "__main__":
    main()
