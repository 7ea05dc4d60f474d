"""Scene builders for the two-sided / buried-vertex tests (flipped windings, single-sided planes, a box
pushed into a floor)."""
import bmesh
import bpy
import numpy as np

from helpers import make_mesh_object


def grid_mesh(name, n, size, z=0.0, down=False):
    """An n x n vertex grid of quads over ``[-size/2, size/2]^2`` at height ``z``; faces point +z
    (``down``: -z)."""
    xs = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    verts = np.stack([X.ravel(), Y.ravel(), np.full(n * n, z)], 1)
    idx = np.arange(n * n).reshape(n, n)
    faces = np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1)
    if down:
        faces = faces[:, ::-1]
    return make_mesh_object(name, verts, faces)


def box_mesh(name, lo, hi):
    """A closed, outward-wound axis-aligned box from corner ``lo`` to ``hi``."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return make_mesh_object(name, v, np.array(faces))


def flip_random_half(obj, seed=0):
    """Reverse the winding of a random half of ``obj``'s faces (bmesh ``reverse_faces``); returns how many."""
    mesh = obj.data
    bm = bmesh.new()
    bm.from_mesh(mesh)
    rng = np.random.default_rng(seed)
    pick = rng.random(len(bm.faces)) < 0.5
    faces = [f for f, p in zip(bm.faces, pick) if p]
    bmesh.ops.reverse_faces(bm, faces=faces)
    bm.to_mesh(mesh)
    bm.free()
    mesh.update()
    return len(faces)


def set_flat(obj):
    """Flat shading on every face (the corner normals are then the faces' own, whatever their winding)."""
    mesh = obj.data
    mesh.polygons.foreach_set("use_smooth", np.zeros(len(mesh.polygons), bool))
    if getattr(mesh, "has_custom_normals", False):
        with bpy.context.temp_override(object=obj, active_object=obj, selected_objects=[obj],
                                       selected_editable_objects=[obj]):
            bpy.ops.mesh.customdata_custom_splitnormals_clear()
    mesh.update()


def uniform_world(scene, strength=1.0):
    """A uniform grey world of radiance ``strength`` (W/m^2/sr), no lights."""
    world = bpy.data.worlds.new("Uniform")
    world.use_nodes = True
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    bg.inputs["Strength"].default_value = strength
    scene.world = world
    return world


def look_at_camera(scene, eye, target, lens=35.0):
    """A camera at ``eye`` looking at ``target`` (Z up), made the scene camera."""
    from mathutils import Vector
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.data.lens = lens
    cam.location = eye
    cam.rotation_euler = (Vector(target) - Vector(eye)).to_track_quat("-Z", "Y").to_euler()
    scene.collection.objects.link(cam)
    scene.camera = cam
    bpy.context.view_layer.update()
    return cam


def grey_material(obj, albedo=0.8, backface_culling=False):
    mat = bpy.data.materials.new("Grey")
    mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (albedo, albedo, albedo, 1.0)
    mat.use_backface_culling = backface_culling
    obj.data.materials.clear()
    obj.data.materials.append(mat)
    return mat

