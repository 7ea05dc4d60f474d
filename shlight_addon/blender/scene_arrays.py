"""Blender data to numpy arrays (the only place that reads geometry out of Blender).

All reads use ``foreach_get`` on evaluated meshes (modifiers, armatures and subdivision applied);
no per-vertex Python loops. Spaces: ``space="WORLD"`` applies ``obj.matrix_world``, ``"OBJECT"``
keeps the evaluated object-space coordinates. Shapes: vertices ``(V, 3) float64``, triangles
``(T, 3) int64`` (indices into those vertices), normals ``(V, 3) float64`` unit.
"""
from dataclasses import dataclass

import bpy
import numpy as np

from ..errors import InvalidGeometryError
from ..small_linalg import det3, inv3
from .roles import resolved_role


@dataclass
class MeshArrays:
    """Triangulated geometry of one evaluated object."""

    name: str
    vertices: np.ndarray   # (V, 3)
    triangles: np.ndarray  # (T, 3)
    normals: np.ndarray    # (V, 3) smooth vertex normals (area-weighted by Blender)
    matrix: np.ndarray     # (4, 4) the object's matrix_world when read
    space: str             # "WORLD" or "OBJECT"


def matrix_to_numpy(matrix):
    """mathutils.Matrix to a (4, 4) float64 array (row-major as in Python)."""
    return np.array([list(row) for row in matrix], dtype=np.float64)


def _attribute_or(mesh, name, data_type, domain, field, out, items, item_field):
    """Fill ``out`` from the generic attribute ``name`` (one copy; ~100x the per-item RNA path) when it is
    exposed with this type and domain, else from ``items.foreach_get(item_field)``; returns ``out``."""
    attr = mesh.attributes.get(name)
    if attr is not None and attr.data_type == data_type and attr.domain == domain:
        attr.data.foreach_get(field, out)
    else:
        items.foreach_get(item_field, out)
    return out


def read_positions(mesh):
    """``(V, 3) float32`` vertex positions of a ``bpy.types.Mesh``: the ``position`` attribute, or
    ``vertices.co`` if it is not exposed."""
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    return _attribute_or(mesh, "position", "FLOAT_VECTOR", "POINT", "vector", co, mesh.vertices, "co").reshape(-1, 3)


def read_corner_vertices(mesh):
    """``(L,) int32`` vertex of every corner: the ``.corner_vert`` attribute, or ``loops.vertex_index`` if it
    is not exposed."""
    cv = np.empty(len(mesh.loops), dtype=np.int32)
    return _attribute_or(mesh, ".corner_vert", "INT", "CORNER", "value", cv, mesh.loops, "vertex_index")


def _read_triangles(mesh):
    """``(T, 3) int32`` vertex indices of Blender's corner triangles (``loop_triangles`` order).

    Every face a triangle (corners = 3 x faces): the triangles are the faces' own corners in order, read
    from the ``.corner_vert`` attribute in one copy. Otherwise ``loop_triangles.loops`` through it
    (both much faster than the per-item ``loop_triangles.vertices`` path).
    """
    nl, nf = len(mesh.loops), len(mesh.polygons)
    corner_vert = read_corner_vertices(mesh)
    if nf and nl == 3 * nf:
        return corner_vert.reshape(nf, 3)
    mesh.calc_loop_triangles()
    nt = len(mesh.loop_triangles)
    loops = np.empty(nt * 3, dtype=np.int32)
    if nt:
        mesh.loop_triangles.foreach_get("loops", loops)
    return corner_vert[loops].reshape(nt, 3)


def mesh_arrays_from_mesh(mesh, matrix=None, name=""):
    """Arrays of a ``bpy.types.Mesh``; ``matrix`` (4, 4) transforms positions and normals if given."""
    nv = len(mesh.vertices)
    co = read_positions(mesh).astype(np.float64)
    nrm = np.empty(nv * 3, dtype=np.float32)
    if nv:
        mesh.vertex_normals.foreach_get("vector", nrm)
    nrm = nrm.reshape(nv, 3).astype(np.float64)
    tris = _read_triangles(mesh).astype(np.int64)
    if matrix is not None:
        m = np.asarray(matrix, dtype=np.float64)
        co = co @ m[:3, :3].T + m[:3, 3]
        nrm = nrm @ inv3(m[:3, :3])  # inverse transpose for normals
        if det3(m[:3, :3]) < 0.0:
            tris = tris[:, ::-1].copy()  # mirrored: keep triangles front-facing outwards
    length = np.sqrt(np.einsum("ij,ij->i", nrm, nrm))[:, None]
    nrm = np.divide(nrm, length, out=np.zeros_like(nrm), where=length > 0)
    return MeshArrays(name, co, tris, nrm, np.eye(4) if matrix is None else np.asarray(matrix, float),
                      "WORLD" if matrix is not None else "OBJECT")


def evaluated_mesh_arrays(obj, depsgraph, space="WORLD"):
    """Arrays of an object's evaluated mesh (modifiers applied) in world or object space."""
    if obj.type != "MESH":
        raise InvalidGeometryError("%s is not a mesh (it is a %s)" % (obj.name, obj.type.lower()))
    ob_eval = obj.evaluated_get(depsgraph)
    mesh = ob_eval.to_mesh()
    try:
        matrix = matrix_to_numpy(ob_eval.matrix_world)
        arrays = mesh_arrays_from_mesh(mesh, matrix if space == "WORLD" else None, obj.name)
        arrays.matrix = matrix
        arrays.space = space
    finally:
        ob_eval.to_mesh_clear()
    return arrays


def objects_with_role(scene, role, view_layer=None, meshes_only=True):
    """Visible objects of ``scene`` whose resolved role (:func:`.roles.resolved_role`) is ``role`` (sphere/volume
    empties excluded)."""
    view_layer = view_layer or bpy.context.view_layer
    out = []
    for obj in scene.objects:
        if meshes_only and obj.type != "MESH":
            continue
        if obj.shlight.kind != "NONE" or resolved_role(obj) != role:
            continue
        if not obj.visible_get(view_layer=view_layer):
            continue
        out.append(obj)
    return out


def concatenate(parts):
    """Merge several MeshArrays (same space) into one soup: ``(vertices, triangles, owner (T,) int)``."""
    verts, tris, owner, offset = [], [], [], 0
    for k, p in enumerate(parts):
        verts.append(p.vertices)
        tris.append(p.triangles + offset)
        owner.append(np.full(len(p.triangles), k, dtype=np.int64))
        offset += len(p.vertices)
    if not parts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    return np.concatenate(verts), np.concatenate(tris), np.concatenate(owner)


def instance_source(inst):
    """The original object a depsgraph instance shows, or None for geometry that is no object's.

    A collection instance's ``inst.object.original`` is the source; a geometry-nodes instance (Object Info ->
    Instance on Points) reports its instancer there, and carries a copy of the source's evaluated mesh under
    the source mesh's name: the source is then an object using the mesh of that name."""
    ob = inst.object
    src = ob.original
    parent = inst.parent.original if inst.parent is not None else None
    if parent is None or src != parent:
        return src
    mesh = bpy.data.meshes.get(ob.data.name)
    if mesh is None or mesh == src.data:
        return None
    for candidate in bpy.data.objects:
        if candidate.data == mesh and candidate != parent:
            return candidate
    return None


def _casts_as_instance(src, inst, roles):
    """Whether a depsgraph instance of ``src`` counts: its resolved role is in ``roles`` (not one of shlight's
    empties) and its instancer was not set to Ignore by the user (an instancing empty's Auto role resolves
    to Ignore for having no surface, which is not an opt-out of its instances)."""
    if src is None or src.shlight.kind != "NONE" or resolved_role(src) not in roles:
        return False
    parent = inst.parent
    return parent is None or parent.original.shlight.role != "IGNORE"


def instance_parts(depsgraph, roles=("STATIC",), with_keys=False):
    """World-space arrays of every mesh instance the evaluated depsgraph lists (``object_instances`` with
    ``is_instance``: collection instances, geometry-nodes instances, vertex/face instancing) whose source
    object's role is in ``roles``: ``(parts [MeshArrays], skipped [(name, reason)])``.

    Each part is named ``"<source> (instance in <instancer>)"``; the mesh of a source is read once and
    transformed by each instance's matrix (instances of one mesh share the object-space read).
    ``with_keys``: a third list gives each part's ``(instancer name, instance_storage.instance_key)``.
    """
    from .instance_storage import instance_key
    local, parts, skipped, keys = {}, [], [], []
    for inst in depsgraph.object_instances:
        if not inst.is_instance or inst.object.type != "MESH":
            continue
        src = instance_source(inst)
        if not _casts_as_instance(src if src is not None else inst.object.original, inst, roles):
            continue
        ob = inst.object
        source_name = src.name if src is not None else ob.original.name
        parent = inst.parent.original.name if inst.parent is not None else "?"
        name = "%s (instance in %s)" % (source_name, parent)
        mesh = ob.data
        key = (source_name, mesh.name, len(mesh.vertices), len(mesh.polygons))
        arrays = local.get(key)
        if arrays is None:
            arrays = local[key] = mesh_arrays_from_mesh(mesh, None, source_name)
        if len(arrays.triangles) == 0:
            continue
        m = np.array(inst.matrix_world, dtype=np.float64)   # valid only while iterating: copied now
        co = arrays.vertices @ m[:3, :3].T + m[:3, 3]
        if not np.all(np.isfinite(co)):
            skipped.append((name, "NaN or infinite coordinates"))
            continue
        tris = arrays.triangles[:, ::-1].copy() if det3(m[:3, :3]) < 0.0 else arrays.triangles
        nrm = arrays.normals @ inv3(m[:3, :3]) if abs(det3(m[:3, :3])) > 0 else arrays.normals
        length = np.sqrt(np.einsum("ij,ij->i", nrm, nrm))[:, None]
        nrm = np.divide(nrm, length, out=np.zeros_like(nrm), where=length > 0)
        parts.append(MeshArrays(name, co, tris, nrm, m, "WORLD"))
        keys.append((parent, instance_key(source_name, inst.persistent_id)))
    return (parts, skipped, keys) if with_keys else (parts, skipped)


def instance_receivers(depsgraph, view_layer=None):
    """Mesh instances to shade as receivers: ``[(source object (original), matrix (4, 4) world, instancer
    name, instance_storage.instance_key)]`` for every ``depsgraph.object_instances`` entry with ``is_instance`` whose source role is not
    Ignore; plus ``skipped`` names of instances of geometry that is not an object of its own (geometry-nodes
    geometry instanced without an object: drawn only once realised). Returns ``(list, skipped)``."""
    out, skipped = [], []
    for inst in depsgraph.object_instances:
        if not inst.is_instance or inst.object.type != "MESH":
            continue
        src = instance_source(inst)
        if src is None:
            skipped.append(inst.object.original.name)
            continue
        if not _casts_as_instance(src, inst, ("STATIC", "STATIC_MOVING", "DYNAMIC")):
            continue
        parent = inst.parent.original if inst.parent is not None else None
        from .instance_storage import instance_key
        out.append((src, np.array(inst.matrix_world, dtype=np.float64), parent.name if parent else "",
                    instance_key(src.name, inst.persistent_id)))
    return out, skipped


def static_caster_parts(scene, depsgraph, view_layer=None, exclude=(), instances=True):
    """World-space arrays of every visible Static mesh: ``(parts [MeshArrays], objects, skipped)``.

    Objects named in ``exclude`` are not read (a caller that already has them); objects with no faces or
    with invalid coordinates are left out and listed in ``skipped`` as ``(name, reason)``. ``instances``:
    the Static mesh instances of the evaluated depsgraph (:func:`instance_parts`) are appended to ``parts``
    (after the objects' parts; ``objects`` lists the real objects only).
    """
    parts, objects, skipped = [], [], []
    for obj in objects_with_role(scene, "STATIC", view_layer):
        if obj.name in exclude:
            continue
        arrays = evaluated_mesh_arrays(obj, depsgraph, "WORLD")
        if len(arrays.triangles) == 0:
            skipped.append((obj.name, "no faces"))
            continue
        if not np.all(np.isfinite(arrays.vertices)):
            skipped.append((obj.name, "NaN or infinite coordinates"))
            continue
        parts.append(arrays)
        objects.append(obj)
    if instances:
        inst_parts, inst_skipped = instance_parts(depsgraph, ("STATIC",))
        parts.extend(inst_parts)
        skipped.extend(inst_skipped)
    return parts, objects, skipped


def static_caster_arrays(scene, depsgraph, view_layer=None):
    """World-space triangle soup of every visible Static mesh: ``(vertices, triangles, owner, objects, skipped)``.

    ``owner (T,)`` indexes ``objects`` (instances' triangles, after them, have owners ``>= len(objects)``);
    ``skipped`` lists ``(name, reason)`` of meshes left out
    (see :func:`static_caster_parts`).
    """
    parts, objects, skipped = static_caster_parts(scene, depsgraph, view_layer)
    v, t, owner = concatenate(parts)
    return v, t, owner, objects, skipped


def culls_back_faces(obj):
    """True when every material slot of ``obj`` holds a material with Backface Culling on (the setting
    Material Preview and EEVEE honour; shlight draws a receiver in one draw, so a mixed mesh is two-sided)."""
    mats = [slot.material for slot in getattr(obj, "material_slots", ())]
    return bool(mats) and all(m is not None and m.use_backface_culling for m in mats)
