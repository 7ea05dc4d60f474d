"""PRT visibility bake operator (``bpy.ops.shlight.bake_visibility``) and its "PRT bake" sub-panel.

Receivers: the selected mesh objects, or (nothing selected) every visible object whose role is Static
(mode SCENE) or Static moving (mode SELF).

* SCENE: world space. Casters are every visible Static mesh plus the receivers themselves, evaluated
  (modifiers applied), triangulated, in one Embree scene shared by all receivers.
* SELF: object space, each receiver against its own evaluated geometry only (valid while it moves).

Where the result lives: the receiver's *original* mesh, POINT domain (``prt_storage``). Placement of the
baked points: if the evaluated mesh has as many vertices as the original (deform modifiers, armature,
displace), the evaluated positions and normals are used ("EVALUATED"). If a modifier changed the vertex
count (subdivision, ...), each original vertex is moved along its normal onto the evaluated surface
(nearest hit within its longest incident edge, :func:`..bake.visibility_bake.snap_to_surface`), keeps
its original normal, and is baked there against the evaluated casters ("SNAPPED"; vertices with no
surface in reach stay at their original position).
"""
import time

import bpy
import numpy as np
from bpy.props import EnumProperty, IntProperty

from ..bake.ray_engine import RayScene, embree_status, thread_pool, validate_mesh
from ..bake.two_sided import TwoSidedBake, consistent_orientation, mesh_edges, vertex_axes
from ..bake.visibility_bake import DirectionPool, snap_to_surface
from ..errors import BakeDataError, InvalidGeometryError, MissingDependencyError
from . import prt_storage
from .jobs import Job, JobOperatorMixin, ensure_object_mode
from .scene_arrays import (concatenate, evaluated_mesh_arrays, mesh_arrays_from_mesh, objects_with_role,
                           static_caster_parts)
from .panel import SubPanel

MODE_ITEMS = (
    ("SCENE", "Scene", "World space: shadows from every visible Static mesh (and the receiver itself)"),
    ("SELF", "Self", "Object space: shadows from the object's own geometry only (stays valid while it moves)"),
)


class _Receiver:
    """Arrays of one receiver, gathered before the job runs (names, not Blender references, are kept)."""

    def __init__(self, obj, evaluated, points, normals, placement, max_snap=None, triangles=None):
        self.object_name = obj.name
        self.mesh_name = obj.data.name
        self.n_vertices = len(obj.data.vertices)
        self.evaluated = evaluated      # MeshArrays of the evaluated mesh (bake space)
        self.points = points            # (V, 3) original-vertex positions in bake space
        self.normals = normals          # (V, 3)
        self.placement = placement      # "EVALUATED" | "SNAPPED"
        self.max_snap = max_snap        # (V,) snap reach, SNAPPED only
        #: (T, 3) triangles over ``points`` (the bake axes and the buried-side fill's neighbours)
        self.triangles = evaluated.triangles if triangles is None else triangles
        self.coeffs = None              # front hemisphere (V, K)
        self.back = None                # back hemisphere (V, K)
        self.axes = None                # (V, 3) bake axes
        self.buried = (0, 0)            # (sides found buried, of which filled from neighbours)
        self.orientation = None         # (flip, closed) of ``triangles`` when the scene bake oriented them
        self.seconds = 0.0
        self.rays_traced = 0
        self.invalid_normals = 0
        self.snapped = 0
        self.hash = None                # prt_storage.geometry_hash when gathered (edits during the bake
                                        # then show as stale, not as fresh)


def _longest_incident_edge(mesh, points):
    """``(V,)`` length of the longest edge at each vertex (0 for loose vertices), in the units of ``points``."""
    ne = len(mesh.edges)
    ev = np.empty(ne * 2, dtype=np.int32)
    mesh.edges.foreach_get("vertices", ev)
    ev = ev.reshape(ne, 2)
    length = np.linalg.norm(points[ev[:, 0]] - points[ev[:, 1]], axis=1)
    out = np.zeros(len(points))
    np.maximum.at(out, ev[:, 0], length)
    np.maximum.at(out, ev[:, 1], length)
    return out


def _gather_receiver(obj, depsgraph, mode, notes):
    """Receiver arrays of one object; raises :class:`InvalidGeometryError` (the object is then skipped)."""
    space = "WORLD" if mode == "SCENE" else "OBJECT"
    mesh = obj.data
    if len(mesh.polygons) == 0:
        raise InvalidGeometryError("%s has no faces" % obj.name)
    evaluated = evaluated_mesh_arrays(obj, depsgraph, space)
    validate_mesh(evaluated.vertices, evaluated.triangles, obj.name)  # no faces, NaN/inf, all zero-area
    nv = len(mesh.vertices)
    if space == "WORLD" and np.linalg.det(evaluated.matrix[:3, :3]) < 0.0:
        notes.append(("WARNING", "%s has a negative scale (mirrored): its normals and face winding were "
                                 "corrected for the bake" % obj.name))
    if len(evaluated.vertices) == nv:
        return _Receiver(obj, evaluated, evaluated.vertices, evaluated.normals, "EVALUATED")
    original = mesh_arrays_from_mesh(mesh, evaluated.matrix if space == "WORLD" else None, obj.name)
    if not np.all(np.isfinite(original.vertices)):
        raise InvalidGeometryError("%s has NaN or infinite vertex coordinates" % obj.name)
    notes.append(("INFO", "%s: modifiers change the vertex count (%d -> %d); its %d original vertices were "
                          "moved onto the evaluated surface and baked there"
                  % (obj.name, nv, len(evaluated.vertices), nv)))
    reach = _longest_incident_edge(mesh, original.vertices)
    return _Receiver(obj, evaluated, original.vertices, original.normals, "SNAPPED", reach, original.triangles)


class BakeVisibilityJob(Job):
    """Bakes every receiver (generator :meth:`steps`), writes all of them in :meth:`commit`."""

    title = "PRT bake"

    def __init__(self, receivers, casters, mode, order, rays, seed, notes):
        self.receivers = receivers
        # (vertices, triangles, closed) world-space soup for SCENE (wound consistently; closed: the faces of
        # closed patches, whose back faces mean "inside geometry"), None for SELF
        self.casters = casters
        self.closed = None if casters is None else casters[2]
        self.mode, self.order, self.rays, self.seed = mode, int(order), int(rays), int(seed)
        self.notes = list(notes)
        self.finished = False

    def steps(self):
        total = float(sum(r.n_vertices for r in self.receivers)) or 1.0
        done = 0.0
        yield 0.0
        shared = None
        if self.mode == "SCENE":
            self.status = "building the ray scene"
            shared = RayScene(*self.casters[:2], commit=False, checked=True)
            # Embree's BVH build runs on a worker (one thread, no GIL) while this thread makes the
            # direction pool and the first rays (VisibilityBake.steps)
            thread_pool().submit(shared.commit)
        directions = DirectionPool(self.rays, self.order, self.seed)  # shared by every receiver
        for i, rec in enumerate(self.receivers):
            self.status = "object %d/%d: %s" % (i + 1, len(self.receivers), rec.object_name)
            t0 = time.perf_counter()
            ev = rec.evaluated
            # casters wound consistently (closed parts outward): the buried-side test counts back-face hits
            closed = self.closed
            if shared is None:
                flip, closed = consistent_orientation(ev.vertices, ev.triangles, with_closed=True)
                own_tris = ev.triangles.copy()
                own_tris[flip] = own_tris[flip][:, ::-1]
                if rec.placement == "EVALUATED":
                    rec.orientation = (flip, closed)
                scene = RayScene(ev.vertices, own_tris, commit=False, checked=True)
            else:
                scene = shared
            points = rec.points
            if rec.placement == "SNAPPED":
                own = scene if shared is None else RayScene(ev.vertices, ev.triangles, checked=True)
                points, moved = snap_to_surface(own, rec.points, rec.normals, rec.max_snap)
                rec.snapped = int(moved.sum())
            # both hemispheres around a winding-independent axis; buried sides re-baked at the visible surface
            rec.axes, inside = vertex_axes(points, rec.triangles, rec.normals, with_inside=True,
                                           orientation=rec.orientation)
            bake = TwoSidedBake(scene, points, rec.axes, self.order, self.rays, self.seed,
                                edges=mesh_edges(rec.triangles, len(points)), pool=directions, closed=closed,
                                inside=inside)
            gen = bake.steps()
            try:
                for frac in gen:
                    yield (done + frac * rec.n_vertices) / total
            finally:
                gen.close()
            if not bake.finished:
                return
            rec.coeffs, rec.back = bake.front, bake.back
            if self.mode == "SCENE":     # stored in object space (the draw compares them with object-space faces)
                m3 = np.asarray(ev.matrix, np.float64)[:3, :3]
                obj_axes = rec.axes @ m3                  # n_object ~ M^T n_world (a covector)
                rec.axes = obj_axes / np.maximum(np.linalg.norm(obj_axes, axis=1, keepdims=True), 1e-300)
            rec.buried = (int((~bake.front_ok).sum() + (~bake.back_ok).sum()), int(bake.filled.sum()))
            rec.rays_traced = bake.rays_traced
            rec.invalid_normals = bake.invalid_normals
            rec.seconds = time.perf_counter() - t0
            done += rec.n_vertices
        self.finished = True
        yield 1.0

    def commit(self, context):
        if not self.finished:
            raise BakeDataError("the bake did not finish; nothing was written")
        targets = []
        for rec in self.receivers:  # check everything before writing anything
            obj = bpy.data.objects.get(rec.object_name)
            if obj is None or obj.type != "MESH" or obj.data.name != rec.mesh_name:
                raise BakeDataError("%s changed during the bake; nothing was written" % rec.object_name)
            if len(obj.data.vertices) != rec.n_vertices or rec.coeffs.shape[0] != rec.n_vertices:
                raise BakeDataError("%s: the vertex count changed during the bake; nothing was written"
                                    % rec.object_name)
            if not (np.all(np.isfinite(rec.coeffs)) and np.all(np.isfinite(rec.back))):
                raise BakeDataError("%s: the bake produced non-finite values; nothing was written"
                                    % rec.object_name)
            targets.append((rec, obj))
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
        for rec, obj in targets:
            meta = {
                "order": self.order, "rays": self.rays, "mode": self.mode, "seconds": float(rec.seconds),
                "vertices": rec.n_vertices, "baked_at": stamp,
                "geometry_hash": rec.hash or prt_storage.geometry_hash(obj, self.mode),
                "seed": self.seed, "rays_traced": int(rec.rays_traced), "placement": rec.placement,
                # unique per bake (``baked_at`` has whole seconds): caches keyed on the bake see a re-bake
                "bake_id": "%x" % time.time_ns(),
            }
            meta["buried_sides"], meta["filled_sides"] = rec.buried
            prt_storage.write_two_sided(obj.data, rec.coeffs, rec.back, rec.axes, meta)
            if rec.buried[1]:
                self.notes.append(("INFO", "%s: %d vertex sides start inside other geometry; they were "
                                           "baked at the nearest visible surface point or took their "
                                           "neighbours' visibility" % (rec.object_name, rec.buried[1])))
            if rec.invalid_normals:
                self.notes.append(("WARNING", "%s: %d vertices touch only zero-area faces (no normal); "
                                              "they were stored as fully blocked"
                                   % (rec.object_name, rec.invalid_normals)))
        verts = sum(r.n_vertices for r in self.receivers)
        secs = sum(r.seconds for r in self.receivers)
        return "PRT %s bake: %d object%s, %d vertices, order %d, %d rays, %.2f s" % (
            self.mode.lower(), len(targets), "" if len(targets) == 1 else "s", verts, self.order, self.rays, secs)


def make_bake_job(context, mode="SCENE", order=4, rays=256, seed=0):
    """Gather receivers and casters from ``context`` (nothing is written); raises :class:`ShlightError`."""
    ok, message = embree_status()
    if not ok:
        raise MissingDependencyError(message)
    ensure_object_mode(context)  # edit-mode changes must be in the mesh before it is read
    scene = context.scene
    view_layer = context.view_layer
    depsgraph = context.evaluated_depsgraph_get()
    notes = []
    selected = list(context.selected_objects)
    if selected:
        candidates = selected
    else:
        candidates = objects_with_role(scene, "STATIC" if mode == "SCENE" else "STATIC_MOVING", view_layer)
    receivers, skipped, seen_meshes = [], [], {}
    for obj in candidates:
        if obj.type != "MESH":
            notes.append(("INFO", "%s skipped: not a mesh (%s)" % (obj.name, obj.type.lower())))
            skipped.append("%s (not a mesh)" % obj.name)
            continue
        if obj.data.library is not None:
            notes.append(("WARNING", "%s skipped: its mesh is linked from a library and cannot be written"
                          % obj.name))
            skipped.append("%s (linked mesh)" % obj.name)
            continue
        if obj.data.name in seen_meshes:
            notes.append(("WARNING", "%s skipped: it shares its mesh with %s, which is baked instead"
                          % (obj.name, seen_meshes[obj.data.name])))
            continue
        try:
            rec = _gather_receiver(obj, depsgraph, mode, notes)
        except InvalidGeometryError as exc:
            notes.append(("WARNING", "%s skipped: %s" % (obj.name, exc)))
            skipped.append("%s (%s)" % (obj.name, exc))
            continue
        seen_meshes[obj.data.name] = obj.name
        rec.hash = prt_storage.geometry_hash(obj, mode)  # of the geometry as gathered (and baked)
        receivers.append(rec)
    if not receivers:
        what = ("select mesh objects or set objects' role to %s"
                % ("Static" if mode == "SCENE" else "Static moving"))
        raise InvalidGeometryError("Nothing to bake: %s%s" % (what, ("; skipped: " + ", ".join(skipped))
                                                             if skipped else ""))
    casters = None
    if mode == "SCENE":
        # every visible Static mesh, plus the receivers (already evaluated: not evaluated twice)
        baked = {r.object_name for r in receivers}
        others, _, left_out = static_caster_parts(scene, depsgraph, view_layer, exclude=baked)
        for name, reason in left_out:
            notes.append(("INFO" if reason == "no faces" else "WARNING", "caster %s left out: %s" % (name, reason)))
        verts, tris, owner = concatenate([r.evaluated for r in receivers] + others)
        if len(tris) == 0:
            raise InvalidGeometryError("Nothing casts shadows: no visible Static mesh with faces")
        # every part is checked already (receivers by validate_mesh, the others finite with faces):
        # the job's RayScene skips a second zero-area pass (checked=True)
        # wound consistently (closed parts outward), whatever the user's winding: the buried-side test
        # (``two_sided.side_validity``) counts back-face hits; the receivers' axes reuse the orientation
        flip, closed = consistent_orientation(verts, tris, with_closed=True)
        for k, rec in enumerate(receivers):
            if rec.placement == "EVALUATED":
                rec.orientation = (flip[owner == k], closed[owner == k])
        oriented = tris.copy()
        oriented[flip] = oriented[flip][:, ::-1]
        casters = (verts, oriented, closed)
    return BakeVisibilityJob(receivers, casters, mode, order, rays, seed, notes)


class SHLIGHT_OT_bake_visibility(JobOperatorMixin, bpy.types.Operator):
    """Bake per-vertex SH visibility (PRT) of the selected meshes, or of every Static object"""

    bl_idname = "shlight.bake_visibility"
    bl_label = "Bake PRT Visibility"
    bl_options = {"REGISTER", "UNDO"}

    order: IntProperty(name="Order", default=4, min=2, max=6,
                       description="SH order (bands 0..order-1, order^2 coefficients per vertex)")
    rays: IntProperty(name="Rays", default=256, min=16, max=4096,
                      description="Rays traced per vertex and side (directions above its tangent plane; "
                                  "both sides are baked)")
    mode: EnumProperty(name="Mode", items=MODE_ITEMS, default="SCENE")
    seed: IntProperty(name="Seed", default=0, min=0, description="Seed of the per-vertex ray rotations")

    def make_job(self, context):
        return make_bake_job(context, self.mode, self.order, self.rays, self.seed)


class SHLIGHT_PT_prt_bake(SubPanel, bpy.types.Panel):
    bl_idname = "SHLIGHT_PT_prt_bake"
    bl_label = "PRT bake"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.shlight
        col = layout.column(align=True)
        col.prop(settings, "bake_order")
        col.prop(settings, "bake_rays")
        ok, _message = embree_status()
        row = layout.row(align=True)
        row.enabled = ok
        for mode, label in (("SCENE", "Bake Scene"), ("SELF", "Bake Self")):
            op = row.operator(SHLIGHT_OT_bake_visibility.bl_idname, text=label, icon="RENDER_STILL")
            op.mode, op.order, op.rays = mode, settings.bake_order, settings.bake_rays
        obj = context.object
        if obj is not None and obj.type == "MESH":
            good, message = prt_storage.bake_status(obj, settings.order)
            layout.label(text=message, icon="CHECKMARK" if good else "ERROR")


classes = (SHLIGHT_OT_bake_visibility, SHLIGHT_PT_prt_bake)
