"""PRT scene bakes of mesh instances (collection instances, geometry-nodes instances), stored on the instancer.

An instance has no mesh of its own: the PRT scene bake of each instance whose source object is Static lives
on the object that instances it, ID property ``shl_instance_vis`` (dict): one entry per instance, keyed by
:func:`instance_key` (source object name and the depsgraph's ``persistent_id``), each a dict with ``source``,
``order``, ``vertices`` (the source's evaluated vertex count), ``matrix`` (16 floats row-major, the
instance's world matrix at bake time), ``bake_id``, and the two-sided bake as float arrays: ``coeffs`` (the
front hemisphere, C order of ``(V, K)``), ``back`` (the same around the opposite axis) and ``axes`` (``(V, 3)``,
the bake axes in the source's object space), as ``prt_storage`` stores them on meshes. An instance whose source
has large faces (or, with Refine All Meshes, varying shadows) is baked on a refined copy of the source's mesh, as an
object is (``prt_refined``): its entry holds ``refined`` (a pointer to the copy's mesh datablock, in the source's
object space, with the PRT attributes of ``prt_storage``) in place of ``coeffs``/``back``/``axes``.
An entry is used only while the instance's matrix and vertex count are those of the bake
(:func:`read_instance_bake`); otherwise the instance is lit as an unbaked one.
"""
import numpy as np

from ..bake.ray_engine import validate_mesh
from ..errors import InvalidGeometryError

KEY = "shl_instance_vis"
#: matrix entries may differ this much from the baked ones (world units; rotation/scale entries alike)
MATRIX_TOLERANCE = 1e-5


def instance_key(source_name, persistent_id):
    """The storage key of one instance: ``"<source>|<persistent_id ints>"``."""
    return "%s|%s" % (source_name, ",".join(str(int(i)) for i in persistent_id if int(i) != 0x7FFFFFFF))


def write_instance_bakes(instancer, entries):
    """Replace the instance bakes of ``instancer`` (an original object) by ``entries``
    ``{key: (source name, order, front (V, K), back (V, K), axes (V, 3), matrix (4, 4), bake_id[, refined])}``;
    with a ``refined`` mesh (a refined copy holding the bake) front/back/axes are None and ``V`` is the count of
    its ``source_vertices`` meta. Refined copies of the replaced entries that nothing else uses are removed."""
    old = [e.get("refined") for e in (instancer.get(KEY) or {}).values() if e.get("refined") is not None]
    out = {}
    for key, value in entries.items():
        source, order, front, back, axes, matrix, bake_id = value[:7]
        refined = value[7] if len(value) > 7 else None
        entry = {"source": source, "order": int(order),
                 "matrix": [float(x) for x in np.asarray(matrix, float).ravel()], "bake_id": str(bake_id)}
        if refined is not None:
            entry["vertices"] = int(refined.get("shl_vis_meta", {}).get("source_vertices", 0))
            entry["refined"] = refined
        else:
            c = np.ascontiguousarray(front, np.float32)
            entry.update(vertices=int(c.shape[0]), coeffs=c.ravel().tolist(),
                         back=np.ascontiguousarray(back, np.float32).ravel().tolist(),
                         axes=np.ascontiguousarray(axes, np.float32).ravel().tolist())
        out[key] = entry
    instancer[KEY] = out
    if old:
        import bpy
        for mesh in old:
            if mesh.users == 0 and mesh.name in bpy.data.meshes:
                bpy.data.meshes.remove(mesh)


def gather_instances(parts, keys, left_out, selected, notes, make_receiver):
    """Receivers of the Static mesh instances a SCENE bake bakes: ``parts``/``keys``/``left_out`` as
    ``scene_arrays.instance_parts(..., with_keys=True)`` gives them, ``selected`` the names of the selected objects
    (empty: every instance; else only those of a selected instancer), ``make_receiver(part, instancer, key)``. Notes
    of instances left out or skipped go to ``notes``."""
    for name, reason in left_out:
        notes.append(("WARNING", "instance %s left out: %s" % (name, reason)))
    out = []
    for part, (holder, key) in zip(parts, keys):
        if selected and holder not in selected:
            continue
        try:
            validate_mesh(part.vertices, part.triangles, part.name)
        except InvalidGeometryError as exc:
            notes.append(("WARNING", "%s skipped: %s" % (part.name, exc)))
            continue
        out.append(make_receiver(part, holder, key))
    return out


def commit_instances(baked, order, bake_id):
    """Write the instance bakes ``{instancer name: [(key, source name, front, back, axes, matrix[, refined]),
    ...]}`` (every instancer checked to exist) with :func:`write_instance_bakes`; returns the report's sentence
    ("" for none)."""
    import bpy
    for holder, entries in baked.items():
        write_instance_bakes(bpy.data.objects[holder], {e[0]: (e[1], order) + tuple(e[2:6]) + (bake_id,) + tuple(e[6:])
                                                        for e in entries})
    count = sum(len(v) for v in baked.values())
    if not count:
        return ""
    refined = sum(1 for v in baked.values() for e in v if len(e) > 6 and e[6] is not None)
    return "; %d instance%s baked on their instancers (%s%s)" % (
        count, "" if count == 1 else "s", ", ".join(sorted(baked)),
        "; %d of them on refined copies" % refined if refined else "")


def has_instance_bakes(instancer):
    return instancer.get(KEY) is not None


def read_instance_bake(instancer, key, order, vertices, matrix):
    """``((front, back) (V, order^2) float32 and axes (V, 3), bake_id)`` of one instance's two-sided bake, or
    ``(None, why)`` when there is none or it does not fit: another vertex count, a lower order, a one-sided
    entry, or the instance moved since the bake."""
    group = instancer.get(KEY)
    if group is None or key not in group:
        return None, "no instance bake"
    entry = group[key]
    k = int(order) * int(order)
    stored = int(entry["order"])
    if stored < int(order):
        return None, "instance bake order %d is below %d" % (stored, int(order))
    if int(entry["vertices"]) != int(vertices):
        return None, "instance bake has %d vertices, the mesh %d" % (int(entry["vertices"]), int(vertices))
    baked = np.array(entry["matrix"][:], float).reshape(4, 4)
    if not np.allclose(baked, np.asarray(matrix, float), atol=MATRIX_TOLERANCE, rtol=0.0):
        return None, "the instance moved since its bake"
    if entry.get("refined") is not None:
        return None, "the instance is baked on a refined copy"
    if "back" not in entry or "axes" not in entry:
        return None, "one-sided instance bake of an older version: re-bake"
    nv = int(entry["vertices"])
    front = np.array(entry["coeffs"][:], np.float32).reshape(nv, stored * stored)
    back = np.array(entry["back"][:], np.float32).reshape(nv, stored * stored)
    axes = np.array(entry["axes"][:], np.float32).reshape(nv, 3)
    return (front[:, :k], back[:, :k], axes), str(entry.get("bake_id", ""))


def read_refined_instance(instancer, key, order, vertices, matrix):
    """``(copy mesh, bake_id)`` of one instance baked on a refined copy (the source's evaluated mesh has
    ``vertices``, the instance's world matrix is ``matrix``), or ``(None, why)``: no such entry, another source
    vertex count, a lower order, or the instance moved since the bake."""
    group = instancer.get(KEY)
    if group is None or key not in group or group[key].get("refined") is None:
        return None, "no refined instance bake"
    entry = group[key]
    if int(entry["order"]) < int(order):
        return None, "instance bake order %d is below %d" % (int(entry["order"]), int(order))
    if int(entry["vertices"]) != int(vertices):
        return None, "instance bake has %d vertices, the mesh %d" % (int(entry["vertices"]), int(vertices))
    baked = np.array(entry["matrix"][:], float).reshape(4, 4)
    if not np.allclose(baked, np.asarray(matrix, float), atol=MATRIX_TOLERANCE, rtol=0.0):
        return None, "the instance moved since its bake"
    return entry["refined"], str(entry.get("bake_id", ""))


def refined_instance_count(instancer):
    """How many of ``instancer``'s instance bakes are held by refined copies (the panel's line)."""
    return sum(1 for e in (instancer.get(KEY) or {}).values() if e.get("refined") is not None)


def describe_instances(obj):
    """Panel line of the instance bakes ``obj`` holds as an instancer (``instance_storage``): "Instances: N baked
    here (R on refined copies, P per vertex)", or None without any."""
    count = len(obj.get(KEY) or {})
    if not count:
        return None
    refined = refined_instance_count(obj)
    return "Instances: %d baked here (%d on refined copies, %d per vertex)" % (count, refined, count - refined)
