"""GPU offscreen SH shading against the numpy CPU reference, pixel by pixel.

Scene: a PRT-baked Static floor, a Dynamic sphere receiver inside a probe volume (the shader samples it
per pixel; some probes invalid so the renormalised trilinear path runs), 20 sphere blockers (some
translucent, some belonging to the receiver, one sinking into the floor like a planted foot), world colour + a sun + a point light. The CPU side casts the camera rays with
Embree, interpolates the same per-corner data by barycentrics and runs ``shading.reference.shade``; pixels
whose GPU depth matches the CPU hit are compared, error relative to the unoccluded value.
"""
import bpy
import numpy as np
import pytest
from mathutils import Matrix

from helpers import require_gpu
from shlight_addon.bake.probe_volume import ProbeGrid, probe_positions, sample_volumes
from shlight_addon.bake.ray_engine import RayScene
from shlight_addon.blender import draw, lighting_arrays, offscreen, prt_storage, volume_storage
from shlight_addon.sh.zonal import rotate_zonal, sphere_visibility_zonal
from shlight_addon.shading import reference

W, H = 96, 72


def _mesh_world(ob):
    dg = bpy.context.evaluated_depsgraph_get()
    ev = ob.evaluated_get(dg)
    me = ev.to_mesh()
    me.calc_loop_triangles()
    nt, nl, nv = len(me.loop_triangles), len(me.loops), len(me.vertices)
    tv = np.empty(nt * 3, np.int32); me.loop_triangles.foreach_get("vertices", tv)
    lp = np.empty(nt * 3, np.int32); me.loop_triangles.foreach_get("loops", lp)
    co = np.empty(nv * 3, np.float32); me.vertices.foreach_get("co", co)
    cn = np.empty(nl * 3, np.float32); me.corner_normals.foreach_get("vector", cn)
    ev.to_mesh_clear()
    m = np.array(ob.matrix_world)
    co = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
    nrm = cn.reshape(-1, 3)[lp] @ np.linalg.inv(m[:3, :3])
    return co.astype(np.float64), tv.reshape(-1, 3), nrm.reshape(-1, 3, 3)


def _build_scene(scene, static_visibility=True):
    """Floor (PRT-baked) + ball (samples a volume) + 21 spheres, sun, lamp, world; without
    ``static_visibility`` neither the bake nor the volume (both receivers then have V_s = 1)."""
    rng = np.random.default_rng(7)
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=24, y_subdivisions=24, size=6.0)
    floor = bpy.context.object
    floor.name = "Floor"
    floor.shlight.role = "STATIC"
    # a plausible PRT bake: visibility of a sphere hovering at (0.5, 0, 1.2), radius 0.6, per vertex
    co = np.array([v.co[:] for v in floor.data.vertices])
    v = np.array([0.5, 0.0, 1.2]) - co
    d = np.linalg.norm(v, axis=1)
    vis = rotate_zonal(sphere_visibility_zonal(np.arcsin(np.minimum(1, 0.6 / d)), 4), v / d[:, None])
    # two-sided layout: the front (up, seen by the camera) holds it, the back (never seen) is blocked
    static_visibility and prt_storage.write_two_sided(floor.data, vis, np.zeros_like(vis),
                                                      np.tile([0.0, 0.0, 1.0], (len(co), 1)),
                                                      {"order": 4, "rays": 0, "mode": "SCENE", "seconds": 0.0,
                                                       "vertices": len(co), "baked_at": "test",
                                                       "geometry_hash": ""})
    mat = bpy.data.materials.new("Grey")
    mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.7, 0.6, 0.5, 1)
    floor.data.materials.append(mat)
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.5, location=(-0.8, 0.4, 0.5), segments=32, ring_count=16)
    ball = bpy.context.object
    ball.name = "Ball"
    ball.shlight.role = "DYNAMIC"
    bpy.ops.object.shade_smooth()
    mat2 = bpy.data.materials.new("Red")
    mat2.use_nodes = True
    mat2.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.8, 0.2, 0.1, 1)
    ball.data.materials.append(mat2)
    for i in range(20):
        e = bpy.data.objects.new("Blocker%d" % i, None)
        e.empty_display_type = "SPHERE"
        e.empty_display_size = float(rng.uniform(0.08, 0.35))
        e.location = (float(rng.uniform(-2, 2)), float(rng.uniform(-2, 2)), float(rng.uniform(0.3, 2.0)))
        e.shlight.kind = "BLOCKER"
        e.shlight.opacity = 0.5 if i % 3 == 0 else 1.0
        if i < 3:  # the receiver's own spheres, near it: must not shadow it
            e.location = (-0.8 + 0.3 * i, 0.4, 0.9)
            e.shlight.proxy_source = "Ball"
        scene.collection.objects.link(e)
    # a "planted foot": a sphere sinking into the floor, so floor pixels inside it take the contact clip
    foot = bpy.data.objects.new("Foot", None)
    foot.empty_display_type = "SPHERE"
    foot.empty_display_size = 0.3
    foot.location = (1.0, -0.6, 0.12)
    foot.shlight.kind = "BLOCKER"
    scene.collection.objects.link(foot)
    if static_visibility:
        _add_volume(scene, rng)
    world = bpy.data.worlds.new("W")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.3, 0.4, 0.5, 1)
    scene.world = world
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 3.0
    sun.data.angle = np.radians(20)
    sun.rotation_euler = (0.5, 0.3, 0.2)
    scene.collection.objects.link(sun)
    pt = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
    pt.data.energy = 200.0
    pt.data.shadow_soft_size = 0.3
    pt.location = (1.5, -1.0, 2.0)
    scene.collection.objects.link(pt)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (0.0, -6.0, 4.5)
    cam.rotation_euler = (np.radians(55), 0, 0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.resolution_x, scene.render.resolution_y = W, H
    return floor, ball


def _add_volume(scene, rng, res=(7, 6, 5)):
    """A VOLUME empty around the ball whose probes hold the visibility of a virtual sphere occluder
    (closed form), 15% of them invalid; stored with volume_storage.write_grid at the empty's matrix."""
    e = bpy.data.objects.new("SH Volume", None)
    e.empty_display_type = "CUBE"
    e.location = (-0.8, 0.4, 0.6)
    e.rotation_euler = (0.0, 0.0, 0.3)
    e.scale = (1.0, 1.1, 0.8)
    e.shlight.kind = "VOLUME"
    e.shlight.role = "IGNORE"
    scene.collection.objects.link(e)
    bpy.context.view_layer.update()
    m = np.array(e.matrix_world)
    pts = probe_positions(m, np.array(res))
    v = np.array([-0.3, -0.5, 1.7]) - pts.reshape(-1, 3)
    d = np.linalg.norm(v, axis=1)
    coeffs = rotate_zonal(sphere_visibility_zonal(np.arcsin(np.minimum(1, 0.55 / d)), 4), v / d[:, None])
    valid = rng.random(len(d)) > 0.15
    grid = ProbeGrid(m, np.array(res), 4, coeffs.reshape(res + (16,)), valid.reshape(res), name=e.name)
    volume_storage.write_grid(e, grid, rays=0, seed=0)
    return e


def camera_hits(objs, view, proj, w, h):
    """Embree camera rays through pixel centres against the evaluated world meshes of ``objs``.

    Returns a dict: ``pix`` (M,) flat pixel indices (row 0 at the bottom) of the hits, ``pts`` (M, 3) world,
    ``nrm`` (M, 3) interpolated corner normals, ``bary`` (M, 3), ``own`` (M,) index into objs, ``local``
    (M,) triangle index within its object, ``tris`` per object (T, 3) vertex indices, ``depth`` (M,)
    window depth in [0, 1]. Normals of back-face hits are flipped, as the shader does.
    """
    verts, tris, cnorm, owner = [], [], [], []
    off = 0
    for oi, ob in enumerate(objs):
        co, tv, cn = _mesh_world(ob)
        verts.append(co); tris.append(tv + off); cnorm.append(cn); off += len(co)
        owner.append(np.full(len(tv), oi))
    rs = RayScene(np.concatenate(verts), np.concatenate(tris))
    inv_vp = np.linalg.inv(proj @ view)
    xs = (np.arange(w) + 0.5) / w * 2 - 1
    ys = (np.arange(h) + 0.5) / h * 2 - 1
    gx, gy = np.meshgrid(xs, ys)
    near = np.stack([gx, gy, -np.ones_like(gx), np.ones_like(gx)], -1).reshape(-1, 4) @ inv_vp.T
    far = np.stack([gx, gy, np.ones_like(gx), np.ones_like(gx)], -1).reshape(-1, 4) @ inv_vp.T
    near = near[:, :3] / near[:, 3:]
    far = far[:, :3] / far[:, 3:]
    dirs = far - near
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    prim, t, back = rs.intersect(near, dirs)
    hit = prim >= 0
    allt = np.concatenate(tris)
    allv = np.concatenate(verts)
    allo = np.concatenate(owner)
    pts = near[hit] + dirs[hit] * t[hit, None]
    tri = allv[allt[prim[hit]]]
    # barycentrics of the hit point in its triangle
    e1, e2, ep = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], pts - tri[:, 0]
    d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    dp1, dp2 = (ep * e1).sum(1), (ep * e2).sum(1)
    den = d11 * d22 - d12 * d12
    b1 = (d22 * dp1 - d12 * dp2) / den
    b2 = (d11 * dp2 - d12 * dp1) / den
    bary = np.stack([1 - b1 - b2, b1, b2], 1)
    cn_all = np.concatenate(cnorm)[prim[hit]]
    nrm = np.einsum("nc,nck->nk", bary, cn_all)
    nrm[back[hit]] *= -1.0  # as the shader (gl_FrontFacing): a back face is shaded with the flipped normal
    own = allo[prim[hit]]
    starts = np.cumsum([0] + [len(x) for x in tris])[:-1]
    local = prim[hit] - starts[own]
    clip = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ (proj @ view).T
    depth = (clip[:, 2] / clip[:, 3]) * 0.5 + 0.5
    winding = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])   # the world triangles' winding normals
    return dict(pix=np.nonzero(hit)[0], pts=pts, nrm=nrm, bary=bary, own=own, local=local,
                winding=winding, seen_front=~back[hit],
                tris=[tv - s0 for tv, s0 in zip(tris, np.cumsum([0] + [len(v) for v in verts]))], depth=depth)


def _cpu_reference(scene, dg, view, proj, exp_method, order=4):
    objs = [bpy.data.objects["Floor"], bpy.data.objects["Ball"]]
    hits = camera_hits(objs, view, proj, W, H)
    pts, nrm, bary, own, local = hits["pts"], hits["nrm"], hits["bary"], hits["own"], hits["local"]
    alb = [np.array(lighting_arrays.material_albedo(ob.active_material).color) for ob in objs]
    floor_vis = prt_storage.read_visibility(objs[0].data)[hits["tris"][0]]
    vs = np.zeros((len(pts), 16))
    vs[:, 0] = np.sqrt(4 * np.pi)
    m0 = own == 0
    foot = np.array(bpy.data.objects["Foot"].location)
    # floor pixels inside the sinking sphere (centre above the floor): the contact clip is exercised
    assert (m0 & (np.linalg.norm(pts - foot, axis=1) < 0.3)).sum() >= 5
    vs[m0] = np.einsum("nc,nck->nk", bary[m0], floor_vis[local[m0]])
    # the Dynamic ball samples the volume at the shaded point (the Static floor uses its PRT only)
    grids = volume_storage.scene_grids(scene, order)
    assert len(grids) == 1
    vv, inside = sample_volumes(grids, pts, order)
    vvol = np.where((own == 1)[:, None], vv, 0.0)
    vvol[own == 0, 0] = np.sqrt(4 * np.pi)
    assert inside[own == 1].mean() > 0.9
    lit = lighting_arrays.scene_lighting(scene, dg, order).lighting
    spheres = draw.scene_spheres(scene)
    names = np.array(["Floor", "Ball"], dtype=object)[own]
    albedo = np.stack(alb)[own]
    col = reference.shade(pts, nrm, albedo, lit, order, vs, names, spheres, exp_method, vis_volume=vvol)
    unocc = reference.shade(pts, nrm, albedo, lit, order, None, None, None, exp_method)
    b = own == 1  # the volume really darkens the ball (so a shader ignoring it fails the comparison)
    no_vol = reference.shade(pts[b], nrm[b], albedo[b], lit, order, vs[b], names[b], spheres, exp_method)
    assert (np.abs(no_vol - col[b]) > 0.05 * unocc[b]).any(axis=1).mean() > 0.2
    return hits["pix"], col, unocc, hits["depth"]


@pytest.mark.parametrize("exp_method,light_model,order", [("HDE", "CAPS", 4), ("OL", "CAPS", 4), ("HDE", "SH", 4),
                                                         ("HDE", "CAPS", 3), ("OL", "SH", 2)])
def test_gpu_matches_cpu_reference(blank, exp_method, light_model, order):
    """The shader against the numpy reference, under both distant-light models (the cap model lights the
    sun and 128 world cells per pixel; a shader that ignored them would lose nearly all its light)."""
    require_gpu()
    scene = blank
    _build_scene(scene)
    scene.shlight.light_model = light_model
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, W, H)
    scene.shlight.order = order
    settings = draw.DrawSettings(order, exp_method, "SHADED", light_model)
    rgba, depth, report = offscreen.render_offscreen(dg, view, proj, W, H, settings)
    assert report.objects == 2 and report.spheres == 21
    pix, col, unocc, zref = _cpu_reference(scene, dg, view, proj, exp_method, order)
    gpu_px = rgba.reshape(-1, 4)[pix, :3]
    same = np.abs(depth.reshape(-1)[pix] - zref) < 2e-5
    assert same.mean() > 0.95, same.mean()
    err = np.abs(gpu_px - col)[same] / np.maximum(unocc[same], 1e-3)
    shadowed = (col[same] < 0.9 * unocc[same]).any(axis=1)
    assert shadowed.mean() > 0.1  # the blockers and the bake really darken parts of the image
    assert np.percentile(err, 99.9) < 1e-3 and err.max() < 1e-2, (err.max(), np.percentile(err, 99.9))


@pytest.mark.parametrize("light_model", ["CAPS", "SH"])
def test_unit_visibility_receivers_match_cpu_reference(blank, light_model):
    """The same scene with neither the floor's bake nor the ball's volume: both receivers have V_s = 1 (the
    unit-V_s shader variant), drawn forward like the others (no screen-space resolve); held to the numpy reference like
    the forward pass above."""
    require_gpu()
    scene = blank
    _build_scene(scene, static_visibility=False)
    scene.shlight.light_model = light_model
    scene.shlight.order = 4
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, W, H)
    rgba, depth, report = offscreen.render_offscreen(dg, view, proj, W, H, draw.DrawSettings(4, "HDE", "SHADED",
                                                                                     light_model))
    assert report.objects == 2
    objs = [bpy.data.objects["Floor"], bpy.data.objects["Ball"]]
    hits = camera_hits(objs, view, proj, W, H)
    pts, nrm, own = hits["pts"], hits["nrm"], hits["own"]
    albedo = np.stack([np.array(lighting_arrays.material_albedo(ob.active_material).color) for ob in objs])[own]
    lit = lighting_arrays.scene_lighting(scene, dg, 4).lighting
    names = np.array(["Floor", "Ball"], dtype=object)[own]
    col = reference.shade(pts, nrm, albedo, lit, 4, None, names, draw.scene_spheres(scene), "HDE")
    unocc = reference.shade(pts, nrm, albedo, lit, 4, None, None, None, "HDE")
    same = np.abs(depth.reshape(-1)[hits["pix"]] - hits["depth"]) < 2e-5
    assert same.mean() > 0.95, same.mean()
    gpu_px = rgba.reshape(-1, 4)[hits["pix"], :3]
    err = np.abs(gpu_px - col)[same] / np.maximum(unocc[same], 1e-3)
    assert ((col[same] < 0.9 * unocc[same]).any(axis=1)).mean() > 0.1      # the spheres really shadow
    assert np.percentile(err, 99.9) < 1e-3 and err.max() < 1e-2, (err.max(), np.percentile(err, 99.9))
