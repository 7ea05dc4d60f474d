"""Refined copies: the PRT bake of a large-faced receiver on a tessellated copy of its mesh (issue 19).

The user's mesh stays as it is. The copy is a separate mesh datablock ``<mesh>.shl_refined``, referenced from
the source mesh by the pointer property ``Mesh.shl_refined`` (so it is saved with the .blend and linked to no
scene), carrying, in the source's object space:

* positions and triangles of the refinement (:mod:`..bake.refined_bake`) of the source's evaluated mesh,
  split at corners whose normals differ (sharp edges keep flat normals);
* per corner: custom normals and every UV map of the source, interpolated from the parent triangle's corners
  with ``corner_bary``; per face: the parent's material index (the source's materials, in its order);
* the two-sided PRT attributes of ``prt_storage`` and its ``shl_vis_meta``, plus ``kind`` = "REFINED",
  ``source_hash`` (``prt_storage.geometry_hash(source object, "SELF")``: the object-space geometry the copy
  was made from) and ``source_vertices``.

:func:`fresh_copy` is what every reader uses: the copy, or None when there is none or the source was edited
since (then the source mesh is drawn, without the stale copy's shadows).
"""
from dataclasses import replace

import bpy
import numpy as np
from bpy.props import BoolProperty, FloatProperty, IntProperty, PointerProperty

from ..bake.refine import RefineOptions
from ..bake.refined_bake import RefinedTwoSidedBake, forced_split_estimate
from ..bake.two_sided import vertex_axes
from . import prt_storage
from .scene_arrays import matrix_to_numpy

PROP = "shl_refined"
SUFFIX = ".shl_refined"
KIND = "REFINED"


class SHLIGHT_PG_refine(bpy.types.PropertyGroup):
    """Scene settings of the refined bake (``Scene.shl_refine``)."""
    enabled: BoolProperty(
        name="Refine Large Faces", default=True,
        description="Bake Scene / Bake Self bake meshes with faces larger than Max Edge on a refined copy, split "
                    "where the shadows vary (the mesh itself is not changed); other meshes are baked per vertex")
    tolerance: FloatProperty(
        name="Tolerance", default=RefineOptions.tolerance, min=0.002, max=0.5, precision=3,
        description="An edge is split where the visibility at its midpoint differs from its ends' mean by more "
                    "than this fraction of open sky")
    # metres of the real world (not scene units): the bake divides them by the scene's Unit Scale
    min_edge: FloatProperty(name="Min Edge (m)", default=RefineOptions.min_edge, min=0.005, soft_max=2.0,
                            description="Edges this short (in metres: scene units x Unit Scale) are not split")
    max_edge: FloatProperty(name="Max Edge (m)", default=RefineOptions.max_edge, min=0.01, soft_max=10.0,
                            description="Edges longer than this (in metres: scene units x Unit Scale) are always "
                                        "split; a mesh with such edges is refined")
    max_vertices: IntProperty(name="Max Vertices", default=RefineOptions.max_vertices, min=1000,
                              description="Vertex budget of one refined copy (the largest errors are split first)")
    all_meshes: BoolProperty(
        name="All Meshes", default=RefineOptions.any_mesh,
        description="Refine every baked mesh where its shadows vary, not only meshes with edges over Max Edge "
                    "(tighter contact shadows on dense floors; costs bake time on every mesh)")
    contacts: BoolProperty(
        name="Contacts", default=True,
        description="Meshes with no edge over Max Edge are refined where they touch or pass into other geometry "
                    "(a box pushed into a floor, a crate on it) and the shadows vary there, down to Min Edge "
                    "Fraction; a mesh whose contacts split nothing keeps its per-vertex bake")
    min_edge_fraction: FloatProperty(
        name="Min Edge Fraction", default=0.3, min=0.0, max=1.0, precision=3,
        description="With All Meshes or Contacts (on meshes with no edge over Max Edge): edges are split down to "
                    "this fraction of their original face's longest edge where that is shorter than Min Edge "
                    "(0: Min Edge alone)")


def unit_scale(scene):
    """Metres per scene unit (``scene.unit_settings.scale_length``; 1 where unset or not positive)."""
    scale = float(scene.unit_settings.scale_length or 1.0)
    return scale if scale > 0.0 else 1.0


def options_from(settings, scale=1.0, enabled=None):
    """:class:`RefineOptions` of a ``SHLIGHT_PG_refine`` in scene units (its lengths are metres, divided by
    ``scale`` metres per unit); None when refinement is off (``enabled``: None follows ``settings.enabled``)."""
    if settings is None or not (settings.enabled if enabled is None else enabled):
        return None
    s = float(scale) if scale and scale > 0.0 else 1.0
    return RefineOptions(tolerance=float(settings.tolerance), min_edge=float(settings.min_edge) / s,
                         max_edge=max(float(settings.max_edge), float(settings.min_edge)) / s,
                         max_vertices=int(settings.max_vertices), any_mesh=bool(settings.all_meshes),
                         min_edge_fraction=float(settings.min_edge_fraction) if settings.all_meshes else 0.0,
                         contacts=bool(settings.contacts), contact_edge_fraction=float(settings.min_edge_fraction))


def scene_options(scene, enabled=None):
    """:func:`options_from` of ``scene.shl_refine`` with the scene's :func:`unit_scale` (None: refinement off)."""
    return options_from(scene.shl_refine, unit_scale(scene), enabled)


#: metres per unit of the units a model is commonly made in (metre, foot, decimetre, inch, centimetre, millimetre)
COMMON_UNITS = (1.0, 0.3048, 0.1, 0.0254, 0.01, 0.001)
#: the size (metres) a scene brought to be lit is taken to have: rooms and buildings are metres to tens of metres
TYPICAL_SIZE_M = 10.0


def suggested_unit_scale(size_units):
    """The Unit Scale (metres per unit) to suggest for a mesh ``size_units`` scene units across: of
    :data:`COMMON_UNITS`, the one that makes it closest (in ratio) to :data:`TYPICAL_SIZE_M` (831 units: 0.01,
    an 8.3 m room in centimetres)."""
    size = max(float(size_units), 1e-12)
    return min(COMMON_UNITS, key=lambda u: abs(np.log(size * u / TYPICAL_SIZE_M)))


def scale_problem(name, source, options, scale=1.0):
    """A warning (or None) when refining ``source`` (:class:`RefineSource`) would spend the vertex budget on the
    forced splits alone: its forced-split estimate exceeds ``options.max_vertices``. Such a mesh is usually in
    other units than the scene thinks (an OBJ in centimetres read as metres); the sentence says how big it is in
    metres and what fixes it."""
    need = int(source.estimate[0])
    if need <= options.max_vertices:
        return None
    lo, hi = source.points.min(axis=0), source.points.max(axis=0)
    units = float(np.max(hi - lo))
    size = units * float(scale)
    suggest = suggested_unit_scale(units)
    return ("%s is %.4g m across (Unit Scale %.4g m per unit): splitting its edges to Max Edge %.3g m would need "
            "%d vertices, over the budget of %d, so this bake was made per vertex for every mesh (no shadows inside "
            "large faces; a scene at a wrong scale is baked one way throughout). "
            "If it is not modelled in metres, set Scene Properties > Units > Unit Scale to its metres per unit "
            "(try %g: %.3g m across; 0.01 for centimetres); else raise Max Edge or Max Vertices"
            % (name, size, scale, options.max_edge * scale, need, options.max_vertices, suggest, units * suggest))


def gather_receiver(rec, obj, depsgraph, mode, options, problems, scale=1.0):
    """Mark the receiver ``rec`` of ``obj`` for a refined bake (``rec.refine``, ``rec.source_hash``) when it has an
    edge over ``options.max_edge`` and it is placed EVALUATED. When its forced splits pass the budget the sentence
    of :func:`scale_problem` goes to ``problems`` (see :func:`per_vertex_if_misscaled`)."""
    if options is None or rec.placement != "EVALUATED" or rec.apply_modifiers:
        return
    src = gather_source(obj, depsgraph, mode, options)
    if src is None:
        return
    problem = scale_problem(obj.name, src, options, scale)
    if problem:
        problems.append(problem)
        return
    mark_receiver(rec, src, obj)


def mark_receiver(rec, src, source_obj):
    """``rec.refine`` (large faces) or ``rec.contact_source`` (Contacts: refined after its per-vertex bake when
    that finds contacts, ``prt_contacts.refine_contacts``) of the gathered ``src``."""
    if src.targeted:
        rec.contact_source = src
    else:
        rec.refine = src
    rec.source_hash = prt_storage.geometry_hash(source_obj, "SELF")


def per_vertex_if_misscaled(receivers, problems, notes):
    """A mesh whose forced splits pass the budget means the scene is at a wrong scale: then every receiver of the
    bake is baked per vertex (one way throughout: an object and its copy as an instance, or a room and the crates
    in it, bake alike) and each problem is a warning in ``notes``."""
    if not problems:
        return
    for rec in receivers:
        rec.refine = rec.contact_source = rec.source_hash = None
    notes += [("WARNING", problem) for problem in problems]


def bake_receiver(rec, ray_scene, order, rays, seed, pool, closed, options):
    """Generator: the refined two-sided bake of ``rec.refine`` (fractions in [0, 1]); on finishing, the bake is
    ``rec.refined`` and ``rec``'s counts are set. Returns True when it finished (False: closed early)."""
    src = rec.refine
    bake = RefinedTwoSidedBake(ray_scene, src.points, src.normals, src.triangles, order, rays, seed, pool=pool,
                               closed=closed, options=src.options or options, seeds=src.seeds)
    gen = bake.steps()
    try:
        yield from gen
    finally:
        gen.close()
    if not bake.finished:
        return False
    rec.refined, rec.buried = bake, bake.buried
    rec.rays_traced, rec.invalid_normals = bake.rays_traced, bake.invalid_normals
    rec.fit_points = bake.fit_points
    return True


def budget_note(rec, options):
    """A warning when the refinement of ``rec`` stopped at the vertex budget, else None."""
    r = rec.refined.result
    if not r.budget_hit:
        return None
    return ("%s: the refined copy reached the vertex budget (%d vertices; the largest errors were split first): "
            "raise Max Vertices or Tolerance, or check the scene's Unit Scale" % (rec.object_name, len(r.points)))


def make_copies(targets, meta_of):
    """:func:`make_copy` of every ``(rec, obj)`` of ``targets`` with a finished refined bake, ``meta_of(rec, obj)``
    its meta: ``{object name: copy}``; all are removed again when one fails (nothing of the user's is changed)."""
    copies = {}
    try:
        for rec, obj in targets:
            if rec.refined is not None:
                copies[rec.object_name] = make_copy(obj, rec.refine, rec.refined, meta_of(rec, obj))
    except Exception:
        for copy in copies.values():
            bpy.data.meshes.remove(copy)
        raise
    return copies


class RefineSource:
    """A receiver's corner-split evaluated mesh, gathered before the job (no Blender references kept).

    ``points``/``normals (S, 3)`` and ``triangles (T, 3)`` in bake space (world for SCENE); per loop triangle
    ``corner_normals (T, 3, 3)`` (object space), ``uvs {name: (T, 3, 2)}``, ``material (T,)``; ``matrix (4, 4)``
    the object's world matrix; ``uv_active``/``uv_render`` names."""

    def __init__(self):
        self.points = self.normals = self.triangles = None
        self.corner_normals = self.material = self.matrix = None
        self.uvs, self.uv_active, self.uv_render = {}, None, None
        self.estimate = (0, 0)
        #: Contacts: a mesh with no edge over Max Edge, refined only from its contacts (``options``: the
        #: targeted RefineOptions; ``vertex_of (S,)`` the evaluated vertex of each corner-split vertex, ``seeds``
        #: (S,) where it starts, set after the per-vertex bake)
        self.targeted = False
        self.options = self.vertex_of = self.seeds = None


def _corner_data(mesh):
    """``(co (V, 3), corner vertex (3T,), corner normal (3T, 3), loops (3T,), material (T,))`` of the loop
    triangles of a (temporary, evaluated) mesh."""
    from .receiver_mesh import read_draw_mesh
    dm = read_draw_mesh(mesh)
    nt = len(dm.corner_vert) // 3
    mat = np.zeros(nt, np.int32)
    if nt:
        mesh.loop_triangles.foreach_get("material_index", mat)
    return (np.asarray(dm.co, np.float64), np.asarray(dm.corner_vert, np.int64),
            np.asarray(dm.corner_normals, np.float64), np.asarray(dm.loops, np.int64), mat)


def gather_source(obj, depsgraph, mode, options, matrix=None):
    """The :class:`RefineSource` of ``obj`` when it should be refined (an edge of its corner-split evaluated
    mesh is longer than ``options.max_edge`` in bake space, or ``options.any_mesh``), else None (baked per
    vertex). ``matrix (4, 4)``: the world matrix to place it with (an instance's) instead of the object's."""
    if options is None:
        return None
    ob_eval = obj.evaluated_get(depsgraph)
    mesh = ob_eval.to_mesh()
    try:
        co, cv, cn, loops, mat = _corner_data(mesh)
        uvs = {}
        for layer in mesh.uv_layers:
            buf = np.empty(len(mesh.loops) * 2, np.float32)
            layer.uv.foreach_get("vector", buf)
            uvs[layer.name] = buf.reshape(-1, 2)[loops].reshape(-1, 3, 2)
        active = mesh.uv_layers.active.name if mesh.uv_layers.active is not None else None
        render = next((layer.name for layer in mesh.uv_layers if layer.active_render), None)
        matrix = matrix_to_numpy(ob_eval.matrix_world) if matrix is None else np.asarray(matrix, np.float64)
    finally:
        ob_eval.to_mesh_clear()
    nt = len(cv) // 3
    if nt == 0:
        return None
    # corner-split vertices: one per (vertex, corner normal up to its sign: a face's winding, flipped or not, splits
    # nothing, so the refinement does not depend on it; each corner keeps its own normal on the copy)
    q = np.round(cn * 1e4).astype(np.int64)
    lead = q[np.arange(len(q)), np.argmax(q != 0, axis=1)]
    q *= np.where(lead < 0, -1, 1)[:, None]
    key = np.stack([cv, q[:, 0], q[:, 1], q[:, 2]], axis=1)
    uniq, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    pts, nrm = co[cv[first]], cn[first]
    if mode == "SCENE":
        m3 = matrix[:3, :3]
        pts = pts @ m3.T + matrix[:3, 3]
        nrm = nrm @ np.linalg.inv(m3)
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = nrm / np.where(length > 0, length, 1.0)
    tris = inverse.reshape(nt, 3)
    # the bake's axes are signed by these normals: signed by the consistent orientation of the faces instead (of
    # the corners' normals, whose signs follow each face's winding), neighbours' axes agree whatever the winding,
    # and so do the refinement's midpoints (the unit mean of their ends' axes)
    axes = vertex_axes(pts, tris)
    nrm = np.where((np.linalg.norm(axes, axis=1) > 0.5)[:, None], axes, nrm)
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    targeted = False
    if not options.any_mesh and not np.any(np.linalg.norm(pts[e[:, 0]] - pts[e[:, 1]], axis=1) > options.max_edge):
        if not options.contacts:
            return None
        targeted = True
    src = RefineSource()
    src.targeted, src.vertex_of = targeted, cv[first]
    src.options = replace(options, min_edge_fraction=options.contact_edge_fraction) if targeted else options
    src.points, src.normals, src.triangles = pts, nrm, tris
    src.corner_normals = cn.reshape(nt, 3, 3)
    src.material, src.matrix = mat, matrix
    src.uvs, src.uv_active, src.uv_render = uvs, active, render
    src.estimate = forced_split_estimate(pts, tris, options.max_edge)
    return src


def memory_bytes(vertices, triangles, order=4, uv_maps=1):
    """Bytes a refined copy holds: positions, two-sided PRT (front, back in RGBA attributes) and axes per vertex;
    per corner: vertex index, normal and UVs."""
    k4 = 4 * int(np.ceil(order * order / 4.0))
    per_vertex = 4 * (3 + 2 * k4 + 3)
    per_corner = 4 * (1 + 3 + 2 * uv_maps)
    return int(vertices) * per_vertex + 3 * int(triangles) * per_corner


def _interp(per_corner, bary):
    """``(T', 3, D)`` of the refined corners from ``per_corner (T, 3, D)`` of their parents: ``bary (T', 3, 3)``."""
    return np.einsum("tcj,tjd->tcd", bary, per_corner)


def build_copy(obj, source, bake, meta):
    """:func:`make_copy` then :func:`attach_copy`; returns the copy."""
    copy = make_copy(obj, source, bake, meta)
    attach_copy(obj, copy)
    return copy


def make_copy(obj, source, bake, meta):
    """A new mesh datablock holding the refined copy of ``obj``'s mesh (nothing of the user's is changed yet;
    :func:`attach_copy` links it); ``bake``: a finished :class:`..bake.refined_bake.RefinedTwoSidedBake`.
    On an error the half-made datablock is removed."""
    r = bake.result
    mesh = obj.data
    pts, axes = np.asarray(r.points, np.float64), np.asarray(bake.axes, np.float64)
    m3 = np.asarray(source.matrix, np.float64)[:3, :3]
    if meta["mode"] == "SCENE":      # bake space is world: the copy (and its axes) are in object space
        pts = (pts - source.matrix[:3, 3]) @ np.linalg.inv(m3).T
        axes = axes @ m3
        axes /= np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-300)
    tris = np.asarray(r.triangles, np.int64)
    nt, nv = len(tris), len(pts)
    bary = np.asarray(r.corner_bary, np.float64)
    parent = np.asarray(r.parent, np.int64)
    copy = bpy.data.meshes.new(mesh.name + SUFFIX)
    try:
        _fill_copy(copy, mesh, source, bake, meta, pts, axes, tris, bary, parent)
    except Exception:
        bpy.data.meshes.remove(copy)
        raise
    return copy


def _fill_copy(copy, mesh, source, bake, meta, pts, axes, tris, bary, parent):
    r = bake.result
    nt, nv = len(tris), len(pts)
    copy.vertices.add(nv)
    copy.vertices.foreach_set("co", pts.astype(np.float32).ravel())
    copy.loops.add(3 * nt)
    copy.loops.foreach_set("vertex_index", tris.astype(np.int32).ravel())
    copy.polygons.add(nt)
    copy.polygons.foreach_set("loop_start", np.arange(0, 3 * nt, 3, dtype=np.int32))
    copy.polygons.foreach_set("material_index", np.asarray(source.material, np.int32)[parent])
    copy.update(calc_edges=True)
    for m in mesh.materials:
        copy.materials.append(m)
    for name, uv in source.uvs.items():
        layer = copy.uv_layers.new(name=name)
        layer.uv.foreach_set("vector", _interp(uv[parent].astype(np.float64), bary).astype(np.float32).ravel())
    if source.uv_active is not None and source.uv_active in copy.uv_layers:
        copy.uv_layers.active = copy.uv_layers[source.uv_active]
    if source.uv_render is not None and source.uv_render in copy.uv_layers:
        copy.uv_layers[source.uv_render].active_render = True
    cn = _interp(source.corner_normals[parent], bary).reshape(-1, 3)
    cn /= np.maximum(np.linalg.norm(cn, axis=1, keepdims=True), 1e-300)
    copy.shade_smooth()
    copy.normals_split_custom_set([tuple(v) for v in cn.astype(np.float32).tolist()])
    full = dict(meta)
    full.update(kind=KIND, vertices=nv, source_vertices=len(mesh.vertices), source_mesh=mesh.name,
                triangles=nt, levels=int(r.levels), baked_points=int(len(source.points) + r.baked))
    prt_storage.write_two_sided(copy, bake.front, bake.back, axes.astype(np.float32), full)


def attach_copy(obj, copy):
    """Point ``obj``'s mesh at ``copy`` (a previous copy is removed when nothing else uses it) and drop the
    mesh's own per-vertex PRT attributes."""
    mesh = obj.data
    old = mesh.shl_refined
    mesh.shl_refined = copy
    if old is not None and old != copy and old.users == 0:
        bpy.data.meshes.remove(old)
    remove_vertex_bake(mesh)


def remove_vertex_bake(mesh):
    """Drop the per-vertex PRT attributes and metadata of ``mesh`` (a refined copy now holds its bake)."""
    names = [a.name for a in mesh.attributes if a.name == prt_storage.AXIS_NAME or (
        a.name.startswith(prt_storage.PREFIX) and a.name.rsplit("_", 1)[-1].isdigit())]
    for name in names:
        attr = mesh.attributes.get(name)
        if attr is not None:
            mesh.attributes.remove(attr)
    if prt_storage.META_KEY in mesh:
        del mesh[prt_storage.META_KEY]


def clear_copy(mesh):
    """Unlink the refined copy of ``mesh`` (a per-vertex bake replaces it); removed when nothing else uses it."""
    old = mesh.shl_refined
    if old is None:
        return
    mesh.shl_refined = None
    if old.users == 0:
        bpy.data.meshes.remove(old)


def copy_of(obj):
    """The refined copy the source mesh of ``obj`` points to (fresh or not), or None."""
    if obj is None or obj.type != "MESH" or obj.data is None:
        return None
    return obj.data.shl_refined


def fresh_copy(obj, hash_fn=None):
    """The refined copy of ``obj`` when it matches the source's geometry (``hash_fn(obj, mode)`` as
    ``prt_storage.geometry_hash``, e.g. ``bake_cache.geometry_hash``), else None."""
    copy = copy_of(obj)
    if copy is None:
        return None
    meta = prt_storage.read_meta(copy)
    if not meta or meta.get("kind") != KIND or int(meta.get("vertices", -1)) != len(copy.vertices):
        return None
    if meta.get("source_hash") != (hash_fn or prt_storage.geometry_hash)(obj, "SELF"):
        return None
    return copy


def drawn_copy(obj):
    """:func:`fresh_copy` with the cached hash (``bake_cache``): what the viewport, offscreen and engine draws
    in place of ``obj``'s evaluated mesh (None: draw the object's own mesh)."""
    if copy_of(obj) is None:
        return None
    from .bake_cache import geometry_hash
    return fresh_copy(obj, geometry_hash)


def describe(obj):
    """Panel line of the bake kind of ``obj``: "refined copy: V vertices (from S), M MB" or "per vertex: V
    vertices, M MB", or None without a bake."""
    copy = copy_of(obj)
    if copy is not None:
        meta = prt_storage.read_meta(copy) or {}
        nv, nt = len(copy.vertices), len(copy.polygons)
        mb = memory_bytes(nv, nt, int(meta.get("order", 4)), len(copy.uv_layers)) / 2 ** 20
        return "Refined copy: %d vertices (mesh %d), %.1f MB" % (nv, len(obj.data.vertices), mb)
    meta = prt_storage.read_meta(obj.data)
    if meta is None:
        return None
    k4 = 4 * int(np.ceil(int(meta.get("order", 4)) ** 2 / 4.0))
    mb = len(obj.data.vertices) * 4 * (2 * k4 + 3) / 2 ** 20
    return "Per vertex: %d vertices, %.1f MB" % (len(obj.data.vertices), mb)


def estimate_line(obj, depsgraph, options, mode="SCENE", scale=1.0):
    """Panel line of the cost before baking ``obj`` (vertices after the forced splits to Max Edge, memory);
    ``options`` in scene units, ``scale`` metres per unit. Over the budget: what the bake will do and the fix
    (shorter, :func:`scale_problem` has the full sentence for the report)."""
    src = gather_source(obj, depsgraph, mode, options)
    if src is None or src.targeted:
        return "Bake: per vertex (%d vertices, no edge over %.2f m)%s" % (
            len(obj.data.vertices), options.max_edge * scale if options else 0.0,
            "; refined copy where it touches other geometry and shadows vary" if src is not None else "")
    nv, nt = src.estimate
    if nv > options.max_vertices:
        units = float(np.max(src.points.max(axis=0) - src.points.min(axis=0)))
        return ("Bake: per vertex: %.4g m across needs %d vertices at Max Edge, over budget; "
                "check Units > Unit Scale (try %g)" % (units * scale, nv, suggested_unit_scale(units)))
    return "Bake: refined, at least %d vertices, %.1f MB" % (nv, memory_bytes(nv, nt, 4, max(1, len(src.uvs)))
                                                             / 2 ** 20)


_estimates = {}


def cached_estimate(obj, depsgraph, options, scale=1.0):
    """:func:`estimate_line`, computed again only when the object's geometry, placement, the options or the unit
    scale change (the panel draws it on every redraw)."""
    from .bake_cache import geometry_hash
    key = (obj.session_uid, geometry_hash(obj, "SCENE"), options, scale)
    hit = _estimates.get(obj.session_uid)
    if hit is not None and hit[0] == key:
        return hit[1]
    line = estimate_line(obj, depsgraph, options, scale=scale)
    _estimates[obj.session_uid] = (key, line)
    return line


def draw_settings(layout, scene):
    """The Refine Large Faces settings in the Visibility Bake panel."""
    refine = scene.shl_refine
    col = layout.column(heading="Refine")
    col.prop(refine, "enabled", text="Large Faces")
    sub = col.column(align=True)
    sub.active = refine.enabled
    for name in ("tolerance", "min_edge", "max_edge", "max_vertices", "all_meshes", "contacts"):
        sub.prop(refine, name)
    frac = sub.row()
    frac.active = refine.enabled and (refine.all_meshes or refine.contacts)
    frac.prop(refine, "min_edge_fraction")


def draw_status(layout, context, obj):
    """Panel lines of ``obj``: its bake's kind (:func:`describe`: object, refined copy or per vertex; the instances
    it holds the bakes of, ``instance_storage.describe_instances``) and, with refinement on, the cost before baking."""
    from .instance_storage import describe_instances
    for kind in (describe(obj), describe_instances(obj)):
        if kind:
            layout.label(text=kind)
    options = scene_options(context.scene)
    if options is not None:
        layout.label(text=cached_estimate(obj, context.evaluated_depsgraph_get(), options, unit_scale(context.scene)))


classes = (SHLIGHT_PG_refine,)


def register_extra():
    bpy.types.Mesh.shl_refined = PointerProperty(
        type=bpy.types.Mesh, name="Refined Copy",
        description="SH Light: the refined copy that holds this mesh's visibility bake")
    bpy.types.Scene.shl_refine = PointerProperty(type=SHLIGHT_PG_refine)


def unregister_extra():
    for owner, name in ((bpy.types.Mesh, PROP), (bpy.types.Scene, "shl_refine")):
        if hasattr(owner, name):
            delattr(owner, name)
