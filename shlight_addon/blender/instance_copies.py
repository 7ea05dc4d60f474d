"""Draw batches of mesh instances baked on refined copies (``instance_storage`` entries with ``refined``).

An instance whose source has large faces is baked, like an object, on a refined copy of the source's mesh
(``prt_refined``): a mesh datablock in the source's object space carrying the two-sided PRT attributes. The draw
shows that copy with the instance's matrix, its PRT halves ordered per corner by the triangle's winding
(``receiver_cache.corner_sides``), one vertex per corner. Batches are cached per (instancer, key, bake id, copy).
"""
import gpu
import numpy as np

from .receiver_cache import corner_sides, read_prt, read_uv, vertex_buffer, vis_slots
from .receiver_mesh import read_draw_mesh

_batches = {}


def copy_batch(orig, copy, order, ident, report):
    """The GPU batch of the refined copy ``copy`` of the instance ``ident`` = (instancer, key, bake id) of the
    source object ``orig``, or None when its bake cannot be used (reported by ``read_prt``)."""
    key = tuple(ident) + (copy.session_uid, int(order))
    batch = _batches.get(key)
    if batch is not None:
        return batch
    copy.calc_loop_triangles()
    read = read_draw_mesh(copy)
    if len(read.corner_vert) == 0 or not np.all(np.isfinite(read.co)):
        return None
    prt, _meta, axes = read_prt(orig, order, report, len(read.co), copy)
    if prt is None:
        return None
    tri_v = np.asarray(read.corner_vert, np.int64)
    vis = corner_sides(prt, axes, read.co, tri_v)
    vbo = vertex_buffer(np.ascontiguousarray(np.asarray(read.co, np.float32)[tri_v]),
                        np.ascontiguousarray(read.corner_normals, np.float32),
                        np.ascontiguousarray(read_uv(copy, read.loops, read.loop_count), np.float32), vis_slots(vis))
    batch = gpu.types.GPUBatch(type="TRIS", buf=vbo)
    if len(_batches) > 1024:
        _batches.clear()
    _batches[key] = batch
    return batch


def clear_caches():
    """Drop the cached batches (file load, add-on reload, a new GPU context)."""
    _batches.clear()
