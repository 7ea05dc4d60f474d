"""The demo's accuracy figure: shlight's SH render of one frame against Cycles, direct light only.

Factored from the shading engineer's comparison (``blender_tests/test_shading_demo_cycles.py`` and
``test_shading_cycles.py``: same set-up, same metric) so that ``demo.py`` can import it without the test
suite. Set-up (:func:`setup_comparison`): one white Diffuse BSDF (albedo 0.8) on every mesh, the sphere
proxies as real UV-sphere meshes hidden from the camera (``visible_camera = False``), the walker mesh not
casting in Cycles (``visible_shadow = False``; shlight's walker shadows come from its spheres), Standard
view transform. Cycles renders with max bounces 0 (:func:`render_cycles`). Metric (:func:`mae_rel`): mean
absolute error of the linear RGB over pixels both renders cover, minus the walker's own pixels (in Cycles
the walker sits inside its sphere meshes and is black; shlight does not self-shadow through a receiver's
own spheres), relative to Cycles' mean pixel. :func:`noise_floor` is the same metric between two Cycles
seeds. The set-up changes the scene's materials and adds meshes: run it last (after saving the .blend).
"""
import bpy
import numpy as np


def refine_mesh(ob, max_edge):
    """Split the mesh's edges longer than ``max_edge`` (m) until none is (triangulated; shape kept).

    The holodeck's floor is one 6 x 4 m quad: per-vertex PRT needs vertices where the shadows fall.
    Returns the new vertex count.
    """
    import bmesh
    bm = bmesh.new()
    bm.from_mesh(ob.data)
    bmesh.ops.triangulate(bm, faces=bm.faces[:])
    for _ in range(16):
        long = [e for e in bm.edges if e.calc_length() > max_edge]
        if not long:
            break
        bmesh.ops.subdivide_edges(bm, edges=long, cuts=1, use_grid_fill=False)
        bmesh.ops.triangulate(bm, faces=[f for f in bm.faces if len(f.verts) > 3])
    bm.to_mesh(ob.data)
    bm.free()
    ob.data.update()
    return len(ob.data.vertices)


def white_diffuse(albedo=0.8, name="CompareWhite"):
    """A material with one Diffuse BSDF of grey ``albedo`` (Principled would add a specular layer in Cycles)."""
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        if n.type != "OUTPUT_MATERIAL":
            nt.nodes.remove(n)
    dif = nt.nodes.new("ShaderNodeBsdfDiffuse")
    dif.inputs["Color"].default_value = (albedo, albedo, albedo, 1)
    nt.links.new(dif.outputs[0], nt.nodes["Material Output"].inputs["Surface"])
    return mat


def setup_comparison(walker_name, width=160, height=90):
    """White diffuse everywhere, sphere meshes at the blockers (hidden from the camera), the walker not
    casting in Cycles, ``width x height``. Returns the sphere mesh objects."""
    from shlight_addon.blender.ops_spheres import read_blockers
    scene = bpy.context.scene
    white = white_diffuse()
    for ob in scene.objects:
        if ob.type == "MESH":
            ob.data.materials.clear()
            ob.data.materials.append(white)
    blockers = read_blockers(scene)
    meshes = []
    for i, (c, r) in enumerate(zip(blockers.centers, blockers.radii)):
        bpy.ops.mesh.primitive_uv_sphere_add(radius=float(r), location=tuple(float(x) for x in c),
                                             segments=24, ring_count=12)
        m = bpy.context.object
        m.name = "CyclesSphere%d" % i
        m.shlight.role = "IGNORE"
        m.visible_camera = False
        m.data.materials.append(white)
        meshes.append(m)
    bpy.data.objects[walker_name].visible_shadow = False
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.exposure = 0.0
    return meshes


def render_cycles(scene, path, samples=64, seed=0):
    """Direct-light-only Cycles render (CPU, no denoising) to linear EXR; returns (H, W, 4) bottom-up."""
    scene.render.engine = "CYCLES"
    c = scene.cycles
    c.device = "CPU"
    c.samples = samples
    c.seed = seed
    c.use_denoising = False
    c.use_adaptive_sampling = False
    c.max_bounces = 0
    c.diffuse_bounces = c.glossy_bounces = c.transmission_bounces = c.volume_bounces = 0
    c.transparent_max_bounces = 0
    c.filter_width = 0.01
    scene.render.film_transparent = True
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True, scene=scene.name)
    img = bpy.data.images.load(path, check_existing=False)
    w, h = img.size
    px = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    return px.reshape(h, w, 4)


def camera_rays(view, proj, width, height):
    """World-space camera rays through pixel centres, rows bottom-up: ``(origins (N, 3), dirs (N, 3))``."""
    inv_vp = np.linalg.inv(proj @ view)
    gx, gy = np.meshgrid((np.arange(width) + 0.5) / width * 2 - 1, (np.arange(height) + 0.5) / height * 2 - 1)
    one = np.ones_like(gx)
    near = np.stack([gx, gy, -one, one], -1).reshape(-1, 4) @ inv_vp.T
    far = np.stack([gx, gy, one, one], -1).reshape(-1, 4) @ inv_vp.T
    near = near[:, :3] / near[:, 3:]
    d = far[:, :3] / far[:, 3:] - near
    return near, d / np.linalg.norm(d, axis=1, keepdims=True)


def first_hit_owner(objects, view, proj, width, height):
    """``(H, W) int``: index into ``objects`` of the evaluated mesh each camera ray hits first, -1 for none
    (Embree through the add-on's RayScene)."""
    from shlight_addon.bake.ray_engine import RayScene
    from shlight_addon.blender.scene_arrays import evaluated_mesh_arrays
    dg = bpy.context.evaluated_depsgraph_get()
    verts, tris, owner, off = [], [], [], 0
    for i, ob in enumerate(objects):
        a = evaluated_mesh_arrays(ob, dg)
        verts.append(a.vertices)
        tris.append(a.triangles + off)
        owner.append(np.full(len(a.triangles), i))
        off += len(a.vertices)
    rs = RayScene(np.concatenate(verts), np.concatenate(tris))
    origins, dirs = camera_rays(view, proj, width, height)
    prim, _t, _back = rs.intersect(origins, dirs)
    own = np.where(prim >= 0, np.concatenate(owner)[np.maximum(prim, 0)], -1)
    return own.reshape(height, width)


def sh_render(scene, order=4, exp_method="HDE", light_model=None):
    """shlight's linear offscreen render of the scene camera: ``(rgba (H, W, 4), depth (H, W))``
    (``light_model`` 'CAPS' | 'SH', default the scene's ``shlight.light_model``)."""
    from shlight_addon.blender import draw, offscreen
    dg = bpy.context.evaluated_depsgraph_get()
    w, h = scene.render.resolution_x, scene.render.resolution_y
    view, proj = offscreen.camera_matrices(scene, dg, w, h)
    st = draw.DrawSettings(order, exp_method, "SHADED", light_model or scene.shlight.light_model)
    ours, depth, _ = offscreen.render_offscreen(dg, view, proj, w, h, st)
    return ours, depth


def mae_rel(ours, depth, cycles_rgba, exclude=None):
    """``(MAE / mean Cycles pixel, mean Cycles pixel, pixel count)`` over pixels both cover, minus ``exclude``."""
    mask = (depth < 1.0) & (cycles_rgba[..., 3] > 0.999)
    if exclude is not None:
        mask &= ~exclude
    if not mask.any():
        raise ValueError("the SH render and the Cycles render share no covered pixel")
    mean = float(cycles_rgba[..., :3][mask].mean())
    return float(np.abs(ours[..., :3] - cycles_rgba[..., :3])[mask].mean() / mean), mean, int(mask.sum())


def noise_floor(a, b):
    """MAE between two Cycles renders of different seeds relative to their mean (the noise level)."""
    m = (a[..., 3] > 0.999) & (b[..., 3] > 0.999)
    return float(np.abs(a[..., :3] - b[..., :3])[m].mean() / (0.5 * (a[..., :3][m] + b[..., :3][m]).mean()))


def compare_frame(room_name, walker_name, tmp_dir, width=160, height=90, samples=64, order=4, noise=True):
    """Run the whole comparison on the current frame; returns a dict of plain numbers (see module doc).

    Changes the open scene (materials, sphere meshes, render settings): call it last.
    """
    import os
    import time
    from shlight_addon.blender import draw, offscreen
    t0 = time.perf_counter()
    scene = bpy.context.scene
    meshes = setup_comparison(walker_name, width, height)
    cyc = render_cycles(scene, os.path.join(tmp_dir, "reference_cycles.exr"), samples=samples, seed=0)
    t_cycles = time.perf_counter() - t0
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, width, height)
    own = first_hit_owner([bpy.data.objects[room_name], bpy.data.objects[walker_name]], view, proj,
                          width, height) == 1
    ours, depth = sh_render(scene, order)
    err, mean, n = mae_rel(ours, depth, cyc, own)
    other = "SH" if scene.shlight.light_model == "CAPS" else "CAPS"
    err_other = mae_rel(*sh_render(scene, order, light_model=other), cyc, own)[0]
    out = {"metric": "mean |SH - Cycles| / mean Cycles pixel, linear RGB, direct light only",
           "order": int(order), "light_model": scene.shlight.light_model, "mae_rel": err,
           "mae_rel_light_model_%s" % other.lower(): err_other, "mean_cycles_pixel": mean, "pixels": n,
           "walker_pixels_excluded": int(own.sum()), "width": int(width), "height": int(height),
           "cycles_samples": int(samples), "spheres_as_meshes": len(meshes), "cycles_seconds": t_cycles}
    if noise:
        cyc2 = render_cycles(scene, os.path.join(tmp_dir, "reference_cycles_seed1.exr"), samples=samples, seed=1)
        out["cycles_noise_floor"] = noise_floor(cyc, cyc2)
    out["seconds"] = time.perf_counter() - t0
    return out
