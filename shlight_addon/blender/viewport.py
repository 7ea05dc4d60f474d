"""Live viewport: a ``SpaceView3D`` POST_VIEW draw handler, redraw handlers, the "Viewport" sub-panel.

Per frame (``prepare_frame``, CPU, timed separately from the GPU): read the sphere blockers, the
receivers' evaluated (skinned) world vertices and normals, the lighting; cluster each receiver once
per topology (cache keyed by ``session_uid`` and vertex/triangle counts, never by Python reference),
update the cluster bounds and cull the spheres per cluster (``shading.culling``). ``draw_frame`` then
hands the plan to ``draw.draw_scene`` (the one draw module, shared with the offscreen renderer) with
``sphere_lists=`` so each cluster is drawn with its own spheres.

Depth: in POST_VIEW Blender's viewport depth buffer is bound, so the draw module's depth pre-pass
runs with LESS_EQUAL against it (receivers re-draw their own depth, equal to what Blender wrote,
and anything in front of them keeps its depth) and the shading pass uses EQUAL: only visible
receiver pixels are shaded. The handler draws only in Solid and Material Preview shading.

Handlers: ``frame_change_post`` and ``depsgraph_update_post`` tag VIEW_3D areas for redraw (playback,
scrubbing, edits); a persistent ``load_post`` drops GPU and cluster caches. All are added in
``register_extra`` and removed in ``unregister_extra`` (idempotent: never two of each).
"""
import time

import bpy
import numpy as np

from ..errors import InvalidGeometryError, ShlightError
from ..shading import culling
from ..small_linalg import det_cofactors3
from . import draw, gpu_frame
from .bake_cache import bake_status
from .scene_arrays import MeshArrays, matrix_to_numpy, read_corner_vertices, read_positions
from . import gpu_skinning
from .volume_storage import grid_status, volume_objects
from .receiver_mesh import DrawMesh, read_draw_mesh
from .receiver_mesh import times as _times
from .roles import resolved_role

RECEIVER_ROLES = ("STATIC", "STATIC_MOVING", "DYNAMIC")
CLUSTER_CELL = culling.DEFAULT_CELL   # m: size-based cluster count (a 15 m floor 225)
#: m: the same for receivers that deform (re-bounded, culled and drawn cluster by cluster every frame): a walker
#: is one cell split into its normal classes, 7 clusters instead of 14. bench_viewport crowd, four alternated
#: pairs (after the unit-V_s variant): frame 307-377 -> 294-316 ms, plan -12 ms, submission -11 ms, GPU the same
DEFORMING_CLUSTER_CELL = 3.0
#: Normal classes each cell is split into (``culling.normal_class_directions``). 26 classes were tried for
#: bodies: on low-poly CesiumMan the corner-normal cones stay wide (typically 59 deg), walker pixels kept 221
#: instead of 236 spheres, and the extra clusters cost more CPU than the GPU saved (bench_viewport, quiet
#: machine: crowd 447 ms with 26 classes vs 413 ms with 6).
NORMAL_CLASSES = 6
#: Widest corner-normal cone (radians) on which far spheres entirely above every tangent plane are
#: folded (with exact corner cones)
FOLD_MAX_HALF = np.radians(20.0)
#: Fold only where the cone's smallest unoccluded value is at least this fraction of the largest
#: (measured: folding on dim body pixels, unoccluded ~2% of the floor's, reached 54% error there; the underside
#: of a floor above the 3 x 3 crowd, under the SH model ~5-10% of the top's, reached 2.1% at 0.05, 0.12% at 0.1)
FOLD_MIN_E0 = 0.1
#: Triangles whose own corner normals spread wider than this (radians) get a class of their own
WIDE_TRIANGLE = np.radians(30.0)
SHADING_TYPES = ("SOLID", "MATERIAL")
#: Far spheres a cluster keeps are replaced by merged proxies of their walker whose extent subtends at most
#: this (``culling.cull_frame(proxy_angle=)``; None: no proxies)
PROXY_ANGLE = culling.DEFAULT_PROXY_ANGLE
#: under the cap model, curved clusters (a body) start each pixel's log sum with their far spheres' log-SH seen
#: from the cluster centre instead of looping over them (``culling.cull_frame(log_fold=)``; tests turn it off
#: to compare). Not under the SH model, whose distant SH holds the suns: there the folded spheres' sun
#: shadows moved with the parallax across the cluster (29.8% of the unoccluded value on the bench crowd)
LOG_FOLD = True

_state = {"handle": None, "clusters": {}, "static": {}, "last": None, "error": ""}


# ---------------------------------------------------------------- data

class SphereArrays:
    """World-space sphere blockers: ``centers (S, 3)``, ``radii (S,)``, ``opacity (S,)``,
    ``source (S,)`` object names ('' = none), ``names (S,)`` the empties' names."""

    def __init__(self, centers, radii, opacity, source, names):
        self.centers = np.asarray(centers, float).reshape(-1, 3)
        self.radii = np.asarray(radii, float).reshape(-1)
        self.opacity = np.asarray(opacity, float).reshape(-1)
        self.source = np.asarray(source, dtype=object).reshape(-1)
        self.names = list(names)

    def __len__(self):
        return len(self.radii)


def read_spheres(scene, depsgraph=None):
    """Sphere blockers of ``scene`` (``ops_spheres.read_blockers``; ``depsgraph``: a render's own depsgraph)."""
    from .ops_spheres import read_blockers
    b = read_blockers(scene, depsgraph=depsgraph)
    return SphereArrays(b.centers, b.radii, b.opacity, b.source, list(b.names))


def receiver_objects(scene, view_layer=None):
    """Visible mesh objects whose role makes them shlight receivers."""
    view_layer = view_layer or bpy.context.view_layer
    return [o for o in scene.objects if o.type == "MESH" and o.shlight.kind == "NONE"
            and resolved_role(o) in RECEIVER_ROLES and o.visible_get(view_layer=view_layer)]


#: a normal matrix counts as a similarity (rotation / mirror times a uniform scale) within this relative error
#: of its Gram matrix (matrix_world is float32: ~1e-7); the cones rotated from object space get this margin
SIMILARITY_TOLERANCE = 1e-5


def similarity_rotation(normal_matrix):
    """``R`` (3, 3) orthogonal with ``n_world ~ R n_object`` (column vectors) up to a positive scale, when the
    normal matrix (``DrawMesh.normal_matrix``: world rows are ``n @ normal_matrix``) is a similarity (rotation
    or mirror times a uniform scale, within ``SIMILARITY_TOLERANCE``), else None: then the normal cones of a
    cluster can be made in object space and turned by ``R`` (the angles are kept)."""
    m = np.asarray(normal_matrix, float).reshape(3, 3)
    g = np.einsum("ki,kj->ij", m, m)
    s2 = float(np.trace(g)) / 3.0
    if not (s2 > 0.0 and np.isfinite(s2)) or np.abs(g - s2 * np.eye(3)).max() > SIMILARITY_TOLERANCE * s2:
        return None
    return m.T / np.sqrt(s2)


#: receivers whose evaluated bounds lie outside the view frustum are left out of the frame (``prepare_frame``)
FRUSTUM_CULLING = True
#: ``draw_frame`` defers the frame-wide cull until draw.py has queued the G-buffer pass (``prepare_frame(defer=)``)
DEFER_CULLING = True


def off_screen_bounds(ob_eval, view_projection):
    """Whether the evaluated object's bounding box (``bound_box``: 8 corners, object space, of the evaluated
    geometry, so deformations are in it) lies entirely outside one clip plane of ``view_projection`` (world
    -> clip, OpenGL: ``-w <= x, y, z <= w``): then no pixel of it can be seen (conservative: a box crossing
    the frustum's corner regions counts as visible)."""
    corners = np.asarray([tuple(c) for c in ob_eval.bound_box], float).reshape(-1, 3)
    if corners.shape[0] != 8 or not np.all(np.isfinite(corners)):
        return False
    m = matrix_to_numpy(ob_eval.matrix_world)
    clip = (np.c_[corners, np.ones(8)] @ m.T) @ np.asarray(view_projection, float).T        # (8, 4)
    w = clip[:, 3:4]
    outside = np.concatenate([clip[:, :3] < -w, clip[:, :3] > w], axis=1)               # (8, 6) planes
    return bool(np.any(np.all(outside, axis=0)))


def read_receiver(obj, depsgraph, vertex_normals=True):
    """One read of ``obj``'s evaluated mesh: ``(MeshArrays in world space, DrawMesh)``.

    The world arrays follow ``scene_arrays.mesh_arrays_from_mesh`` (vertices ``(V, 3)`` float64,
    unit vertex normals, triangles ``(T, 3)`` int64, winding reversed under a mirroring matrix); the
    ``DrawMesh`` keeps the object-space float32 data the draw module turns into its vertex buffer, so
    a deforming receiver is read (``to_mesh`` + ``foreach_get``) once per frame, not once by the plan
    and again by the draw. ``vertex_normals=False`` leaves ``MeshArrays.normals`` None (the frame plan
    bounds its cones with the corner normals; ~0.6 ms per skinned walker). Raises
    ``InvalidGeometryError`` for non-mesh objects.
    """
    if obj.type != "MESH":
        raise InvalidGeometryError("%s is not a mesh (it is a %s)" % (obj.name, obj.type.lower()))
    ob_eval = obj.evaluated_get(depsgraph)
    from .prt_refined import drawn_copy
    copy = drawn_copy(obj)               # a refined PRT copy is drawn in place of the mesh (issue 19)
    mesh = ob_eval.to_mesh() if copy is None else copy
    try:
        matrix = matrix_to_numpy(ob_eval.matrix_world)
        dm = read_draw_mesh(mesh)
        nv = len(dm.co)
        vn = np.empty(nv * 3 if vertex_normals else 0, np.float32)
        if nv and vertex_normals:
            mesh.vertex_normals.foreach_get("vector", vn)
    finally:
        if copy is None:
            ob_eval.to_mesh_clear()
    nt = dm.corner_vert.size // 3
    m3 = matrix[:3, :3]
    verts = _times(dm.co, m3.T) + matrix[:3, 3]
    det, cof = det_cofactors3(m3)
    if not (abs(det) > 1e-300 and np.isfinite(det)):
        raise InvalidGeometryError("%s has a singular (zero-scale) matrix" % obj.name)
    dm.normal_matrix = cof / det             # world corner normals on demand (DrawMesh.world_normals)
    nrm = None
    if vertex_normals:
        nrm = _times(vn.reshape(nv, 3), cof / det)   # n @ inv(M): the inverse transpose for normals
        length = np.sqrt(np.einsum("ij,ij->i", nrm, nrm))[:, None]
        nrm = np.divide(nrm, length, out=np.zeros_like(nrm), where=length > 0)
    tris = dm.corner_vert.reshape(nt, 3).astype(np.int64)
    if det < 0.0:
        tris = tris[:, ::-1].copy()            # mirrored: keep triangles front-facing outwards
    return MeshArrays(obj.name, verts, tris, nrm, matrix, "WORLD"), dm


class _StaticRead:
    """A receiver that does not deform, read once: ``key`` (object / mesh uid, world matrix, counts),
    ``co`` (V, 3) float32 object-space positions it was read with, ``arrays``, ``draw_mesh`` and
    ``geometry`` (clusters, their bounds, cones and slabs) and ``planes`` (``(arrays, culling.FacePlanes)``)
    filled by ``prepare_frame``."""

    __slots__ = ("key", "co", "arrays", "draw_mesh", "geometry", "planes")


def _static_key(obj, ob_eval):
    """Cache key of a receiver whose evaluated mesh is its own mesh (not Dynamic, no modifiers or shape
    keys, not in edit mode), else None: its world arrays and cluster geometry only change with the key,
    the positions (checked every frame, one ``foreach_get``) or an edit (``depsgraph_update_post``)."""
    me = obj.data
    if (resolved_role(obj) == "DYNAMIC" or len(obj.modifiers) or obj.mode == "EDIT" or me is None
            or me.shape_keys is not None or getattr(me, "is_editmode", False)):
        return None
    m = matrix_to_numpy(ob_eval.matrix_world)
    return (obj.session_uid, me.session_uid, m.tobytes(), len(me.vertices), len(me.loops), len(me.polygons))


def read_receiver_cached(obj, depsgraph):
    """``read_receiver(vertex_normals=False)`` with a cache for receivers that do not deform
    (``_static_key``): returns ``(MeshArrays, DrawMesh, _StaticRead or None)``; a hit costs one position
    read and compare."""
    ob_eval = obj.evaluated_get(depsgraph)
    key = _static_key(obj, ob_eval)
    from .prt_refined import drawn_copy
    copy = drawn_copy(obj) if key is not None else None
    if key is not None:
        key = key + ((copy.session_uid, len(copy.vertices)) if copy is not None else None,)
    cache = _state["static"]
    if key is None:
        cache.pop(obj.session_uid, None)
        arrays, dm = read_receiver(obj, depsgraph, vertex_normals=False)
        return arrays, dm, None
    entry = cache.get(obj.session_uid)
    co = read_positions(obj.data if copy is None else copy)
    if entry is not None and entry.key == key and np.array_equal(entry.co, co):
        return entry.arrays, entry.draw_mesh, entry
    arrays, dm = read_receiver(obj, depsgraph, vertex_normals=False)
    entry = _StaticRead()
    entry.key, entry.co, entry.arrays, entry.draw_mesh, entry.geometry = key, co, arrays, dm, None
    entry.planes = None
    if dm.co.shape == co.shape and np.array_equal(dm.co, co):    # the evaluated mesh is the original
        cache[obj.session_uid] = entry
        return arrays, dm, entry
    cache.pop(obj.session_uid, None)
    return arrays, dm, None


def forget_static(ids):
    """Drop cached static reads of the objects / meshes with these ``session_uid``s."""
    ids = set(ids)
    cache = _state["static"]
    for uid in [u for u, e in cache.items() if u in ids or e.key[1] in ids]:
        del cache[uid]


#: receivers with at most this many clusters group them with a dictionary (``draw_group_members``)
SMALL_GROUPING = 24


class ReceiverPlan:
    """One receiver this frame: ``name``, ``session_uid``, world ``vertices (V, 3)``, ``normals`` (None:
    the plan reads no vertex normals, its cones use the corner normals), ``triangles (T, 3)``,
    ``clusters`` (culling.ReceiverClusters), ``lists`` (culling.SphereLists, indexing
    ``FramePlan.draw_spheres``) and ``draw_mesh`` (``DrawMesh``, the same read, for draw.py's vbo)."""

    def __init__(self, obj, arrays, clusters, lists, draw_mesh=None, cones=None, planes=None, sides=None):
        self.name = obj.name
        self.session_uid = obj.session_uid
        self.vertices = arrays.vertices
        self.normals = arrays.normals
        self.triangles = arrays.triangles
        self.clusters = clusters
        self._lists = lists
        self._finish = None             # the plan's deferred cull (``FramePlan.defer``), run on first use
        self.draw_mesh = draw_mesh
        #: ``(axes (C, 3), half-angles (C,), centres (C, 3), radii (C,), exact)`` of the clusters this frame
        #: (normal cones and bounding balls; exact: the cones hold every corner normal), or None (unculled)
        self.cones = cones
        #: ``culling.FacePlanes`` of its triangles when the plan made them (draw.py's facing test), or None
        self.planes = planes
        #: ``(camera, front, back)``: ``culling.cluster_sides`` for the camera (``culling.camera_side``) the plan
        #: was made for, or None (draw.py reuses them when it draws from the same camera)
        self.sides = sides
        #: whether its mesh was a cached static read (it does not deform: draw.py culls and shades it first)
        self.static = False

    @property
    def lists(self):
        """``culling.SphereLists`` of its clusters (made now if the plan deferred the cull)."""
        if self._lists is None and self._finish is not None:
            self._finish()
        return self._lists

    @lists.setter
    def lists(self, value):
        self._lists, self._finish = value, None

    def draw_groups(self, max_spheres=None):
        """``[(triangles (T_g,) int, keep (N_g,) sphere indices, distant (K, 3) or None)]``: the
        clusters merged into one draw each where they share the same sphere list and lighting
        (``distant`` None = the scene's own, no far sphere folded in). Curved receivers whose clusters
        all keep the same spheres become one draw."""
        return [(tris, keep, distant) for _m, tris, keep, distant, _s in self.draw_group_members(max_spheres)]

    def draw_group_members(self, max_spheres=None):
        """``draw_groups`` with the member clusters first and the cap suns' sphere count last: ``[(members
        (M_g,) int64 ascending, triangles, keep, distant, sun_count)]`` (``keep[:sun_count]`` are the spheres
        that may overlap a cap sun, ``culling.SphereLists.sun_counts``), groups in order of their first
        cluster. Vectorised (one ``np.unique`` over packed per-cluster keys); draw.py caches index buffers
        by ``members``."""
        lists, cl = self.lists, self.clusters
        C = len(cl)
        tri_counts = np.diff(cl.triangle_offsets)
        live = np.flatnonzero(tri_counts > 0)
        if live.size == 0:
            return []
        folded = lists.lighting
        if folded is not None and lists.far_log is not None:
            lit = np.any(lists.far_log != 0.0, axis=1)
        else:
            lit = np.zeros(C, bool)
        parts = [np.packbits(np.asarray(lists.kept, bool), axis=1).reshape(C, -1), lit[:, None].view(np.uint8)]
        if lists.sun is not None:
            parts.append(np.packbits(np.asarray(lists.sun, bool) & lists.kept, axis=1).reshape(C, -1))
        if lists.pixel_log is not None:        # clusters with their own far log draw apart
            parts.append(np.ascontiguousarray(np.asarray(lists.pixel_log, np.float32)).view(np.uint8))
        sun_counts = lists.sun_counts
        if folded is not None and lit.any():
            light = np.where(lit[:, None, None], folded, 0.0).astype(np.float64)
            parts.append(np.ascontiguousarray(light.reshape(C, -1)).view(np.uint8))
        key = np.ascontiguousarray(np.concatenate(parts, axis=1)[live])
        if len(live) <= SMALL_GROUPING:       # a few clusters (a body): a dictionary beats a dozen array calls
            by_key = {}
            for c, row in zip(live.tolist(), key):
                by_key.setdefault(row.tobytes(), []).append(c)
            off, order_t = cl.triangle_offsets, cl.triangle_order
            out = []
            for members in by_key.values():  # insertion order: groups by first cluster
                c0 = members[0]
                tris = (order_t[off[c0]:off[c0 + 1]] if len(members) == 1
                        else np.concatenate([order_t[off[c]:off[c + 1]] for c in members]))
                keep = lists.of(c0) if max_spheres is None else lists.of(c0)[:max_spheres]
                out.append((np.array(members, np.int64), tris, keep,
                            folded[c0] if (folded is not None and lit[c0]) else None,
                            min(int(sun_counts[c0]), len(keep))))
            return out
        _, first, inverse = np.unique(key.view(np.dtype((np.void, key.shape[1]))).reshape(-1),
                                      return_index=True, return_inverse=True)
        rank = np.empty(len(first), np.int64)
        rank[np.argsort(first, kind="stable")] = np.arange(len(first))   # groups by first cluster
        group = np.full(C, -1, np.int64)
        group[live] = rank[inverse.reshape(-1)]
        slot_group = np.repeat(group, tri_counts)
        order = np.argsort(slot_group, kind="stable")
        tris_all = cl.triangle_order[order]
        g_counts = np.bincount(slot_group[slot_group >= 0], minlength=len(first))
        g_offsets = np.concatenate([[0], np.cumsum(g_counts)]) + int(np.sum(slot_group < 0))
        members_order = np.argsort(group, kind="stable")
        m_counts = np.bincount(group[group >= 0], minlength=len(first))
        m_offsets = np.concatenate([[0], np.cumsum(m_counts)]) + int(np.sum(group < 0))
        out = []
        for g in range(len(first)):
            members = members_order[m_offsets[g]:m_offsets[g + 1]]
            c0 = int(members[0])
            keep = lists.of(c0) if max_spheres is None else lists.of(c0)[:max_spheres]
            out.append((members, tris_all[g_offsets[g]:g_offsets[g + 1]], keep,
                        folded[c0] if (folded is not None and lit[c0]) else None,
                        min(int(sun_counts[c0]), len(keep))))
        return out


class _PlanPart:
    """One part of a frame plan (``prepare_frame``): ``receivers`` (``ReceiverPlan``), ``skipped``,
    ``off_screen`` names, ``starts`` (cluster offsets per receiver), ``make_lists(rows=None, proxies=None)``
    (the cull of those cluster rows of the part) or None with ``lists`` ready (unculled), CPU ``timings``."""

    __slots__ = ("receivers", "skipped", "off_screen", "starts", "make_lists", "lists", "timings", "waiting")


class FramePlan:
    """Everything the draw module needs for one frame, plus CPU timings in ms (``timings``).

    Made in parts (``prepare_frame``): the receivers that do not deform, then the others, whose reads may wait
    (``read_rest``; ``receivers`` reads them first); each part's cull waits for ``finish``."""

    def __init__(self, spheres, receivers, order, culled, timings, skipped):
        self.spheres = spheres
        self._receivers = list(receivers)
        self.order = order
        self.culled = culled
        self.timings = timings
        self.skipped = list(skipped)
        #: ``lighting_arrays.scene_lighting`` report of this frame (draw.py reuses it), or None
        self.lighting_report = None
        #: the rows the sphere lists index (``spheres``, then the culling's proxy nodes when it made any)
        self.draw_spheres = spheres
        #: draw calls of the shading pass (set by ``draw_frame``)
        self.draws = 0
        self._parts = []
        self._rest = None             # () -> _PlanPart of the receivers still to read, or None
        self._proxies = None
        #: names of the receivers left out because their evaluated bounds lie outside the view frustum
        #: (``off_screen``), and the ``(4, 4)`` view-projection that decided it (None without a camera):
        #: draw.py leaves them out only when it draws with that same matrix
        self.off_screen = frozenset()
        self.view_projection = None
        self._by_name = None

    @property
    def receivers(self):
        """Every receiver of the frame (reads the ones still waiting, ``read_rest``)."""
        self.read_rest()
        return self._receivers

    def by_name(self, read=True):
        """``{name: ReceiverPlan}``; ``read=False``: of the receivers read so far only."""
        if read:
            self.read_rest()
        if self._by_name is None:
            self._by_name = {r.name: r for r in self._receivers}
        return self._by_name

    @property
    def reads_pending(self):
        """Whether some receivers (the deforming ones) are still to be read (``read_rest``)."""
        return self._rest is not None

    def read_rest(self):
        """Read, cluster and prepare the cull of the receivers that wait (``prepare_frame(defer=True)``: the
        deforming ones); their time goes to ``receivers_ms`` / ``clusters_ms`` / ``culling_ms`` / ``cpu_ms``
        and ``staged_ms``."""
        if self._rest is None:
            return
        make, self._rest = self._rest, None
        t = time.perf_counter()
        part = make()
        self._receivers.extend(part.receivers)
        self.skipped.extend(part.skipped)
        self.off_screen = self.off_screen | frozenset(part.off_screen)
        self._by_name = None
        self._add_part(part)
        dt = 1e3 * (time.perf_counter() - t)
        for key in ("receivers_ms", "clusters_ms", "culling_ms"):
            self.timings[key] += part.timings[key]
        self.timings["cpu_ms"] += dt
        self.timings["staged_ms"] = self.timings.get("staged_ms", 0.0) + dt

    def _add_part(self, part):
        part.waiting = set(range(len(part.receivers)))
        self._parts.append(part)
        if part.make_lists is None:           # unculled: lists made with the part
            if part.lists is not None:
                self._attach_part(part, part.lists, range(len(part.receivers)))
            part.waiting = set()
        for k in part.waiting:
            part.receivers[k]._finish = self.finish

    def _attach_part(self, part, lists, ks, block=False):
        """Give receivers ``ks`` of ``part`` their rows of ``lists`` (of the whole part, or with ``block``
        of just those receivers' rows, in order)."""
        off = 0
        for k in ks:
            n = int(part.starts[k + 1] - part.starts[k])
            lo = off if block else int(part.starts[k])
            rp = part.receivers[k]
            rp._lists, rp._finish = lists.rows(lo, lo + n), None
            off += n
        if lists.proxies is not None and lists.proxies is not self._proxies:   # (later parts reuse the nodes)
            self._proxies = lists.proxies
            self._set_draw_spheres(lists.proxies)

    def _set_draw_spheres(self, px):
        if px is not None and len(px):      # the lists index spheres, then proxy nodes (draw.py's UBO rows)
            sp = self.spheres
            self.draw_spheres = SphereArrays(np.concatenate([sp.centers, px.centres]),
                                             np.concatenate([sp.radii, px.radii]),
                                             np.concatenate([sp.opacity, px.opacity]),
                                             np.concatenate([sp.source, px.source]),
                                             list(sp.names) + [""] * len(px))

    def finish(self, names=None):
        """Run the deferred cull now: of every receiver still waiting (reading the ones not read yet,
        ``read_rest``), or (``names``) of those among the receivers read so far only (their clusters' rows;
        the others wait for the next call). The receivers' ``lists`` and ``draw_spheres`` then exist; the time
        goes to ``culling_ms`` / ``cpu_ms`` and ``deferred_ms``."""
        if names is None:
            self.read_rest()
        want = None if names is None else set(names)
        t = time.perf_counter()
        ran = False
        for part in self._parts:
            ks = sorted(k for k in part.waiting if want is None or part.receivers[k].name in want)
            if not ks:
                continue
            ran = True
            if len(ks) == len(part.receivers):
                self._attach_part(part, part.make_lists(None, self._proxies), ks)
            else:
                rows = np.concatenate([np.arange(part.starts[k], part.starts[k + 1]) for k in ks]).astype(np.int64)
                self._attach_part(part, part.make_lists(rows, self._proxies), ks, block=True)
            part.waiting -= set(ks)
        if not ran:
            return
        dt = 1e3 * (time.perf_counter() - t)
        self.timings["culling_ms"] += dt
        self.timings["cpu_ms"] += dt
        self.timings["deferred_ms"] = self.timings.get("deferred_ms", 0.0) + dt

    @property
    def pending(self):
        """Whether some of the frame's cull is still to run (``defer``), or some receivers to read."""
        return self._rest is not None or any(part.waiting for part in self._parts)

    def mean_spheres_per_triangle(self):
        """Triangle-weighted mean length of the cluster sphere lists (what a pixel loops over)."""
        tot = cnt = 0.0
        for r in self.receivers:
            tri = np.diff(r.clusters.triangle_offsets)
            tot += float((r.lists.counts * tri).sum())
            cnt += float(tri.sum())
        return tot / cnt if cnt else 0.0


#: a deforming receiver whose clusters' normal cones are all wider than this (a body: ~70-80 degrees with six
#: normal classes) gets cones of pi on the next frames: measured on the bench crowd, its cones dropped no
#: listed sphere and their world-cell subsets save little once each pixel is shaded once, while making them
#: costs ~0.6 ms per walker per frame; narrower cones (a waving flag) are made every frame. With the log fold
#: (``LOG_FOLD``) pi cones also fold the far spheres below every tangent plane of a cluster, which real cones
#: drop: ~7e-5 of the brightest pixel on the 3 x 3 crowd, within the culling's budget
WIDE_CONES = np.radians(60.0)
WIDE_CONES_RECHECK = 32          # frames between two real cone passes of such a receiver


def _skip_cones(cl):
    """Whether the deforming receiver's clusters ``cl`` take cones of pi this frame (``_note_cones``)."""
    left = getattr(cl, "wide_frames_left", 0)
    if left > 0:
        cl.wide_frames_left = left - 1
        return True
    return False


def _note_cones(cl, half):
    """After a real cone pass of a deforming receiver: skip the next ``WIDE_CONES_RECHECK`` passes when every
    cone is wider than ``WIDE_CONES``."""
    half = np.asarray(half, float)
    cl.wide_frames_left = WIDE_CONES_RECHECK if (half.size and half.min() > WIDE_CONES) else 0


def _clusters_for(obj, arrays, corner_normals=None, cell=None):
    """Cached clusters of ``obj`` (``cell`` m cells, default ``CLUSTER_CELL``, split into ``NORMAL_CLASSES``
    classes of the triangles' mean corner normal ``corner_normals (3T, 3)`` world, or a callable returning
    them (called only when the clusters are made), or the face normals without them)."""
    cell = CLUSTER_CELL if cell is None else float(cell)
    key = (obj.session_uid, len(arrays.vertices), len(arrays.triangles), cell)
    cache = _state["clusters"]
    cl = cache.get(key)
    if cl is None:
        if callable(corner_normals):
            corner_normals = corner_normals()
        for k in [k for k in cache if k[0] == obj.session_uid]:
            del cache[k]
        tri_n = wide = None
        if corner_normals is not None and len(corner_normals) == 3 * len(arrays.triangles):
            cn = np.asarray(corner_normals, float)
            cn = cn / np.maximum(np.sqrt(np.einsum("ij,ij->i", cn, cn)), 1e-300)[:, None]
            per = cn.reshape(-1, 3, 3)
            tri_n = per.sum(axis=1)
            if WIDE_TRIANGLE is not None:
                m = tri_n / np.maximum(np.linalg.norm(tri_n, axis=1, keepdims=True), 1e-300)
                wide = np.einsum("tkj,tj->tk", per, m).min(axis=1) < np.cos(WIDE_TRIANGLE)
        cl = culling.cluster_receivers(arrays.vertices, arrays.triangles, cell_size=cell,
                                       split_normals=NORMAL_CLASSES, normals=tri_n, separate=wide)
        cache[key] = cl
    return cl


def _frame_lighting(scene, depsgraph, order):
    """The frame's ``shading.lighting.Lighting`` (a uniform grey sky without ``lighting_arrays``)."""
    report = _frame_lighting_report(scene, depsgraph, order)
    if report is not None:
        return report.lighting
    from ..shading.lighting import Lighting
    k = order * order
    dist = np.zeros((k, 3))
    dist[0] = np.sqrt(4 * np.pi) * 0.5
    return Lighting(order, dist)


def _frame_lighting_report(scene, depsgraph, order, model=None):
    """``lighting_arrays.scene_lighting`` (lighting + warnings; ``model`` default the scene's)."""
    from .lighting_arrays import scene_lighting
    return scene_lighting(scene, depsgraph, order, model)


def _fold_sh(lighting):
    """The distant light the culling folds far spheres into (SH ``(K, 3)``): all of it under the SH model;
    under the cap model (``lighting.full_sh`` set) the world (+ any suns beyond the shader's caps) only,
    since the cap suns are guarded (``_sun_cones``) and lit per pixel; ``prepare_frame`` then gives the
    shader's SH part only the fold's change (``lighting.distant`` + folded - this)."""
    full = np.asarray(getattr(lighting, "distant_full", lighting.distant), float)
    if getattr(lighting, "full_sh", None) is not None and getattr(lighting, "suns", None):
        from ..shading.lighting import distant_lighting
        full = full - distant_lighting(lighting.order, None, lighting.suns)[:len(full)]
    return full


def _sun_cones(lighting):
    """``(dirs (L, 3) towards the suns, half-angles (L,))`` of the cap model's suns (guarded by the culling
    like local lights: far spheres that may cover one stay in the lists), or None."""
    if getattr(lighting, "full_sh", None) is None or not getattr(lighting, "suns", None):
        return None
    from ..shading.lighting import sun_caps
    caps = sun_caps(lighting.suns)
    return np.array([c[0] for c in caps]).reshape(-1, 3), np.array([c[1] for c in caps])


def _light_spheres(lighting):
    """``(centres (P, 3), radii (P,))`` of the frame's point lights and area lights (an area light as the
    disc of its area, which bounds the cap the shader lights it as), for ``culling.proxy_cut``; None
    without local lights."""
    pts = list(getattr(lighting, "points", None) or [])
    areas = list(getattr(lighting, "areas", None) or [])
    if not pts and not areas:
        return None
    c = [np.asarray(p.position, float) for p in pts] + [np.asarray(a.position, float) for a in areas]
    r = [float(p.radius) for p in pts] + [float(np.sqrt(max(a.area, 0.0) / np.pi)) for a in areas]
    return np.array(c).reshape(-1, 3), np.array(r)


def receiver_planes(arrays, static=None):
    """``culling.FacePlanes`` of a receiver's world triangles; a static receiver's (``_StaticRead``) are kept."""
    if static is not None and static.planes is not None and static.planes[0] is arrays:
        return static.planes[1]
    planes = culling.FacePlanes(arrays.vertices, arrays.triangles)
    if static is not None:
        static.planes = (arrays, planes)
    return planes


def _view_sides(arrays_list, geoms, statics, camera, planes_out):
    """Per receiver ``(front (C,) bool, back (C,) bool)`` this frame: the clusters whose pixels all face front,
    and those the camera sees only from behind (every pixel back facing: the shader flips its normal).
    A receiver that culls back faces is all front; a two-sided one is tested triangle by triangle
    (``culling.facing_clusters``; its face planes go into ``planes_out`` for draw.py); without a camera
    neither is known."""
    from .scene_arrays import culls_back_faces
    eye, towards = camera if camera is not None else (None, None)
    sides = []
    for k, (obj, arrays) in enumerate(arrays_list):
        C = len(geoms[k][0])
        if culls_back_faces(obj):
            sides.append((np.ones(C, bool), np.zeros(C, bool)))
            continue
        front = back = np.zeros(C, bool)
        if camera is not None:
            planes = receiver_planes(arrays, statics[k])
            planes_out[k] = planes
            front, back = culling.cluster_sides(planes, geoms[k][0], eye, towards)
        sides.append((front, back))
    return sides


def _culling_cones(geoms, sides):
    """``(axes, half-angles, slabs)`` of every cluster of the frame as the culling must see them
    (``_view_sides``): a cluster seen only from behind is culled with its cone and slab flipped, one seen
    from both sides (or when that is not known) with a cone that decides nothing (pi: no spheres dropped
    below it, nothing folded); front-facing clusters keep their own."""
    axes, halves, slabs = [], [], []
    for (_cl, _c, _r, a, h, sl, _ex), (front, back) in zip(geoms, sides):
        if not front.all():
            a, h, sl = a.copy(), h.copy(), sl.copy()
            a[back] = -a[back]
            sl[back] = -sl[back][:, ::-1]
            h[~front & ~back] = np.pi
        axes.append(a)
        halves.append(h)
        slabs.append(sl)
    return np.concatenate(axes), np.concatenate(halves), np.concatenate(slabs)


def _fold_share(scene, lighting, arrays_list, geoms, sides):
    """``(C_total,)`` ``culling.fold_shares`` of every cluster of the frame under the cap model (None under the
    SH model, where the suns are folded too, and when suns beyond ``MAX_SUNS`` are in the SH part): clusters
    of receivers without static visibility (no PRT bake, no volume sampling) whose pixels all face one way
    this frame (``_view_sides``) with a normal in their exact cone (flipped for those seen from behind) get
    the world's share of their unoccluded value, the others 1."""
    if getattr(lighting, "full_sh", None) is None or not getattr(lighting, "suns", None) or not geoms:
        return None
    if np.any(np.asarray(lighting.distant) != 0.0):
        return None         # suns beyond the shader's caps went into the SH part: folded, not guarded
    from ..shading.lighting import sun_caps
    from . import prt_storage
    from .draw import VOLUME_ROLES
    volumes = bool(volume_objects(scene))
    free, axes = [], []
    for k, (obj, _arrays) in enumerate(arrays_list):
        a, exact = geoms[k][3], geoms[k][6]
        front, back = sides[k]
        static_vis = (prt_storage.read_meta(obj.data) is not None or getattr(obj.data, "shl_refined", None)
                      is not None) or (volumes and resolved_role(obj) in VOLUME_ROLES)
        free.append((front | back) & bool(exact) & (not static_vis))
        axes.append(np.where(back[:, None], -a, a))
    halves = np.concatenate([g[4] for g in geoms])
    return culling.fold_shares(np.concatenate(axes), halves, sun_caps(lighting.suns), lighting.world_cells,
                               np.concatenate(free))


def prepare_frame(scene, depsgraph, cull=True, theta_min=culling.DEFAULT_THETA_MIN, view_layer=None, fold=True,
                  view_matrix=None, projection_matrix=None, exact=False, order=None, light_model=None, defer=False,
                  skin_on_gpu=None):
    """CPU side of one viewport frame (``FramePlan``): spheres, skinned receivers, clusters, culling.

    All clusters of all receivers are culled in one ``(C_total, S)`` pass (``culling.cull_frame``):
    each keeps the spheres whose influence region (angular radius >= ``theta_min``) reaches it, and the
    others are folded into its lighting (``fold``); in the VISIBILITY display mode (no lighting to fold
    into) nothing is culled. Receivers with no faces or invalid coordinates are
    skipped and listed in ``plan.skipped``. ``plan.timings`` (ms): spheres, lighting, receivers,
    clusters (bounds, cache), culling, cpu (total). Under the cap model each cluster's threshold follows the
    share of its value the world has (``_fold_share``, ``culling.fold_threshold``); ``view_matrix`` /
    ``projection_matrix`` (the frame's camera, optional) let clusters of two-sided receivers that face the
    camera use it too. ``exact`` (with ``cull=False``, the offscreen renderer): every sphere is kept, but the
    clusters still get their cones (draw.py's world-cell subsets) and the spheres that may cover a cap sun
    are listed first: the same image as one draw per receiver, with less per-pixel work. ``order`` /
    ``light_model``: override the scene's (a render with its own settings). ``defer``: the frame-wide cull
    runs on the first use of a receiver's ``lists`` (``FramePlan.finish``; draw.py calls it once the
    G-buffer pass is queued, so llvmpipe rasterises it meanwhile); its time is added to ``culling_ms`` and
    ``cpu_ms`` then, and kept as ``deferred_ms``. ``skin_on_gpu``: receivers that ``gpu_skinning`` skins
    are not read or planned (the draw skins them; ``DrawSettings.skin_on_gpu``; None: ``Scene.shlight.skin_on_gpu``).
    """
    t0 = time.perf_counter()
    order = int(scene.shlight.order) if order is None else int(order)
    skin_on_gpu = bool(scene.shlight.skin_on_gpu) if skin_on_gpu is None else bool(skin_on_gpu)
    if getattr(scene.shlight, "display_mode", "SHADED") == "VISIBILITY":
        cull = False     # folding compensates far spheres through the light, which VISIBILITY ignores
    spheres = read_spheres(scene, depsgraph)
    t1 = time.perf_counter()
    light_report = _frame_lighting_report(scene, depsgraph, order, light_model)
    lighting = light_report.lighting if light_report is not None else _frame_lighting(scene, depsgraph, order)
    t_light = time.perf_counter()
    def part(objs):
        """Reads, clusters and cull inputs of the receivers ``objs`` (``_PlanPart``); their cull is
        row by row, so the parts of a frame give the lists of one cull over all of them."""
        t_start = time.perf_counter()
        receivers, skipped, arrays_list, draw_meshes, statics = [], [], [], [], []
        off_screen = []
        for obj in objs:
            if skin_on_gpu and gpu_skinning.skinned(obj, upload=False, mode=depsgraph.mode)[0] is not None:
                continue                          # issue 20: skinned on the GPU, not read (draw.py draws it)
            if vp is not None and FRUSTUM_CULLING and off_screen_bounds(obj.evaluated_get(depsgraph), vp):
                off_screen.append(obj.name)       # none of its pixels can be seen: not read, culled or drawn
                continue
            try:
                # the frame's only read of this mesh (none for an unchanged static receiver)
                arrays, draw_mesh, static = read_receiver_cached(obj, depsgraph)
            except ShlightError as exc:
                skipped.append((obj.name, str(exc)))
                continue
            if len(arrays.triangles) == 0:
                skipped.append((obj.name, "no faces"))
                continue
            if not (np.all(np.isfinite(arrays.vertices)) and np.all(np.isfinite(draw_mesh.co))):
                skipped.append((obj.name, "NaN or infinite coordinates"))
                continue
            arrays_list.append((obj, arrays))
            draw_meshes.append(draw_mesh)
            statics.append(static)
        t2 = time.perf_counter()
        S = len(spheres)
        clusters, geoms, owner = [], [], []
        for k, (obj, arrays) in enumerate(arrays_list):
            dm = draw_meshes[k]
            cl = _clusters_for(obj, arrays, dm.world_normals, CLUSTER_CELL if statics[k] is not None
                               else DEFORMING_CLUSTER_CELL)
            clusters.append(cl)
            if (cull or exact) and S:
                geom = statics[k].geometry if statics[k] is not None else None
                if geom is None or geom[0] is not cl:
                    skip = statics[k] is None and _skip_cones(cl)
                    rot = (similarity_rotation(dm.normal_matrix)
                           if not skip and dm.normal_matrix is not None else None)
                    wcn = None if (skip or rot is not None) else dm.world_normals()
                    if skip:
                        # a deforming receiver whose cones were all wide when last made: cones of pi (they drop
                        # no listed sphere; see WIDE_CONES) save the corner-normal pass; re-made every
                        # WIDE_CONES_RECHECK
                        c, r = cl.bounds(arrays.vertices)
                        geom = (cl, c, r, np.tile([0.0, 0.0, 1.0], (len(c), 1)), np.full(len(c), np.pi),
                                np.stack([-r, r], axis=1), True)
                    elif rot is not None and len(dm.corner_normals) == 3 * len(arrays.triangles):
                        # the cones of the normals the shader interpolates, made in object space and turned to
                        # world (a similarity keeps their angles); vertices gathered once
                        geom = (cl,) + cl.frame_geometry(arrays.vertices, dm.corner_normals, rot,
                                                         SIMILARITY_TOLERANCE) + (True,)
                    elif wcn is not None and len(wcn) == 3 * len(arrays.triangles):
                        geom = (cl,) + cl.frame_geometry(arrays.vertices, wcn) + (True,)
                    else:                                 # (a DrawMesh without world corner normals)
                        c, r = cl.bounds(arrays.vertices)
                        nrm = arrays.normals if arrays.normals is not None else np.zeros_like(arrays.vertices)
                        a, h = cl.normal_cones_with_faces(arrays.vertices, arrays.triangles, nrm,
                                                          only_below=FOLD_MAX_HALF)
                        geom = (cl, c, r, a, h, cl.slabs(arrays.vertices, c, a), False)
                    if statics[k] is not None:
                        statics[k].geometry = geom        # static receiver: the same next frame
                    elif not skip:
                        _note_cones(cl, geom[4])
                geoms.append(geom)
            owner.append(np.full(len(cl), k))
        starts = np.concatenate([[0], np.cumsum([len(cl) for cl in clusters])]).astype(np.int64)
        planes = {}                        # receiver index -> culling.FacePlanes made this frame (for draw.py)
        sides, camera = None, None         # culling.cluster_sides per receiver for this frame's camera
        t3 = time.perf_counter()
        owner = np.concatenate(owner) if owner else np.zeros(0, np.int64)
        index = {obj.name: k for k, (obj, _) in enumerate(arrays_list)}
        src_id = np.array([index.get(n, -1) for n in spheres.source], np.int64)   # receiver of each sphere
        exclude = owner[:, None] == src_id[None, :]                        # (C_total, S) own spheres
        if geoms and len(owner) and not cull:         # exact: all spheres, those near a cap sun first
            sun_cones = _sun_cones(lighting)
            sun = None
            if sun_cones is not None:
                kept = ~exclude
                sun = culling.sun_reach(np.concatenate([g[1] for g in geoms]), np.concatenate([g[2] for g in geoms]),
                                        kept, spheres.centers, spheres.radii, sun_cones)
            lists = culling.keep_all(len(owner), S, exclude, sun)
        elif geoms and len(owner):
            _cl, centres_list, radii, axes, halves, slabs, exacts = zip(*geoms)
            centres = np.concatenate(centres_list)
            local = None
            if getattr(lighting, "points", None) or getattr(lighting, "areas", None):
                local = lighting.local_sh(centres)
            fold_sh = _fold_sh(lighting)
            camera = (culling.camera_side(view_matrix, projection_matrix)
                      if view_matrix is not None and projection_matrix is not None else None)
            sides = _view_sides(arrays_list, geoms, statics, camera, planes)
            share = _fold_share(scene, lighting, arrays_list, geoms, sides) if fold else None
            cull_axes, cull_halves, cull_slabs = _culling_cones(geoms, sides)

            radii = np.concatenate(radii)
            exact_rows = np.repeat(np.array(exacts, bool), [len(c) for c in centres_list])   # per cluster

            def frame_lists(rows=None, proxies=None):
                # ``rows``: the part's clusters to cull (None: all); the cull is row by row, so blocks of rows
                # give the rows of the whole (``FramePlan.finish``); ``proxies``: another block's nodes
                pick = (lambda a: a) if rows is None else (lambda a: None if a is None else np.asarray(a)[rows])
                out = culling.cull_frame(pick(centres), pick(radii), spheres.centers, spheres.radii,
                                         spheres.opacity, theta_min, pick(exclude), fold_sh, pick(local), order,
                                         fold=fold, cone_axes=pick(cull_axes),
                                         cone_half_angles=pick(cull_halves), slabs=pick(cull_slabs),
                                         fold_max_half=FOLD_MAX_HALF, fold_min_e0=FOLD_MIN_E0,
                                         exact_cones=pick(exact_rows),
                                         sphere_source=spheres.source, proxy_angle=PROXY_ANGLE,
                                         light_spheres=_light_spheres(lighting), sun_cones=_sun_cones(lighting),
                                         fold_share=pick(share),
                                         log_fold=LOG_FOLD and bool(getattr(lighting, "cap_model", False)),
                                         proxies=proxies)
                if out.lighting is not None and getattr(lighting, "full_sh", None) is not None:
                    # cap model: the shader's SH part is ``distant``; it gets only the change the fold made
                    out.lighting = out.lighting + (np.asarray(lighting.distant, float) - fold_sh)[None]
                return out
            lists = None                   # culled by the plan (FramePlan.finish)
        else:
            lists = culling.keep_all(len(owner), S, exclude)
        for k, (obj, arrays) in enumerate(arrays_list):
            # (axes, half-angles, centres, radii, exact) of this receiver's clusters: draw.py's cell subsets
            cones = (geoms[k][3], geoms[k][4], geoms[k][1], geoms[k][2], geoms[k][6]) if geoms else None
            receivers.append(ReceiverPlan(obj, arrays, clusters[k], None,      # lists: plan.attach / defer
                                          draw_meshes[k], cones, planes.get(k),
                                          (camera,) + sides[k] if sides is not None and camera is not None else None))
            receivers[-1].static = statics[k] is not None
        out = _PlanPart()
        out.receivers, out.skipped, out.off_screen, out.starts = receivers, skipped, off_screen, starts
        out.make_lists = frame_lists if (lists is None and geoms and len(owner)) else None
        out.lists = lists
        t_end = time.perf_counter()
        out.timings = {"receivers_ms": 1e3 * (t2 - t_start), "clusters_ms": 1e3 * (t3 - t2),
                       "culling_ms": 1e3 * (t_end - t3)}
        return out

    vp = (np.asarray(projection_matrix, float) @ np.asarray(view_matrix, float)
          if view_matrix is not None and projection_matrix is not None else None)
    objs = list(receiver_objects(scene, view_layer))
    # receivers that do not deform first (their reads are cached); with ``defer`` the others are read when the
    # plan needs them (``FramePlan.read_rest``: draw.py, once the first ones' shading is started)
    deforms = [_static_key(o, o.evaluated_get(depsgraph)) is None for o in objs]
    still = [o for o, d in zip(objs, deforms) if not d]
    moving = [o for o, d in zip(objs, deforms) if d]
    first = part(still)
    t4 = time.perf_counter()
    timings = {"spheres_ms": 1e3 * (t1 - t0), "lighting_ms": 1e3 * (t_light - t1),
               "receivers_ms": first.timings["receivers_ms"], "clusters_ms": first.timings["clusters_ms"],
               "culling_ms": first.timings["culling_ms"], "cpu_ms": 1e3 * (t4 - t0)}
    plan = FramePlan(spheres, first.receivers, order, cull, timings, first.skipped)
    plan.lighting_report = light_report
    plan.off_screen, plan.view_projection = frozenset(first.off_screen), vp
    plan._add_part(first)
    if defer and moving:   # the deforming receivers are read when draw.py needs them (FramePlan.read_rest)
        plan._rest = lambda: part(moving)
    elif moving:
        plan._rest = lambda: part(moving)
        plan.read_rest()
    if not defer:
        plan.finish()
        plan.timings.pop("deferred_ms", None)     # (the cull ran inside the plan: in culling_ms and cpu_ms)
    return plan


def draw_frame(scene, depsgraph, view_matrix, projection_matrix, cull=True, theta_min=culling.DEFAULT_THETA_MIN):
    """Prepare and draw one frame into the bound framebuffer; returns the ``FramePlan``.

    Uses ``draw.draw_scene(..., sphere_lists=plan)`` (issue 7's module with issue 8's per-cluster hook).
    """
    plan = prepare_frame(scene, depsgraph, cull, theta_min, view_matrix=view_matrix,
                         projection_matrix=projection_matrix, defer=DEFER_CULLING)
    t0 = time.perf_counter()
    settings = draw.DrawSettings.from_scene(scene)
    settings.culling = "NONE"                   # (the frame plan's lists)
    report = draw.draw_scene(depsgraph, view_matrix, projection_matrix, settings, sphere_lists=plan)
    plan.finish()                     # (a no-op once draw_scene ran it)
    # the draw's own time: the deferred cull and reads (counted in the plan's times) ran inside it
    plan.timings["draw_submit_ms"] = (1e3 * (time.perf_counter() - t0) - plan.timings.get("deferred_ms", 0.0)
                                      - plan.timings.get("staged_ms", 0.0))
    plan.draws = int(getattr(report, "draws", 0))
    return plan


# ---------------------------------------------------------------- handler

def _draw_callback():
    context = bpy.context
    scene = context.scene
    if scene is None or not scene.shlight.viewport_enabled:
        return
    space = context.space_data
    if space is None or space.shading.type not in SHADING_TYPES:
        return
    rv3d = context.region_data
    if rv3d is None:
        return
    try:
        plan = gpu_frame.draw_frame(scene, context.evaluated_depsgraph_get(), rv3d.view_matrix, rv3d.window_matrix)
        _state["last"] = plan
        _state["error"] = ""
    except Exception as exc:  # a draw callback must never raise into Blender's redraw loop
        _state["error"] = "%s: %s" % (type(exc).__name__, exc)


def _tag_view3d_redraw():
    wm = bpy.context.window_manager
    for window in (wm.windows if wm else ()):
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


@bpy.app.handlers.persistent
def shl_viewport_frame_change(scene, depsgraph=None):
    if scene.shlight.viewport_enabled:
        _tag_view3d_redraw()


@bpy.app.handlers.persistent
def shl_viewport_depsgraph_update(scene, depsgraph=None):
    if _state["static"] and depsgraph is not None:     # edited meshes: their cached static reads are stale
        ids = [u.id.original.session_uid for u in depsgraph.updates
               if u.is_updated_geometry and isinstance(u.id, (bpy.types.Object, bpy.types.Mesh))]
        if ids:
            forget_static(ids)
    if scene.shlight.viewport_enabled:
        _tag_view3d_redraw()


@bpy.app.handlers.persistent
def shl_viewport_load_post(*_args):
    clear_caches()


def clear_caches():
    """Drop cluster caches, the last frame plan and the draw module's GPU caches (after a file load)."""
    _state["clusters"].clear()
    _state["static"].clear()
    _state["last"] = None
    _state["error"] = ""
    draw.clear_caches()


_HANDLERS = (("frame_change_post", shl_viewport_frame_change),
             ("depsgraph_update_post", shl_viewport_depsgraph_update),
             ("load_post", shl_viewport_load_post))


def _remove_app_handlers():
    for list_name, fn in _HANDLERS:
        lst = getattr(bpy.app.handlers, list_name)
        for h in [h for h in lst if getattr(h, "__name__", "") == fn.__name__]:
            lst.remove(h)


def register_extra():
    unregister_extra()
    _state["handle"] = bpy.types.SpaceView3D.draw_handler_add(_draw_callback, (), "WINDOW", "POST_VIEW")
    for list_name, fn in _HANDLERS:
        getattr(bpy.app.handlers, list_name).append(fn)


def unregister_extra():
    if _state["handle"] is not None:
        bpy.types.SpaceView3D.draw_handler_remove(_state["handle"], "WINDOW")
        _state["handle"] = None
    _remove_app_handlers()
    clear_caches()


def handler_counts():
    """``{handler list: number of shlight viewport handlers in it}`` plus ``draw`` (0 or 1)."""
    out = {name: sum(getattr(h, "__name__", "") == fn.__name__ for h in getattr(bpy.app.handlers, name))
           for name, fn in _HANDLERS}
    out["draw"] = int(_state["handle"] is not None)
    return out


# ---------------------------------------------------------------- panel

def status_lines(context):
    """``[(icon, text)]`` for the panel: what is active and why something is off."""
    scene = context.scene
    s = scene.shlight
    lines = []
    if not s.viewport_enabled:
        return [("INFO", "SH shadows are off in the viewport")]
    space = getattr(context, "space_data", None)
    shading = getattr(getattr(space, "shading", None), "type", None)
    if shading is not None and shading not in SHADING_TYPES:
        lines.append(("ERROR", "Switch to Solid or Material Preview shading"))
    recv = receiver_objects(scene, context.view_layer)
    spheres = read_spheres(scene)
    lines.append(("MESH_DATA", "%d receivers, %d spheres" % (len(recv), len(spheres))))
    names = {p: {i.identifier: i.name for i in s.bl_rna.properties[p].enum_items}
             for p in ("light_model", "exp_method")}
    lines.append(("SHADING_RENDERED", "SH Order %d, %s Sun and Sky, %s Sphere Shadows"
                  % (s.order, names["light_model"][s.light_model], names["exp_method"][s.exp_method])))
    plan = _state["last"]
    if isinstance(plan, gpu_frame.FrameReport):
        lines.append(("VIEW_CAMERA", "Last frame: %d spheres, %s, %d draws, CPU %.1f ms"
                      % (plan.spheres, "culled on the GPU per 16 px tile" if plan.culling == "TILES"
                         else "unculled", plan.draws, plan.frame_ms)))
        plan = None
    if plan is not None:
        S = len(plan.spheres)
        used = [rp.lists.flat[rp.lists.flat < S] for rp in plan.receivers if rp.lists is not None]
        in_use = len(np.unique(np.concatenate(used))) if used else 0
        lines.append(("VIEW_CAMERA", "Last frame: %d of %d spheres in use, %.1f per triangle%s"
                      % (in_use, S, plan.mean_spheres_per_triangle(), "" if plan.culled else " (unculled)")))
        logged = sum(int(np.count_nonzero(np.any(rp.lists.pixel_log != 0.0, axis=1))) for rp in plan.receivers
                     if rp.lists is not None and rp.lists.pixel_log is not None)
        if logged:                              # the log fold (Caps): far spheres summed once per cluster
            lines.append(("SHADING_SOLID", "%d curved patch%s sum their far spheres once per patch"
                          % (logged, "" if logged == 1 else "es")))
        if plan.off_screen:
            lines.append(("HIDE_ON", "%d receiver%s outside the view (not drawn; their spheres still cast)"
                          % (len(plan.off_screen), "" if len(plan.off_screen) == 1 else "s")))
        t = plan.timings
        lines.append(("TIME", "CPU %.1f ms plan + %.1f ms draw, %d draws"
                      % (t.get("cpu_ms", 0.0), t.get("draw_submit_ms", 0.0), int(getattr(plan, "draws", 0)))))
        for name, why in plan.skipped:
            lines.append(("ERROR", "%s skipped: %s" % (name, why)))
    for obj in recv:                        # issue 20: which path draws each deforming receiver
        if resolved_role(obj) == "DYNAMIC" or len(obj.modifiers) or obj.data.shape_keys is not None:
            lines.append(("MOD_ARMATURE", gpu_skinning.path_text(obj)))
    if _state["error"]:
        lines.append(("ERROR", _state["error"][:120]))
    for obj in recv:                           # (bake_cache.bake_status: cached, no per-vertex work per redraw)
        if resolved_role(obj) in ("STATIC", "STATIC_MOVING"):
            ok, msg = bake_status(obj, s.order)
            if not ok:
                lines.append(("ERROR", "%s: %s" % (obj.name, msg)))
    for empty in volume_objects(scene):
        ok, msg = grid_status(empty, s.order)
        if not ok:
            lines.append(("ERROR", "%s: %s" % (empty.name, msg)))
    return lines


class SHLIGHT_PT_viewport(bpy.types.Panel):
    bl_idname = "SHLIGHT_PT_viewport"
    bl_label = "Viewport"
    bl_parent_id = "SHLIGHT_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SH Light"

    def draw_header(self, context):
        self.layout.prop(context.scene.shlight, "viewport_enabled", text="")

    def draw(self, context):
        layout = self.layout                   # the settings are in the Shading panel (one place each)
        box = layout.box()
        for icon, text in status_lines(context):
            box.label(text=text, icon=icon)


classes = (SHLIGHT_PT_viewport,)
