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
   carries it; ``error_budget`` splits it further: Cycles' own noise at ``--samples`` (two seeds), the
   per-pixel order-4 shading (visibility baked at every pixel's hit point, shaded by the CPU reference with the
   same lighting: the error a perfect per-vertex bake would leave), per region (floor, walls, other); per
   light ``per_pixel_order4`` and for the sun ``exact_sun`` (its cap ray traced per pixel, no SH: whether
   both renderers see the same sun and blockers). Every scene also reports ``fully_blocked_vertices`` (front
   side), ``fully_blocked_both_sides`` and ``buried_vertices`` (vertices whose rays mostly start inside
   geometry, issue 18 trap 4: they bake as fully blocked and darken their triangles).
6. ``--reference-samples N``: the final frame also against a Cycles render of N samples
   (``vs_reference_samples``: how much of ``cycles_mae_rel`` is the 64-sample image's own noise).

``--scenes a,b`` limits the run; ``--samples`` sets Cycles' samples (the figures' reference). Prints ONE JSON object as the last line:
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
#: white diffuse of both renderers; rays of the per-pixel bake; samples in each sun's cap (exact_sun)
ALBEDO, PIXEL_RAYS, SUN_SAMPLES = 0.8, 512, 128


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


def error_by_light(tmp, samples, full_mean, points=None):
    """Per light (alone in both renderers): its error as a share of the full image's mean pixel
    (``mae_rel_of_full``: the lights' shares add up to about the scene's error) and against its own mean.
    With ``points`` (:func:`pixel_points`): per light also ``per_pixel_order4`` (:func:`per_pixel_order4`:
    what a perfect per-vertex bake would leave, order 4, the same lighting model) and, for the sun,
    ``exact_sun`` (:func:`exact_sun`: the sun's cap ray traced per pixel, no SH: checks that the sun and its
    blockers are the same for both renderers; what is left is Cycles' noise)."""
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
            row = out[kind.lower()] = {
                "mae_rel_of_full": round(float(np.abs(rgba[..., :3] - cyc[..., :3])[mask].mean()) / full_mean, 4),
                "mae_rel_own": round(mae_rel(rgba, depth, cyc)[0], 4),
                "bias_own": round(float((rgba[..., :3] - cyc[..., :3])[mask].mean()
                                        / max(cyc[..., :3][mask].mean(), 1e-12)), 4)}
            if points is not None:
                row["per_pixel_order4"] = compare_on_points(per_pixel_order4(points), cyc, points, rgba)
                if kind == "SUN":
                    row["exact_sun"] = compare_on_points(exact_sun(points), cyc, points, rgba)
        finally:
            restore()
    return out


def pixel_points(objects, view, proj, rays=PIXEL_RAYS):
    """The camera's first hits (Embree, the evaluated meshes): ``dict(index (P,) flat pixel, points (P, 3),
    normals (P, 3) unit, towards the camera, vis (P, K) order-4 visibility baked at the hit point on the
    seen side with ``rays`` rays)``, the baked visibility a perfect per-vertex bake would interpolate to."""
    from demo_reference import camera_rays
    from shlight_addon.bake.ray_engine import RayScene
    from shlight_addon.bake.visibility_bake import VisibilityBake
    from shlight_addon.blender.scene_arrays import concatenate, evaluated_mesh_arrays
    dg = bpy.context.evaluated_depsgraph_get()
    v, t, _o = concatenate([evaluated_mesh_arrays(ob, dg) for ob in objects])
    origins, dirs = camera_rays(view, proj, *SIZE)
    rs = RayScene(v, t)
    prim, dist, _back = rs.intersect(origins, dirs)
    index = np.flatnonzero(prim >= 0)
    points = origins[index] + dirs[index] * dist[index, None]
    tri = np.asarray(v, np.float64)[np.asarray(t)[prim[index]]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    n[np.einsum("ij,ij->i", n, dirs[index]) > 0] *= -1.0
    vis = VisibilityBake(rs, points, n, ORDER, rays, seed=1).run()
    return {"index": index, "points": points, "normals": n, "vis": vis, "ray_scene": rs}


def per_pixel_order4(points):
    """``(P, 3)``: the CPU reference shading (``shading.reference.shade``, the scene's lighting as drawn: the cap
    model at order 4, white 0.8) with the order-4 visibility baked at each pixel's own hit point."""
    from shlight_addon.blender.lighting_arrays import scene_lighting
    from shlight_addon.shading import reference
    dg = bpy.context.evaluated_depsgraph_get()
    lit = scene_lighting(bpy.context.scene, dg, ORDER, "CAPS").lighting
    return reference.shade(points["points"], points["normals"], np.full(3, ALBEDO), lit, ORDER,
                           vis_static=points["vis"])


def exact_sun(points, samples=SUN_SAMPLES):
    """``(P, 3)``: the scene's suns ray traced per pixel (``samples`` uniform directions in each sun's cap of
    half-angle angle/2, radiance E / (pi sin^2 half), every face a blocker whichever side is hit), white 0.8:
    the direct sunlight with no SH; against Cycles it shows whether both see the same sun and blockers."""
    rng = np.random.default_rng(0)
    p, n, rs = points["points"], points["normals"], points["ray_scene"]
    origins = (p + n * rs.ray_epsilon()).astype(np.float32)
    out = np.zeros((len(p), 3))
    for ob in bpy.context.scene.objects:
        if ob.type != "LIGHT" or ob.data.type != "SUN" or ob.data.energy == 0.0:
            continue
        z = np.array(ob.matrix_world)[:3, 2]
        z /= np.linalg.norm(z)
        half = max(0.5 * float(ob.data.angle), 1e-3)
        a1 = np.cross(z, (1.0, 0.0, 0.0) if abs(z[0]) < 0.9 else (0.0, 1.0, 0.0))
        a1 /= np.linalg.norm(a1)
        a2 = np.cross(z, a1)
        cos_t = 1.0 - rng.random(samples) * (1.0 - np.cos(half))
        sin_t, phi = np.sqrt(1.0 - cos_t ** 2), 2.0 * np.pi * rng.random(samples)
        dirs = cos_t[:, None] * z + sin_t[:, None] * (np.cos(phi)[:, None] * a1 + np.sin(phi)[:, None] * a2)
        acc = np.zeros(len(p))
        for d in dirs:
            prim, _t, _b = rs.intersect(origins, np.broadcast_to(d, p.shape).astype(np.float32))
            acc += np.clip(n @ d, 0.0, None) * (prim < 0)
        radiance = np.array(ob.data.color[:3]) * ob.data.energy / (np.pi * np.sin(half) ** 2)
        omega = 2.0 * np.pi * (1.0 - np.cos(half))
        out += (acc / samples * omega)[:, None] * radiance[None]
    return ALBEDO / np.pi * out


def camera_points(objects):
    scene = bpy.context.scene
    view, proj = offscreen.camera_matrices(scene, bpy.context.evaluated_depsgraph_get(), *SIZE)
    return pixel_points(objects, view, proj)


def regions(objects, points, tolerance=0.02):
    """Pixels by surface kind, from the hit points: ``floor`` (facing up, in the bottom ``tolerance`` of the
    scene's height), ``walls`` (vertical, within ``tolerance`` of the scene's extent of a side in x or y),
    ``other`` (furniture, door, ceiling edges, ...)."""
    lo, hi = fx.world_bounds(objects)
    ext = hi - lo
    p, n = points["points"], points["normals"]
    floor = (n[:, 2] > 0.9) & (p[:, 2] < lo[2] + tolerance * ext[2])
    side = np.zeros(len(p), bool)
    for axis in (0, 1):
        side |= (p[:, axis] < lo[axis] + tolerance * ext[axis]) | (p[:, axis] > hi[axis] - tolerance * ext[axis])
    walls = ~floor & (np.abs(n[:, 2]) < 0.1) & side
    return {"floor": floor, "walls": walls, "other": ~floor & ~walls}


def error_budget(objects, tmp, samples, cyc, rgba, points, reference=None):
    """What the error is made of, all lights: ``cycles_noise`` (two seeds' MAE over their mean, and that over
    sqrt 2: about what Cycles' own noise adds to ``cycles_mae_rel``), ``per_pixel_order4`` (the order-4
    shading with visibility baked at every pixel's hit point: the error that stays with a perfect per-vertex
    bake; ``ours_mae_rel_own`` the drawn frame on the same pixels), and per region (:func:`regions`) the share
    of the drawn frame's error and of the per-pixel one's, and their error over the region's mean pixel."""
    from demo_reference import noise_floor
    scene = bpy.context.scene
    cyc2 = render_cycles(scene, os.path.join(tmp, "seed1.exr"), samples=samples, seed=1)
    seed_to_seed = noise_floor(cyc, cyc2)
    oracle = per_pixel_order4(points)
    idx = points["index"]
    c = cyc[..., :3].reshape(-1, 3)[idx]
    keep = cyc[..., 3].reshape(-1)[idx] > 0.999
    drawn = rgba[..., :3].reshape(-1, 3)[idx]
    e_drawn, e_px = np.abs(drawn - c).mean(1), np.abs(oracle - c).mean(1)
    by_region = {}
    for name, m in regions(objects, points).items():
        m = m & keep
        if not m.any():
            continue
        mean = max(float(c[m].mean()), 1e-12)
        by_region[name] = {"pixels": int(m.sum()),
                           "share_of_error": round(float(e_drawn[m].sum() / e_drawn[keep].sum()), 3),
                           "mae_rel_own": round(float(e_drawn[m].mean()) / mean, 4),
                           "per_pixel_order4_share": round(float(e_px[m].sum() / e_px[keep].sum()), 3),
                           "per_pixel_order4_mae_rel_own": round(float(e_px[m].mean()) / mean, 4)}
    out = {"cycles_noise": {"seed_to_seed": round(seed_to_seed, 4),
                            "single_image": round(seed_to_seed / np.sqrt(2.0), 4)},
           "per_pixel_order4": compare_on_points(oracle, cyc, points, rgba),
           "by_region": by_region, "pixel_rays": PIXEL_RAYS}
    if reference is not None:
        out["per_pixel_order4_vs_reference_samples"] = compare_on_points(oracle, reference, points, rgba)
    return out


def compare_on_points(values, cyc, points, rgba):
    """``values (P, 3)`` at :func:`pixel_points` against Cycles over the pixels Cycles covers: ``mae_rel_own``
    and ``bias_own`` (mean signed difference), over the mean Cycles pixel there, and ``ours_mae_rel_own``:
    the drawn frame on the same pixels."""
    idx = points["index"]
    c = cyc[..., :3].reshape(-1, 3)[idx]
    keep = cyc[..., 3].reshape(-1)[idx] > 0.999
    mean = max(float(c[keep].mean()), 1e-12)
    ours_px = rgba[..., :3].reshape(-1, 3)[idx]
    return {"mae_rel_own": round(float(np.abs(values[keep] - c[keep]).mean()) / mean, 4),
            "bias_own": round(float((values[keep] - c[keep]).mean()) / mean, 4),
            "ours_mae_rel_own": round(float(np.abs(ours_px[keep] - c[keep]).mean()) / mean, 4)}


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
    """Of the baked vertices: the share baked fully blocked (open fraction < 1%; ``fully_blocked_vertices``
    the front side, around the stored normal, ``fully_blocked_both_sides`` both) and the share that is buried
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
    holders = [getattr(ob.data, "shl_refined", None) or ob.data for ob in objects]
    dc = np.concatenate([prt_storage.read_visibility(h)[:, 0] for h in holders]) / SQRT_4PI
    back = [prt_storage.read_visibility(h, side="BACK") for h in holders]
    dc_back = np.concatenate([b[:, 0] for b in back]) / SQRT_4PI if all(b is not None for b in back) else None
    normals = np.concatenate([a.normals for a in arrays])
    scene = RayScene(v, t)
    dirs = fibonacci_sphere(rays)
    buried = 0
    for lo in range(0, len(v), 4096):
        p = v[lo:lo + 4096] + 1e-4 * float(np.ptp(v, axis=0).max()) * normals[lo:lo + 4096]
        _prim, _t, back = scene.intersect(np.repeat(p, rays, 0), np.tile(dirs, (len(p), 1)))
        buried += int((back.reshape(len(p), rays).mean(1) > 0.5).sum())
    out = {"fully_blocked_vertices": round(float(np.mean(dc < 0.01)), 4),
           "buried_vertices": round(buried / max(len(v), 1), 4)}
    if dc_back is not None:
        # both hemispheres closed: a point no side of which sees out (inside solids, cavities, contacts)
        out["fully_blocked_both_sides"] = round(float(np.mean((dc < 0.01) & (dc_back < 0.01))), 4)
    return out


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


def run_scene(name, tmp, samples, reference_samples=0):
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
    reference = None
    if reference_samples:
        t_r = time.perf_counter()
        reference = render_cycles(scene, os.path.join(tmp, "%s_ref.exr" % name), samples=reference_samples, seed=2)
        reference_s = time.perf_counter() - t_r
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
    if reference is not None:
        # the same frame against a Cycles render of many samples: how much of cycles_mae_rel is the
        # 64-sample reference's own noise (cycles_noise_mae_rel: the 64-sample image against this one)
        out["vs_reference_samples"] = {
            "samples": reference_samples, "cycles_s": round(reference_s, 1),
            "cycles_mae_rel": round(mae_rel(rgba, depth, reference)[0], 4),
            "cycles_noise_mae_rel": round(mae_rel(cyc, depth, reference)[0], 4)}
    if out["cycles_mae_rel"] > TARGET:
        out["error_by_surface"], out["error_by_facing"] = error_by_surface(objects, rgba, depth, cyc)
        points = camera_points(objects)
        out["error_by_light"] = error_by_light(tmp, samples, mean, points)
        out["error_budget"] = error_budget(objects, tmp, samples, cyc, rgba, points, reference)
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
    ap.add_argument("--reference-samples", type=int, default=0,
                    help="also compare against a Cycles render of this many samples (0: off)")
    args = ap.parse_args()
    _init_gpu()
    names = [s for s in args.scenes.split(",") if s] or scene_names()
    saved = os.dup(1)
    os.dup2(2, 1)
    results = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for name in names:
                results[name] = run_scene(name, tmp, args.samples, args.reference_samples)
                print("bench_scenes: %s %s" % (name, json.dumps(results[name])), file=sys.stderr)
    finally:
        os.dup2(saved, 1)
    print(json.dumps({"device": "llvmpipe (CPU GL), Cycles CPU", "size": list(SIZE), "order": ORDER,
                      "rays": RAYS, "cycles_samples": args.samples, "light_model": "CAPS",
                      "metric": "mean |shlight - Cycles| / mean Cycles pixel, linear RGB, direct light only",
                      "scenes": results}))


if __name__ == "__main__":
    main()
