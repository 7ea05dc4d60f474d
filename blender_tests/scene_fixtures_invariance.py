"""Scenes and helpers of the invariance tests (``test_invariance_*.py``, ``test_shared_meshes.py``,
``test_instances.py``) and of ``benchmarks/bench_scenes.py``.

Two rooms:

* ``demo_room()``: the bundled demo room as ``docs/examples/demo_scene.py`` builds it (holodeck, ceiling open,
  courtyard world, 20 degree sun, warm lamp, its camera), without the walker, plus ``crate_mesh`` boxes
  standing on the floor in view (Static casters).
* ``shared_scene(name)``: a scene of ``../shared/assets/scenes`` imported as a user would (OBJ import, every
  mesh Static), its ceiling opened to daylight (``open_top``: the rooms are closed boxes, and a sun and sky
  would not reach inside), given what those files lack (``setup_view``): a camera inside the bounds looking
  across them, a sun and a constant sky.

``render(scene)`` draws frame 1 through the draw module offscreen; ``rel_diff(a, b)`` is the invariance
metric: mean absolute difference of the RGB pixels over the mean pixel of ``a``.
"""
import math
import os
import sys

import bpy
import numpy as np
from mathutils import Matrix, Vector

from helpers import demo_module, select_only

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLES = os.path.join(REPO, "docs", "examples")
if EXAMPLES not in sys.path:
    sys.path.insert(0, EXAMPLES)

#: invariance renders (small: the metric is a mean over the frame)
WIDTH, HEIGHT = 192, 108
#: the PRT bake of the invariance scenes
ORDER, RAYS = 4, 256
#: where the crates stand in the demo room (on the floor, in the demo camera's view), edge length (m)
CRATES = ((3.2, -0.6, 0.0), (2.0, 2.1, 0.0))     # the second 5 cm from the wall at y = 2.5
CRATE_SIZE = 0.7
#: the sky of the shared scenes (constant radiance, W/m^2/sr) and their sun
SKY = (0.35, 0.42, 0.55)
SUN_STRENGTH, SUN_ANGLE_DEG = 3.0, 20.0
SUN_EULER_DEG = (35.0, 0.0, 40.0)


def clay(name="Clay", color=(0.8, 0.8, 0.8)):
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:
        mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = tuple(color) + (1.0,)
    return mat


def crate_mesh(name, size=CRATE_SIZE):
    """A closed box mesh of edge ``size`` standing on z = 0 (object space), 3 x 3 quads per side."""
    import bmesh
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=size)
    bmesh.ops.translate(bm, verts=bm.verts, vec=(0.0, 0.0, size / 2))
    bmesh.ops.subdivide_edges(bm, edges=bm.edges, cuts=2, use_grid_fill=True)
    mesh = bpy.data.meshes.new(name)
    bm.to_mesh(mesh)
    bm.free()
    mesh.materials.append(clay("%s clay" % name, (0.7, 0.55, 0.4)))
    return mesh


def add_crate(name, location, mesh=None, collection=None):
    ob = bpy.data.objects.new(name, mesh or crate_mesh(name))
    ob.location = location
    (collection or bpy.context.scene.collection).objects.link(ob)
    ob.shlight.role = "STATIC"
    return ob


def demo_room(crates=CRATES):
    """The bundled demo room without the walker (see the module notes); returns ``(room, [crates])``."""
    ds = demo_module()
    bpy.ops.wm.read_homefile(use_empty=True)
    room = ds.import_room()
    ds.open_ceiling(room)
    ds.add_camera()
    ds.add_world(1.0)
    ds.add_lights(ds.ROOM_IS_CLOSED)
    scene = bpy.context.scene
    scene.frame_set(1)
    boxes = [add_crate("Crate%d" % i, loc) for i, loc in enumerate(crates)]
    bpy.context.view_layer.update()
    return room, boxes


def shared_scene_path(name):
    from helpers import shared_asset
    folder = shared_asset("scenes", name)
    objs = sorted(f for f in os.listdir(folder) if f.lower().endswith(".obj"))
    return os.path.join(folder, objs[0])


def import_obj(path):
    """OBJ import as a user does it (File > Import > Wavefront); returns the new mesh objects, all Static."""
    before = set(bpy.data.objects)
    bpy.ops.wm.obj_import(filepath=path)
    new = [ob for ob in bpy.data.objects if ob not in before and ob.type == "MESH"]
    for ob in new:
        ob.shlight.role = "STATIC"        # the panel's role field, object by object
    return new


def world_bounds(objects):
    pts = np.concatenate([np.array([ob.matrix_world @ Vector(c) for c in ob.bound_box]) for ob in objects])
    return pts.min(0), pts.max(0)


def open_top(objects, tolerance=0.02):
    """Delete the faces of ``objects`` whose centre lies in the top ``tolerance`` of the scene's height and
    whose normal points down (a ceiling), as a user opens a closed room to daylight; returns how many."""
    import bmesh
    lo, hi = world_bounds(objects)
    limit = hi[2] - tolerance * (hi[2] - lo[2])
    removed = 0
    for ob in objects:
        m = ob.matrix_world
        n3 = m.to_3x3().inverted_safe().transposed()
        bm = bmesh.new()
        bm.from_mesh(ob.data)
        top = [f for f in bm.faces if (m @ f.calc_center_median()).z > limit and (n3 @ f.normal).normalized().z < -0.9]
        bmesh.ops.delete(bm, geom=top, context="FACES")
        bm.to_mesh(ob.data)
        bm.free()
        ob.data.update()
        removed += len(top)
    return removed


def setup_view(objects, scene=None):
    """Camera, sun and sky for a scene file that has none (the shared scenes): the camera stands inside the
    bounds at 85% of the way to a top corner (x max, y min, 60% of the height) and looks at the opposite
    lower quarter, 24 mm lens; a sun of ``SUN_STRENGTH`` W/m^2 and ``SUN_ANGLE_DEG`` from ``SUN_EULER_DEG``;
    a constant ``SKY`` world. Returns the camera."""
    scene = scene or bpy.context.scene
    lo, hi = world_bounds(objects)
    size = hi - lo
    eye = Vector((lo[0] + 0.85 * size[0], lo[1] + 0.15 * size[1], lo[2] + 0.6 * size[2]))
    target = Vector((lo[0] + 0.3 * size[0], lo[1] + 0.7 * size[1], lo[2] + 0.2 * size[2]))
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.data.lens = 24.0
    cam.data.clip_start = 1e-3 * float(np.max(size))
    cam.data.clip_end = 10.0 * float(np.max(size))
    cam.location = eye
    cam.rotation_euler = (target - eye).to_track_quat("-Z", "Y").to_euler()
    scene.collection.objects.link(cam)
    scene.camera = cam
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = SUN_STRENGTH
    sun.data.angle = math.radians(SUN_ANGLE_DEG)
    sun.rotation_euler = tuple(math.radians(a) for a in SUN_EULER_DEG)
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new("Sky")
    if world.node_tree is None:
        world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = SKY + (1.0,)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.0
    scene.world = world
    bpy.context.view_layer.update()
    return cam


def shared_scene(name):
    """A scene of ``../shared/assets/scenes/<name>`` in an empty file (import + ``setup_view``); returns the
    imported mesh objects."""
    bpy.ops.wm.read_homefile(use_empty=True)
    objects = import_obj(shared_scene_path(name))
    open_top(objects)
    setup_view(objects)
    bpy.context.scene.frame_set(1)
    return objects


def bake_scene(objects=None, rays=RAYS, **options):
    """The PRT scene bake through the operator (``objects`` selected, or every Static object)."""
    select_only(list(objects or []))
    result = bpy.ops.shlight.bake_visibility(order=ORDER, rays=rays, mode="SCENE", **options)
    assert result == {"FINISHED"}, result
    return result


def render(width=WIDTH, height=HEIGHT, settings=None):
    """``(H, W, 3)`` float RGB of the scene camera's frame drawn by the draw module (offscreen), and the
    draw report."""
    from helpers import require_gpu
    from shlight_addon.blender import draw, offscreen
    require_gpu()
    scene = bpy.context.scene
    depsgraph = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, depsgraph, width, height)
    settings = settings or draw.DrawSettings(ORDER, "HDE", "SHADED")
    rgba, depth, report = offscreen.render_offscreen(depsgraph, view, proj, width, height, settings)
    return rgba[..., :3].astype(np.float64), report


def rel_diff(a, b):
    """Mean absolute RGB difference over the mean pixel of ``a``."""
    return float(np.mean(np.abs(a - b)) / max(np.mean(a), 1e-12))


def rigid_matrix(angle_z_deg=37.0, axis_tilt_deg=(8.0, -5.0), offset=(1.3, -0.7, 0.4)):
    """A proper rigid transform (rotation about a tilted axis, then a translation) as a 4x4 ``Matrix``."""
    from mathutils import Euler
    rot = Euler((math.radians(axis_tilt_deg[0]), math.radians(axis_tilt_deg[1]), math.radians(angle_z_deg)),
                "XYZ").to_matrix().to_4x4()
    return Matrix.Translation(offset) @ rot


def move_scene(T):
    """Move every object of the scene (roots; children follow) by ``T`` and turn the world with it: the
    environment texture gets a Mapping node (Generated -> Mapping -> texture) whose rotation is ``T``'s
    inverse (a direction d of the moved scene sees the sky the old scene saw at ``R^T d``)."""
    scene = bpy.context.scene
    for ob in scene.objects:
        if ob.parent is None:
            ob.matrix_world = T @ ob.matrix_world
    world = scene.world
    env = next((n for n in world.node_tree.nodes if n.type == "TEX_ENVIRONMENT"), None)
    rot_inv = T.to_3x3().transposed()
    if env is not None:
        nodes, links = world.node_tree.nodes, world.node_tree.links
        coord = nodes.new("ShaderNodeTexCoord")
        mapping = nodes.new("ShaderNodeMapping")
        mapping.vector_type = "POINT"
        mapping.inputs["Rotation"].default_value = rot_inv.to_euler("XYZ")
        links.new(coord.outputs["Generated"], mapping.inputs["Vector"])
        links.new(mapping.outputs["Vector"], env.inputs["Vector"])
    bpy.context.view_layer.update()


#: corner attribute that carries the custom normals through :func:`split_object`
_KEEP_NORMALS = "split_keep_normals"


def split_object(ob, point, normal):
    """Split mesh object ``ob`` along a plane into two objects (faces by the side of their centre; the
    vertices on the cut are duplicated, UVs, materials and custom normals kept); returns the two objects."""
    import bmesh
    point, normal = np.asarray(point, float), np.asarray(normal, float)
    # custom normals are stored relative to each vertex's smooth fan: deleting the other half's faces changes
    # the fans at the cut and so the decoded normals (the shared holodeck's walls turned by 1.5 degrees, 0.49% of
    # the frame); the halves keep the normals they had (carried as a corner attribute)
    custom = ob.data.has_custom_normals
    if custom:
        cn = np.empty(len(ob.data.loops) * 3, np.float32)
        ob.data.corner_normals.foreach_get("vector", cn)
        ob.data.attributes.new(_KEEP_NORMALS, "FLOAT_VECTOR", "CORNER").data.foreach_set("vector", cn)
    halves = []
    for side in (1.0, -1.0):
        bm = bmesh.new()
        bm.from_mesh(ob.data)
        drop = [f for f in bm.faces
                if side * float(np.dot(np.array(f.calc_center_median()) - point, normal)) < 0.0]
        bmesh.ops.delete(bm, geom=drop, context="FACES")
        mesh = ob.data.copy()
        bm.to_mesh(mesh)
        bm.free()
        if custom:
            kept = np.empty(len(mesh.loops) * 3, np.float32)
            mesh.attributes[_KEEP_NORMALS].data.foreach_get("vector", kept)
            mesh.attributes.remove(mesh.attributes[_KEEP_NORMALS])
            mesh.normals_split_custom_set(kept.reshape(-1, 3))
        half = bpy.data.objects.new("%s.%s" % (ob.name, "a" if side > 0 else "b"), mesh)
        half.matrix_world = ob.matrix_world
        for col in ob.users_collection:
            col.objects.link(half)
        half.shlight.role = ob.shlight.role
        halves.append(half)
    old = ob.data
    if custom:
        old.attributes.remove(old.attributes[_KEEP_NORMALS])
    bpy.data.objects.remove(ob)
    if old.users == 0:
        bpy.data.meshes.remove(old)
    bpy.context.view_layer.update()
    return halves


def to_collection_instance(ob, name=None):
    """Replace ``ob`` by a collection instance of it, as a user does (move it to a new collection, exclude
    that collection from the view layer, Add > Collection Instance at the object's place): the object keeps
    its role and mesh, the collection's instance offset is its location, the instance empty stands there."""
    name = name or "%s set" % ob.name
    col = bpy.data.collections.new(name)
    bpy.context.scene.collection.children.link(col)
    for c in list(ob.users_collection):
        c.objects.unlink(ob)
    col.objects.link(ob)
    col.instance_offset = ob.matrix_world.translation
    bpy.context.view_layer.layer_collection.children[col.name].exclude = True
    empty = bpy.data.objects.new("%s instance" % ob.name, None)
    empty.instance_type = "COLLECTION"
    empty.instance_collection = col
    empty.location = ob.matrix_world.translation
    bpy.context.scene.collection.objects.link(empty)
    bpy.context.view_layer.update()
    return empty
