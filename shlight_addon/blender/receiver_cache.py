"""The receiver mesh cache: each receiver's evaluated mesh in the draw's vertex layout, as GPU buffers.

Cached per object (name + ``session_uid``): topology-derived arrays (corner -> vertex indices, UVs, the PRT
per corner, the merged corners and the index buffer) and, for receivers that do not deform, the batch
itself, until an edit (``forget``: the viewport's depsgraph handler passes the ids of geometry updates) or
a topology / bake change. Deforming receivers (armature, modifiers, shape keys, role Dynamic) re-read
positions and normals every frame (``foreach_get``) into a new vertex buffer (Blender's Python API cannot
refill a used static buffer). Baked instances get their own batch (``instance_batch``).
"""
import gpu
import numpy as np

from ..shading import shader_source as src
from . import prt_storage
from .prt_refined import drawn_copy
from .receiver_mesh import DrawMesh, read_draw_mesh
from .roles import resolved_role

_meshes = {}
_instance_batches = {}   # (instancer, key, bake id, source topology) -> GPUBatch with the instance's own PRT


class _Warnings:
    """What ``read_prt`` reports into: ``warnings`` (a list of messages)."""

    def __init__(self):
        self.warnings = []


def vertex_format(vis=True):
    """Receiver vertex format: ``pos``, ``nor``, ``uv`` and (``vis``) the PRT slots ``vis0..7``."""
    fmt = gpu.types.GPUVertFormat()
    fmt.attr_add(id="pos", comp_type="F32", len=3, fetch_mode="FLOAT")
    fmt.attr_add(id="nor", comp_type="F32", len=3, fetch_mode="FLOAT")
    fmt.attr_add(id="uv", comp_type="F32", len=2, fetch_mode="FLOAT")
    for a in range(src.VERTEX_VIS_SLOTS if vis else 0):
        fmt.attr_add(id="vis%d" % a, comp_type="F32", len=4, fetch_mode="FLOAT")
    return fmt


def vis_slots(vis):
    """The ``VERTEX_VIS_SLOTS`` contiguous (N, 4) columns of per-vertex visibility ``vis (N, 32)``."""
    return [np.ascontiguousarray(vis[:, 4 * a:4 * a + 4]) for a in range(src.VERTEX_VIS_SLOTS)]


def vertex_buffer(pos, nor, uv, slots=None):
    """A ``GPUVertBuf`` of the receiver format: ``pos``, ``nor`` (N, 3), ``uv`` (N, 2) and the visibility
    ``slots`` (:func:`vis_slots`; None: the format without them)."""
    vbo = gpu.types.GPUVertBuf(vertex_format(slots is not None), len(pos))
    vbo.attr_fill("pos", pos)
    vbo.attr_fill("nor", nor)
    vbo.attr_fill("uv", uv)
    for a, slot in enumerate(slots or ()):
        vbo.attr_fill("vis%d" % a, slot)
    return vbo


def deforms(orig):
    """Whether the receiver's evaluated mesh can change from frame to frame (read every frame)."""
    if resolved_role(orig) == "DYNAMIC" or len(orig.modifiers) or orig.data.shape_keys is not None:
        return True
    return False



def read_prt(orig, order, report, evaluated_vertices=None, mesh=None):
    """``(coeffs (V, 32) float32, meta, axes (V, 3))`` of an object's two-sided PRT bake: columns 0-15 the
    front hemisphere, 16-31 the back one (each zero padded), ``axes`` the object-space bake axes; coeffs None
    when missing or unusable (reported): no bake on a Static / Static-moving receiver, a one-sided bake of an
    older version, bake order below ``order``, damaged attributes, or ``evaluated_vertices`` (the drawn
    mesh's vertex count) differing from the bake's. ``mesh``: the mesh holding the bake (a refined copy,
    ``prt_refined.drawn_copy``; None: the object's own)."""
    refined = mesh is not None
    mesh = orig.data if mesh is None else mesh
    meta = prt_storage.read_meta(mesh)
    role = resolved_role(orig)
    if meta is None and orig.data.shl_refined is not None:
        report.warnings.append("%s: its refined visibility bake is stale (the mesh changed since): drawn without "
                               "static shadows (re-bake)" % orig.name)
        return None, None, None
    if meta is None:
        if role == "STATIC":
            report.warnings.append("%s: no visibility bake (shading without static shadows)" % orig.name)
        elif role == "STATIC_MOVING":
            report.warnings.append("%s: no self visibility bake (Bake Self for its own shadows)" % orig.name)
        return None, None, None
    if role == "STATIC_MOVING" and meta.get("mode", "SCENE") != "SELF":
        report.warnings.append("%s: Static Moving but baked in Scene mode; its shadows stay where it was baked "
                               "(Bake Self)" % orig.name)
    if meta.get("mode", "SCENE") == "SCENE" and orig.data.users > 1 and meta.get("geometry_hash") and not refined \
            and meta["geometry_hash"] != prt_storage.geometry_hash(orig, "SCENE"):
        # a mesh several objects use holds one place's scene bake: not this object's (it moved, or shares it)
        report.warnings.append("%s: its mesh %s is shared with other objects and holds the scene bake of another "
                               "place (Bake Scene with Make Single User): bake ignored" % (orig.name, mesh.name))
        return None, meta, None
    bake_order = int(meta.get("order", 0))
    if bake_order < order:
        report.warnings.append("%s: visibility bake order %d is below the scene order %d (SH Order): re-bake "
                               "(ignored)" % (orig.name, bake_order, order))
        return None, meta, None
    if int(meta.get("sides", 1)) != prt_storage.SIDES:
        report.warnings.append("%s: one-sided visibility bake of an older version (wrong where seen from "
                               "behind): re-bake (ignored)" % orig.name)
        return None, meta, None
    if bake_order != order:
        report.warnings.append("%s: visibility bake order %d differs from the scene order %d (SH Order; truncated)"
                               % (orig.name, bake_order, order))
    sides = prt_storage.read_two_sided(mesh)
    if sides is None or not all(np.all(np.isfinite(x)) for x in sides):
        report.warnings.append("%s: visibility bake attributes missing or invalid (ignored)" % orig.name)
        return None, meta, None
    front, back, axes = sides
    if evaluated_vertices is not None and front.shape[0] != evaluated_vertices:
        report.warnings.append("%s: visibility bake has %d vertices, the evaluated mesh %d (a modifier changes the "
                               "vertex count): bake ignored" % (orig.name, front.shape[0], evaluated_vertices))
        return None, meta, None
    out = np.zeros((front.shape[0], 32), np.float32)
    k = order * order
    out[:, :k] = front[:, :k]
    out[:, 16:16 + k] = back[:, :k]
    return out, meta, axes


def corner_sides(vis, axes, co, corner_vert):
    """``(3T, 32)`` per-corner PRT of a two-sided bake, its halves ordered for the shader: columns 0-15 the
    set of the side the triangle's winding normal faces (drawn when ``gl_FrontFacing``), 16-31 the other.

    ``vis (V, 32)`` front | back around the vertex axes ``axes (V, 3)`` (object space), ``co (V, 3)``
    object-space positions, ``corner_vert (3T,)``. A corner whose axis points against its triangle's
    winding normal swaps the halves, so that flipping a face's winding changes nothing on screen.
    """
    t = np.asarray(corner_vert, np.int64).reshape(-1, 3)
    p = np.asarray(co, np.float64)
    wind = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])            # (T, 3)
    agree = np.einsum("tj,tcj->tc", wind, np.asarray(axes, np.float64)[t]).reshape(-1) >= 0.0
    per = vis[t.reshape(-1)]
    return np.where(agree[:, None], per, np.concatenate([per[:, 16:], per[:, :16]], axis=1))


class _MeshEntry:
    __slots__ = ("topo", "corner_vert", "uv", "vis", "vis_slots", "batch", "static_key", "has_prt", "prt_mode",
                 "vbo", "warnings", "rep", "inv", "ibo", "rep_of", "uv_rep")
    # rep (U,) corner standing for each distinct (vertex, uv, normal) corner, inv (3T,) its distinct id
    # (the vbo holds U vertices; the ibo indexes them: llvmpipe shades each once)


def read_mesh(ob, orig, report, with_uv, full=True):
    """``receiver_mesh.DrawMesh`` of the evaluated object ``ob`` (one ``to_mesh``), or None when it has no
    faces or invalid coordinates (reported). ``full=False`` reads only the loop-triangle vertices
    (``corner_vert``; ``co`` is then an empty ``(V, 0)`` placeholder): enough to validate a cached
    static batch."""
    copy = drawn_copy(orig)              # a refined PRT copy is drawn in place of the mesh (issue 19)
    mesh = ob.to_mesh() if copy is None else copy
    try:
        mesh.calc_loop_triangles()
        nt = len(mesh.loop_triangles)
        if nt == 0:
            report.warnings.append("%s: no faces (skipped)" % orig.name)
            return None
        if not full:
            r = DrawMesh()
            r.corner_vert = np.empty(nt * 3, np.int32)
            mesh.loop_triangles.foreach_get("vertices", r.corner_vert)
            r.co = np.empty((len(mesh.vertices), 0), np.float32)
            return r
        r = read_draw_mesh(mesh)
        if not np.all(np.isfinite(r.co)):
            report.warnings.append("%s: NaN or infinite coordinates (skipped)" % orig.name)
            return None
        if with_uv:
            r.uv = read_uv(mesh, r.loops, r.loop_count)
        return r
    finally:
        if copy is None:
            ob.to_mesh_clear()


def read_uv(mesh, loops, loop_count):
    """``(3T, 2)`` float32 active-UV of each corner (zeros without a UV map)."""
    uv_layer = mesh.uv_layers.active
    if uv_layer is None or len(uv_layer.uv) != loop_count:
        return np.zeros((len(loops), 2), np.float32)
    uv = np.empty(loop_count * 2, np.float32)
    uv_layer.uv.foreach_get("vector", uv)
    return uv.reshape(loop_count, 2)[loops]


def _uv_of(ob, read):
    """The corner UVs of ``read`` (a read without them: one extra ``to_mesh``, only when the topology changed)."""
    if read.uv is not None:
        return read.uv
    copy = drawn_copy(ob.original)
    if copy is not None:
        return read_uv(copy, read.loops, read.loop_count)
    mesh = ob.to_mesh()
    try:
        return read_uv(mesh, read.loops, read.loop_count)
    finally:
        ob.to_mesh_clear()


def mesh_entry(ob, orig, order, report, unit_vs=False, unit_vs_variant=True, trusted=False):
    """Cached per-object data; returns ``(entry, batch)`` with the batch valid for this frame, or
    ``(None, None)`` when the mesh cannot be drawn (reported).

    ``unit_vs``: the receiver samples no volume this frame, so a deforming receiver without a PRT bake (whose
    vertex buffer is new every frame) is drawn by the unit-V_s variants only (``unit_vs_variant``,
    ``DrawSettings.unit_vs_variant``) and its buffer leaves out the (zero) PRT slots. ``trusted``: the caller
    knows nothing was edited since this receiver's kept batch was last drawn (``frame_cache``): no re-read.
    """
    key = (orig.name, orig.session_uid)
    moving = deforms(orig)
    entry = _meshes.get(key)
    if trusted and entry is not None and not moving and entry.batch is not None and entry.topo[3] == order:
        report.warnings.extend(entry.warnings)
        return entry, entry.batch
    # a cached static batch needs only the topology check (the corner vertices): read the rest
    # only when the batch must be rebuilt (always for deforming objects)
    read = read_mesh(ob, orig, report, with_uv=entry is None, full=moving or entry is None)
    if read is None:
        return None, None
    tri_v = read.corner_vert
    nt, nv = tri_v.size // 3, len(read.co)
    copy = drawn_copy(orig)
    meta = prt_storage.read_meta(orig.data if copy is None else copy) or {}
    # the mesh itself (an object given another mesh, Alt+D) and the bake (``bake_id``: two bakes within one second
    # share ``baked_at``) re-read the PRT
    topo = (nv, nt, int(np.sum(tri_v[::max(1, nt // 64)], dtype=np.int64)), order,
            str(meta.get("baked_at", "")), str(meta.get("bake_id", "")), int(meta.get("order", 0)),
            str(meta.get("mode", "")), orig.data.session_uid, None if copy is None else copy.session_uid)
    static_key = (topo, orig.data.session_uid, orig.data.is_editmode)
    if entry is not None and entry.topo == topo and not moving and entry.batch is not None \
            and entry.static_key == static_key:
        report.warnings.extend(entry.warnings)
        return entry, entry.batch
    if read.co.shape[1] != 3:                        # partial read (static cache check) missed: read all
        read = read_mesh(ob, orig, report, with_uv=entry is None or entry.topo != topo)
        if read is None:
            return None, None
    if entry is None or entry.topo != topo:
        entry = _MeshEntry()
        entry.topo = topo
        entry.vbo = entry.batch = entry.static_key = None
        entry.corner_vert = tri_v.copy()
        entry.uv = np.ascontiguousarray(_uv_of(ob, read), np.float32)
        entry_report = _Warnings()
        prt, meta, axes = read_prt(orig, order, entry_report, nv, copy)
        entry.warnings = entry_report.warnings
        entry.has_prt = prt is not None
        entry.prt_mode = (meta or {}).get("mode", "SCENE")
        entry.vis = (corner_sides(prt, axes, read.co, tri_v) if prt is not None
                     else np.zeros((nt * 3, 4 * src.VERTEX_VIS_SLOTS), np.float32))
        entry.vis_slots = None
        entry.rep = entry.inv = entry.ibo = entry.rep_of = entry.uv_rep = None
        _meshes[key] = entry
    report.warnings.extend(entry.warnings)
    nrm = np.ascontiguousarray(read.corner_normals, np.float32)
    bits = nrm.view(np.int32)                   # exact comparison, as the merge keys (np.take: ~4x fancy indexing)
    if entry.rep is None or not np.array_equal(np.take(bits, entry.rep_of, axis=0), bits):
        _share_corners(entry, nrm)              # first frame, or merged corners' normals now differ
    rep = entry.rep
    vis = not (moving and unit_vs and unit_vs_variant and not entry.has_prt)
    vbo = vertex_buffer(np.take(np.asarray(read.co, np.float32), np.take(tri_v, rep), axis=0),
                        np.take(nrm, rep, axis=0), entry.uv_rep, entry.vis_slots if vis else None)
    batch = gpu.types.GPUBatch(type="TRIS", buf=vbo, elem=entry.ibo)
    entry.vbo = vbo
    entry.static_key = static_key
    entry.batch = None if moving else batch
    return entry, batch


def _share_corners(entry, corner_normals):
    """Merge the corners that carry the same vertex, UV and normal (``entry.rep`` / ``entry.inv``; exact
    float equality, so a merged vertex draws exactly what each corner did) and rebuild what indexes them:
    the PRT slots and the index buffer."""
    cv = entry.corner_vert
    key = np.empty((cv.size, 6), np.float32)
    key[:, 0] = cv.view(np.float32) if cv.dtype == np.int32 else cv.astype(np.int32).view(np.float32)
    key[:, 1:3] = entry.uv
    key[:, 3:6] = corner_normals
    rows = np.ascontiguousarray(key).view(np.dtype((np.void, 24))).reshape(-1)
    _, rep, inv = np.unique(rows, return_index=True, return_inverse=True)
    entry.rep, entry.inv = rep.astype(np.int64), inv.reshape(-1).astype(np.int32)
    entry.rep_of = entry.rep[entry.inv]         # (3T,) the corner each corner is drawn as
    entry.uv_rep = np.ascontiguousarray(entry.uv[entry.rep])
    vis = entry.vis[entry.rep]
    entry.vis_slots = vis_slots(vis)
    entry.ibo = gpu.types.GPUIndexBuf(type="TRIS", seq=entry.inv.reshape(-1, 3))



_instance_batches = {}   # (instancer, key, bake id, source topology) -> GPUBatch with the instance's own PRT


def instance_batch(ob, orig, entry, ident, sides, report):
    """The batch of one baked instance: the source's geometry (its entry's merged corners and index buffer)
    with the instance's two-sided PRT (``sides`` = front, back, axes) in the visibility slots, each corner's
    halves ordered by its triangle's winding (:func:`corner_sides`); cached per instance bake and source
    topology."""
    ck = ident + (entry.topo,)
    batch = _instance_batches.get(ck)
    if batch is not None:
        return batch
    read = read_mesh(ob, orig, report, with_uv=False)
    front, back, axes = sides
    if read is None or len(read.co) != front.shape[0] or entry.rep is None:
        return None
    k = min(front.shape[1], 16)
    vis32 = np.zeros((front.shape[0], 32), np.float32)
    vis32[:, :k] = front[:, :k]
    vis32[:, 16:16 + k] = back[:, :k]
    tri_v = entry.corner_vert
    vis = np.take(corner_sides(vis32, axes, read.co, tri_v), entry.rep, axis=0)
    vbo = vertex_buffer(np.take(np.asarray(read.co, np.float32), np.take(tri_v, entry.rep), axis=0),
                        np.take(np.ascontiguousarray(read.corner_normals, np.float32), entry.rep, axis=0),
                        entry.uv_rep, vis_slots(vis))
    batch = gpu.types.GPUBatch(type="TRIS", buf=vbo, elem=entry.ibo)
    if not deforms(orig):
        if len(_instance_batches) > 4096:
            _instance_batches.clear()
        _instance_batches[ck] = batch
    return batch


def entries():
    """The cached entries (``{(object name, session_uid): entry}``, read-only use: tests, the panel)."""
    return dict(_meshes)


def forget(ids):
    """Drop the cached buffers of the objects or meshes with these ``session_uid``s (their geometry changed:
    the viewport's ``depsgraph_update_post`` handler)."""
    ids = set(ids)
    for key in [k for k, e in _meshes.items() if k[1] in ids or e.topo[8] in ids]:
        del _meshes[key]
    for key in [k for k in _instance_batches if k[-1][8] in ids]:
        del _instance_batches[key]


def clear_caches():
    """Drop every cached receiver buffer (file load, add-on reload)."""
    _meshes.clear()
    _instance_batches.clear()
