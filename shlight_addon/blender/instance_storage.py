"""PRT scene bakes of mesh instances (collection instances, geometry-nodes instances), stored on the instancer.

An instance has no mesh of its own: the PRT scene bake of each instance whose source object is Static lives
on the object that instances it, ID property ``shl_instance_vis`` (dict): one entry per instance, keyed by
:func:`instance_key` (source object name and the depsgraph's ``persistent_id``), each a dict with ``source``,
``order``, ``vertices`` (the source's evaluated vertex count), ``matrix`` (16 floats row-major, the
instance's world matrix at bake time), ``bake_id``, and the two-sided bake as float arrays: ``coeffs`` (the
front hemisphere, C order of ``(V, K)``), ``back`` (the same around the opposite axis) and ``axes`` (``(V, 3)``,
the bake axes in the source's object space), as ``prt_storage`` stores them on meshes.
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
    ``{key: (source name, order, front (V, K), back (V, K), axes (V, 3), matrix (4, 4), bake_id)}``."""
    out = {}
    for key, (source, order, front, back, axes, matrix, bake_id) in entries.items():
        c = np.ascontiguousarray(front, np.float32)
        out[key] = {"source": source, "order": int(order), "vertices": int(c.shape[0]),
                    "matrix": [float(x) for x in np.asarray(matrix, float).ravel()], "bake_id": str(bake_id),
                    "coeffs": c.ravel().tolist(),
                    "back": np.ascontiguousarray(back, np.float32).ravel().tolist(),
                    "axes": np.ascontiguousarray(axes, np.float32).ravel().tolist()}
    instancer[KEY] = out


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
    """Write the instance bakes ``{instancer name: [(key, source name, front, back, axes, matrix), ...]}`` (every
    instancer checked to exist) with :func:`write_instance_bakes`; returns the report's sentence ("" for none)."""
    import bpy
    for holder, entries in baked.items():
        write_instance_bakes(bpy.data.objects[holder], {key: (source, order, front, back, axes, matrix, bake_id)
                                                        for key, source, front, back, axes, matrix in entries})
    count = sum(len(v) for v in baked.values())
    if not count:
        return ""
    return "; %d instance%s baked on their instancers (%s)" % (count, "" if count == 1 else "s",
                                                              ", ".join(sorted(baked)))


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
    if "back" not in entry or "axes" not in entry:
        return None, "one-sided instance bake of an older version: re-bake"
    nv = int(entry["vertices"])
    front = np.array(entry["coeffs"][:], np.float32).reshape(nv, stored * stored)
    back = np.array(entry["back"][:], np.float32).reshape(nv, stored * stored)
    axes = np.array(entry["axes"][:], np.float32).reshape(nv, 3)
    return (front[:, :k], back[:, :k], axes), str(entry.get("bake_id", ""))
