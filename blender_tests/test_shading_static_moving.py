"""Static-moving receivers: an object with its *self* PRT bake (object space, mode SELF), then rotated,
translated and scaled. The shader turns the bake to world per vertex (SH rotation in the vertex shader).

Checks: (1) GPU offscreen == CPU reference (``reference.prt_to_world`` + ``shade``) within 1e-3 of the
unoccluded value; (2) the CPU shading at a few shadowed vertices against an independent quadrature
(Embree rays from the point against the moved mesh, the same SH lighting radiance) within 5% of the
unoccluded value, while the *unrotated* bake misses by more than that (the check can fail).
"""
import bpy
import numpy as np
from mathutils import Matrix, Vector

from helpers import make_mesh_object, require_gpu
from shlight_addon.bake.ray_engine import RayScene
from shlight_addon.blender import draw, lighting_arrays, offscreen, prt_storage
from shlight_addon.sh.basis import eval_basis
from shlight_addon.sh.sampling import fibonacci_sphere
from shlight_addon.shading import reference
from test_shading_gpu import camera_hits

W, H = 80, 64
ALBEDO = (0.8, 0.7, 0.6)


def _grid(origin, u, v, nu, nv):
    a, b = np.meshgrid(np.arange(nu + 1), np.arange(nv + 1), indexing="ij")
    pts = (np.asarray(origin, float)[None, None] + a[..., None] / nu * np.asarray(u, float)
           + b[..., None] / nv * np.asarray(v, float)).reshape(-1, 3)
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    return pts, quads


def _shelter(scene):
    """One mesh: a 2x2 m ground (+z), a wall at y = 2 facing -y and a roof over the back half facing -z."""
    parts = [_grid((0, 0, 0), (2, 0, 0), (0, 2, 0), 12, 12),
             _grid((0, 2, 0), (2, 0, 0), (0, 0, 1.2), 12, 6),
             _grid((0, 1.1, 1.2), (0, 0.9, 0), (2, 0, 0), 5, 12)]
    verts, faces, off = [], [], 0
    for p, q in parts:
        verts.append(p); faces.append(q + off); off += len(p)
    ob = make_mesh_object("Shelter", np.concatenate(verts), np.concatenate(faces))
    ob.shlight.role = "STATIC_MOVING"
    mat = bpy.data.materials.new("Sand")
    mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = ALBEDO + (1,)
    ob.data.materials.append(mat)
    world = bpy.data.worlds.new("W")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.25, 0.3, 0.35, 1)
    scene.world = world
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 3.0
    sun.data.angle = np.radians(40)
    sun.rotation_euler = (0.5, 0.3, 0.9)
    scene.collection.objects.link(sun)
    return ob


def _move_and_frame(scene, ob):
    ob.rotation_euler = (0.35, -0.25, 1.1)
    ob.location = (1.0, -2.0, 0.5)
    ob.scale = (1.25, 1.25, 1.25)
    bpy.context.view_layer.update()
    m = ob.matrix_world.copy()
    eye, target = m @ Vector((1.0, -2.2, 3.2)), m @ Vector((1.0, 1.2, 0.3))
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = eye
    cam.rotation_euler = (target - eye).to_track_quat("-Z", "Y").to_euler()
    scene.collection.objects.link(cam)
    scene.camera = cam
    bpy.context.view_layer.update()
    return np.array(m)


def _bake_self(ob):
    for o in bpy.context.selected_objects:
        o.select_set(False)
    ob.select_set(True)
    bpy.context.view_layer.objects.active = ob
    assert bpy.ops.shlight.bake_visibility(mode="SELF", order=4, rays=1024) == {"FINISHED"}
    assert prt_storage.read_meta(ob.data)["mode"] == "SELF"


def _quadrature(points, normals, verts_world, tris, lighting, n_dirs=20000):
    """albedo/pi * sum L(w) V(w) max(0, n.w) 4pi/N, V by Embree rays against the moved mesh."""
    rs = RayScene(verts_world, tris)
    d = fibonacci_sphere(n_dirs)
    radiance = eval_basis(d, 4) @ lighting.distant  # (N, 3): the same SH lighting, evaluated
    out = []
    for p, n in zip(points, normals):
        cos = d @ n
        up = cos > 0
        hit = rs.occluded(np.repeat((p + 1e-4 * n)[None], up.sum(), 0), d[up])
        w = cos[up] * ~hit * (4 * np.pi / n_dirs)
        out.append(np.asarray(ALBEDO) / np.pi * (w @ radiance[up]))
    return np.array(out)


def test_static_moving_self_bake_gpu_cpu_and_quadrature(blank):
    require_gpu()
    scene = blank
    ob = _shelter(scene)
    # the per-vertex self bake, whose attributes the CPU reference reads on the mesh's own corners (with Contacts
    # the wall's foot on the ground would be baked on a refined copy)
    scene.shl_refine.contacts = False
    _bake_self(ob)  # baked at the identity, then moved: the bake is in object space
    m = _move_and_frame(scene, ob)
    rot = m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0)
    dg = bpy.context.evaluated_depsgraph_get()
    lit = lighting_arrays.scene_lighting(scene, dg, 4).lighting
    vis_obj = prt_storage.read_visibility(ob.data).astype(np.float64)
    # (1) GPU against the CPU reference, pixel by pixel
    view, proj = offscreen.camera_matrices(scene, dg, W, H)
    rgba, depth, report = offscreen.render_offscreen(dg, view, proj, W, H, draw.DrawSettings(4, "HDE", "SHADED"))
    assert report.objects == 1 and not [w for w in report.warnings if "Shelter" in w], report.warnings
    hits = camera_hits([ob], view, proj, W, H)
    back_obj = prt_storage.read_visibility(ob.data, side="BACK").astype(np.float64)
    axes_w = prt_storage.read_axes(ob.data).astype(np.float64) @ rot.T  # (uniform scale: axes turn with rot)
    corners = hits["tris"][0][hits["local"]]                          # (M, 3) vertex ids
    corner_vis = reference.seen_side_prt(vis_obj[corners], back_obj[corners], axes_w[corners],
                                         hits["winding"], hits["seen_front"])   # (M, 3, K) the side seen
    vs = reference.prt_to_world(np.einsum("nc,nck->nk", hits["bary"], corner_vis), rot, 4)
    col = reference.shade(hits["pts"], hits["nrm"], ALBEDO, lit, 4, vs)
    unocc = reference.shade(hits["pts"], hits["nrm"], ALBEDO, lit, 4)
    same = np.abs(depth.reshape(-1)[hits["pix"]] - hits["depth"]) < 2e-5
    assert same.mean() > 0.95 and same.sum() > 0.3 * W * H, same.mean()
    err = np.abs(rgba.reshape(-1, 4)[hits["pix"], :3] - col)[same] / np.maximum(unocc[same], 1e-3)
    assert (col[same] < 0.8 * unocc[same]).all(axis=1).mean() > 0.1   # the self shadows are there
    assert np.percentile(err, 99.9) < 1e-3 and err.max() < 1e-2, (err.max(), np.percentile(err, 99.9))
    # (2) independent quadrature at ground vertices under the roof and near the wall
    co = np.array([v.co[:] for v in ob.data.vertices])
    nloc = np.array([v.normal[:] for v in ob.data.vertices])
    pick = np.nonzero((co[:, 2] == 0) & (co[:, 1] > 0.9) & (co[:, 1] < 1.9) & (co[:, 0] > 0.3) & (co[:, 0] < 1.7))[0]
    pick = pick[::max(1, len(pick) // 8)][:8]
    pw = co[pick] @ m[:3, :3].T + m[:3, 3]
    nw = nloc[pick] @ rot.T
    verts_w = co @ m[:3, :3].T + m[:3, 3]
    tris = np.array([t.vertices[:] for t in ob.data.loop_triangles]) if len(ob.data.loop_triangles) else None
    if tris is None:
        ob.data.calc_loop_triangles()
        tris = np.array([t.vertices[:] for t in ob.data.loop_triangles])
    # (the SH light model here: the quadrature integrates the same SH radiance, so only V is compared)
    lit = lighting_arrays.scene_lighting(scene, dg, 4, "SH").lighting
    truth = _quadrature(pw, nw, verts_w, tris, lit)
    ours = reference.shade(pw, nw, ALBEDO, lit, 4, reference.prt_to_world(vis_obj[pick], rot, 4))
    unrot = reference.shade(pw, nw, ALBEDO, lit, 4, vis_obj[pick])
    free = reference.shade(pw, nw, ALBEDO, lit, 4)
    assert (truth < 0.85 * free).all(axis=1).mean() >= 0.5, (truth / free)
    rel = np.abs(ours - truth) / free
    assert rel.max() < 0.05, rel.max(axis=1)
    assert (np.abs(unrot - truth) / free).max() > 0.05
