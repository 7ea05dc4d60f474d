"""PRT visibility bake operator (``bpy.ops.shlight.bake_visibility``) and its "Visibility Bake" sub-panel.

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

Large faces (``refine``; unset: the scene's Refine Large Faces, metres through its Unit Scale): a receiver placed
"EVALUATED" whose corner-split evaluated mesh has an edge longer than Max Edge is baked on a refined copy
(``prt_refined``, ``..bake.refined_bake``; same two-sided path, progress and Esc); the commit writes the copy and
drops the mesh's own PRT attributes; a per-vertex bake unlinks an older copy.

Shared meshes (SCENE mode): one set of point attributes holds the visibility of one place, so a receiver
whose mesh other objects use too (linked duplicates, Alt+D) is baked only with ``make_single_user``: the
commit then gives it a copy of the mesh of its own (the first receiver of a mesh keeps the original when no
other object uses it). Without it such receivers are skipped and the report names the objects of each
shared mesh (:func:`shared_mesh_groups`). SELF bakes are in object space and stay shared.

Generative modifiers (Array, Mirror, Geometry Nodes, Screw, Solidify, ...; :func:`generative_modifiers`)
put several evaluated places on one base vertex: the base mesh cannot hold their visibility and the draw
ignores such a bake. The report names them; ``apply_modifiers`` bakes the evaluated mesh itself and the
commit makes it the object's mesh (a new mesh from the evaluated object, modifiers removed).
"""
import itertools
import time

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, IntProperty

from ..bake.ray_engine import RayScene, embree_status, thread_pool
from ..bake.two_sided import TwoSidedBake, consistent_orientation, mesh_edges, vertex_axes
from ..bake.visibility_bake import DirectionPool, snap_to_surface
from ..errors import BakeDataError, InvalidGeometryError, MissingDependencyError
from . import bake_cache, prt_contacts, prt_refined, prt_storage
from .jobs import Job, JobOperatorMixin, ensure_object_mode
from .instance_storage import commit_instances, describe_instances, gather_instances
from .bake_gather import GENERATIVE_MODIFIERS, Receiver, gather_receiver, generative_modifiers  # noqa: F401
from .scene_arrays import concatenate, instance_parts, objects_with_role, static_caster_parts
from .panel import SubPanel
from .roles import resolved_role

MODE_ITEMS = (
    ("SCENE", "Scene", "World space: shadows from every visible Static mesh (and the receiver itself)"),
    ("SELF", "Self", "Object space: shadows from the object's own geometry only (stays valid while it moves)"),
)


def shared_mesh_groups(objects, scene):
    """``{mesh name: [object names]}`` of the meshes among ``objects`` that more than one object of
    ``scene`` uses (every user in the scene is listed, receivers first)."""
    users = {}
    for ob in scene.objects:
        if ob.type == "MESH" and ob.data is not None:
            users.setdefault(ob.data.name, []).append(ob.name)
    out = {}
    for obj in objects:
        names = users.get(obj.data.name, [])
        if len(names) > 1 and obj.data.name not in out:
            wanted = [o.name for o in objects if o.data == obj.data]
            out[obj.data.name] = wanted + [n for n in names if n not in wanted]
    return out


def _scaled(gen, done, weight, total):
    """Yield a bake generator's fractions as the job's ``(done + frac * weight) / total``; closes it. Returns its
    return value (a generator's ``StopIteration.value``)."""
    try:
        while True:
            yield (done + next(gen) * weight) / total
    except StopIteration as stop:
        return stop.value
    finally:
        gen.close()


_BAKE_IDS = itertools.count(int(time.time() * 1000) % 1000000)


class BakeVisibilityJob(Job):
    """Bakes every receiver (generator :meth:`steps`), writes all of them in :meth:`commit`."""

    title = "Visibility bake"

    def __init__(self, receivers, casters, mode, order, rays, seed, notes, refine=None):
        self.receivers = receivers
        self.refine = refine            # RefineOptions of the receivers with a ``refine`` source
        # (vertices, triangles, closed) world-space soup for SCENE (wound consistently; closed: the faces of
        # closed patches, whose back faces mean "inside geometry"), None for SELF
        self.casters = casters
        self.closed = None if casters is None else casters[2]
        self.mode, self.order, self.rays, self.seed = mode, int(order), int(rays), int(seed)
        self.notes = list(notes)
        self.finished = False

    @staticmethod
    def _weight(rec):
        if rec.refine is not None:
            return rec.refine.estimate[0]
        return rec.n_vertices * (2 if rec.contact_source is not None else 1)   # Contacts: a second bake maybe

    def steps(self):
        total = float(sum(self._weight(r) for r in self.receivers)) or 1.0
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
            if rec.refine is not None:       # large faces: a refined copy, baked by the same two-sided path
                weight = self._weight(rec)
                gen = prt_refined.bake_receiver(rec, scene, self.order, self.rays, self.seed, directions, closed,
                                                self.refine)
                if not (yield from _scaled(gen, done, weight, total)):
                    return
                note = prt_refined.budget_note(rec, self.refine)
                if note:
                    self.notes.append(("WARNING", note))
                rec.seconds = time.perf_counter() - t0
                done += weight
                continue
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
            yield from _scaled(bake.steps(), done, rec.n_vertices, total)
            if not bake.finished:
                return
            rec.coeffs, rec.back = bake.front, bake.back
            if self.mode == "SCENE":     # stored in object space (the draw compares them with object-space faces)
                m3 = np.asarray(ev.matrix, np.float64)[:3, :3]
                obj_axes = rec.axes @ m3                  # n_object ~ M^T n_world (a covector)
                rec.axes = obj_axes / np.maximum(np.linalg.norm(obj_axes, axis=1, keepdims=True), 1e-300)
            rec.buried = (int((~bake.front_ok).sum() + (~bake.back_ok).sum()), int(bake.filled.sum()))
            rec.rays_traced = bake.rays_traced
            rec.fit_points = bake.fit_points
            rec.invalid_normals = bake.invalid_normals
            if rec.contact_source is not None:      # Contacts: refined from them where the shadows vary
                gen = prt_contacts.refine_contacts(rec, bake, scene, self.order, self.rays, self.seed, directions,
                                                  closed)
                if not (yield from _scaled(gen, done + rec.n_vertices, rec.n_vertices, total)):
                    return
            rec.seconds = time.perf_counter() - t0
            done += rec.n_vertices * (2 if rec.contact_source is not None else 1)   # its _weight when gathered
        self.finished = True
        yield 1.0

    def commit(self, context):
        if not self.finished:
            raise BakeDataError("the bake did not finish; nothing was written")
        targets, instances = [], {}
        for rec in self.receivers:  # check everything before writing anything
            if rec.instance is not None:
                holder = bpy.data.objects.get(rec.instance[0])
                front, back = (rec.coeffs, rec.back) if rec.refined is None else (rec.refined.front, rec.refined.back)
                if holder is None or front is None or not (np.all(np.isfinite(front)) and np.all(np.isfinite(back))) \
                        or (rec.refined is not None and rec.instance[2] not in bpy.data.objects):
                    raise BakeDataError("%s changed during the bake; nothing was written" % rec.object_name)
                instances.setdefault(rec.instance[0], []).append(rec)
                continue
            obj = bpy.data.objects.get(rec.object_name)
            if obj is None or obj.type != "MESH" or obj.data.name != rec.mesh_name:
                raise BakeDataError("%s changed during the bake; nothing was written" % rec.object_name)
            count = (len(obj.evaluated_get(context.evaluated_depsgraph_get()).data.vertices) if rec.apply_modifiers
                     else len(obj.data.vertices))
            front, back = (rec.coeffs, rec.back) if rec.refined is None else (rec.refined.front, rec.refined.back)
            if count != rec.n_vertices or (rec.refined is None and rec.coeffs.shape[0] != rec.n_vertices):
                raise BakeDataError("%s: the vertex count changed during the bake; nothing was written"
                                    % rec.object_name)
            if not (np.all(np.isfinite(front)) and np.all(np.isfinite(back))):
                raise BakeDataError("%s: the bake produced non-finite values; nothing was written"
                                    % rec.object_name)
            targets.append((rec, obj))
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
        made_single, applied = self._own_meshes(context, targets)
        bake_id = "%s-%d" % (stamp, next(_BAKE_IDS))   # tells bakes within one second apart (draw caches)

        def meta_of(rec, obj):
            return {"order": self.order, "rays": self.rays, "mode": self.mode, "seconds": float(rec.seconds),
                    "vertices": rec.n_vertices, "baked_at": stamp,
                    "geometry_hash": rec.hash or prt_storage.geometry_hash(obj, self.mode), "seed": self.seed,
                    "rays_traced": int(rec.rays_traced), "placement": rec.placement, "bake_id": bake_id,
                    "buried_sides": rec.buried[0], "filled_sides": rec.buried[1], "fit_points": int(rec.fit_points)}
        # refined copies are made (new datablocks) before anything of the user's is written
        copies = prt_refined.make_copies(targets, lambda rec, obj: dict(
            meta_of(rec, obj), source_hash=rec.source_hash or prt_storage.geometry_hash(obj, "SELF")))
        try:
            inst_copies = prt_contacts.make_instance_copies([r for v in instances.values() for r in v], meta_of)
        except Exception:
            for copy in copies.values():
                bpy.data.meshes.remove(copy)
            raise
        refined = []
        for rec, obj in targets:
            if rec.refined is not None:
                copy = copies[rec.object_name]
                prt_refined.attach_copy(obj, copy)
                refined.append("%s (%d vertices)" % (obj.name, len(copy.vertices)))
            else:
                prt_storage.write_two_sided(obj.data, rec.coeffs, rec.back, rec.axes, meta_of(rec, obj))
                prt_refined.clear_copy(obj.data)
            if rec.buried[1]:
                self.notes.append(("INFO", "%s: %d vertex sides start inside other geometry; they were "
                                           "baked at the nearest visible surface point or took their "
                                           "neighbours' visibility" % (rec.object_name, rec.buried[1])))
            if rec.invalid_normals:
                self.notes.append(("WARNING", "%s: %d vertices touch only zero-area faces (no normal); "
                                              "they were stored as fully blocked"
                                   % (rec.object_name, rec.invalid_normals)))
        extra = commit_instances({h: [(r.instance[1], r.instance[2], r.coeffs, r.back, r.axes, r.evaluated.matrix,
                                       inst_copies.get(id(r))) for r in recs] for h, recs in instances.items()},
                                 self.order, bake_id)
        verts = sum(r.n_vertices for r in self.receivers)
        secs = sum(r.seconds for r in self.receivers)
        if refined:
            extra += "; refined copies: %s" % ", ".join(refined)
        if made_single:
            extra += "; made single user (own mesh copy): %s" % ", ".join(made_single)
        if applied:
            extra += "; modifiers applied: %s" % ", ".join(applied)
        return "Visibility bake (%s): %d object%s, %d vertices, SH order %d, %d rays, %.2f s%s" % (
            self.mode.lower(), len(targets), "" if len(targets) == 1 else "s", verts, self.order, self.rays, secs,
            extra)

    @staticmethod
    def _own_meshes(context, targets):
        """Give receivers marked ``single_user`` a copy of their mesh and make the evaluated mesh the own mesh
        of those marked ``apply_modifiers`` (all checked already); returns the two lists of object names."""
        made_single, applied = [], []
        keeps = {}
        for rec, obj in targets:
            if rec.single_user:
                # the first receiver of a mesh keeps it unless an object that is not baked uses it too
                others = [o for o in context.scene.objects if o.data == obj.data
                          and o.name not in {r.object_name for r, _o in targets}]
                if others or obj.data.name in keeps:
                    obj.data = obj.data.copy()
                    made_single.append(obj.name)
                keeps.setdefault(rec.mesh_name, obj.name)
        depsgraph = context.evaluated_depsgraph_get() if any(r.apply_modifiers for r, _o in targets) else None
        for rec, obj in targets:
            if rec.apply_modifiers:
                mesh = bpy.data.meshes.new_from_object(obj.evaluated_get(depsgraph), preserve_all_data_layers=True,
                                                       depsgraph=depsgraph)
                obj.modifiers.clear()
                obj.data = mesh
                applied.append(obj.name)
        return made_single, applied


def make_bake_job(context, mode="SCENE", order=4, rays=256, seed=0, make_single_user=False, apply_modifiers=False,
                  refine=None):
    """Gather receivers and casters from ``context`` (nothing is written); raises :class:`ShlightError`.
    ``make_single_user`` / ``apply_modifiers``: the user's consent to give shared-mesh receivers their own
    mesh copy and to apply generative modifiers (see the module notes). ``refine``: ``RefineOptions`` (None:
    every receiver per vertex): receivers with an edge longer than ``refine.max_edge`` are baked on a
    refined copy (``prt_refined``)."""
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
    receivers, skipped, seen_meshes, problems = [], [], {}, []
    scene_scale = prt_refined.unit_scale(scene)
    shared = {}
    if mode == "SCENE":
        shared = shared_mesh_groups([o for o in candidates if o.type == "MESH" and o.data is not None], scene)
        if shared and not make_single_user:
            for mesh_name, names in shared.items():
                notes.append(("WARNING", "%s share the mesh %s, which can hold the scene bake of one place only: "
                                         "not baked. Bake with Make Single User (each gets its own copy of the "
                                         "mesh), or make them single users (Object > Relations > Make Single "
                                         "User > Object & Data)" % (", ".join(names), mesh_name)))
                skipped.append("%s (shared mesh %s)" % (", ".join(names), mesh_name))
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
        if obj.data.name in shared and not make_single_user:
            continue
        if obj.data.name in seen_meshes and mode == "SELF":
            notes.append(("INFO", "%s shares its mesh with %s: their object-space bake is one"
                          % (obj.name, seen_meshes[obj.data.name])))
            continue
        try:
            rec = gather_receiver(obj, depsgraph, mode, notes, apply_modifiers)
        except InvalidGeometryError as exc:
            notes.append(("WARNING", "%s skipped: %s" % (obj.name, exc)))
            skipped.append("%s (%s)" % (obj.name, exc))
            continue
        seen_meshes.setdefault(obj.data.name, obj.name)
        rec.single_user = obj.data.name in shared
        # of the geometry as gathered (and baked); a mesh made from the evaluated object is hashed at the commit
        rec.hash = None if rec.apply_modifiers else prt_storage.geometry_hash(obj, mode)
        prt_refined.gather_receiver(rec, obj, depsgraph, mode, refine, problems, scene_scale)
        receivers.append(rec)
    inst_parts, inst_keys = [], []
    if mode == "SCENE":
        # Static mesh instances: each is baked at its place (stored on its instancer, instance_storage) when
        # nothing is selected or its instancer is, refined by the objects' rule; all of them cast
        inst_parts, left_out, inst_keys = instance_parts(depsgraph, ("STATIC",), with_keys=True)
        receivers += gather_instances(inst_parts, inst_keys, left_out, {o.name for o in selected}, notes,
                                      lambda *a: prt_contacts.gather_instance(Receiver.for_instance(*a), depsgraph,
                                                                             refine, problems, scene_scale))
    prt_refined.per_vertex_if_misscaled(receivers, problems, notes)
    if not receivers:
        what = ("select mesh objects or set objects' role to %s"
                % ("Static" if mode == "SCENE" else "Static moving"))
        raise InvalidGeometryError("Nothing to bake: %s%s" % (what, ("; skipped: " + ", ".join(skipped))
                                                             if skipped else ""))
    casters = None
    if mode == "SCENE":
        # every visible Static mesh, plus the receivers (already evaluated: not evaluated twice)
        baked = {r.object_name for r in receivers}
        others, _, left_out = static_caster_parts(scene, depsgraph, view_layer, exclude=baked, instances=False)
        for name, reason in left_out:
            notes.append(("INFO" if reason == "no faces" else "WARNING", "caster %s left out: %s" % (name, reason)))
        baked_instances = {id(r.evaluated) for r in receivers if r.instance is not None}
        others += [p for p in inst_parts if id(p) not in baked_instances]   # the instances not baked cast too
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
    return BakeVisibilityJob(receivers, casters, mode, order, rays, seed, notes, refine)


def bake_poll_problem(context):
    """Why no visibility bake can run in ``context`` (a sentence for ``poll_message_set``), or None."""
    ok, message = embree_status()
    if not ok:
        return message
    if any(o.type == "MESH" for o in getattr(context, "selected_objects", None) or ()):
        return None
    scene = context.scene
    if any(o.type == "MESH" and o.shlight.kind == "NONE" and resolved_role(o) in ("STATIC", "STATIC_MOVING")
           for o in scene.objects):
        return None
    return "Nothing to bake: select meshes, or give meshes the role Static or Static Moving"


class SHLIGHT_OT_bake_visibility(JobOperatorMixin, bpy.types.Operator):
    """Bake per-vertex SH visibility of the selected meshes, or of every Static (Scene) or Static Moving (Self) mesh"""

    bl_idname = "shlight.bake_visibility"
    bl_label = "Bake Visibility"

    order: IntProperty(name="SH Order", default=4, min=2, max=6,
                       description="SH order (bands 0..order-1, order^2 coefficients per vertex)")
    rays: IntProperty(name="Rays per Vertex", default=256, min=16, max=4096,
                      description="Rays traced per vertex and side (directions above its tangent plane; "
                                  "both sides are baked)")
    mode: EnumProperty(name="Mode", items=MODE_ITEMS, default="SCENE")
    seed: IntProperty(name="Seed", default=0, min=0, description="Seed of the per-vertex ray rotations")
    make_single_user: BoolProperty(
        name="Make Single User", default=False,
        description="Objects that share a mesh (linked duplicates) each get their own copy of it, so each can hold "
                    "the bake of its own place (Scene mode); without it they are not baked")
    apply_modifiers: BoolProperty(
        name="Apply Modifiers", default=False,
        description="Objects whose modifiers copy the mesh to other places (Array, Mirror, Geometry Nodes) are "
                    "baked as evaluated and their modifiers applied; without it they bake on the base mesh, "
                    "which the copies cannot use")
    refine: BoolProperty(
        name="Refine Large Faces", default=True,
        description="Meshes with edges longer than the scene's Max Edge (SH Light > Visibility Bake) are baked on "
                    "a refined copy split where the shadows vary; the mesh itself is not changed. Unset, the "
                    "scene's Refine Large Faces decides (on by default); False bakes every mesh per vertex")

    @classmethod
    def poll(cls, context):
        problem = bake_poll_problem(context)
        if problem:
            cls.poll_message_set(problem)
            return False
        return True

    def make_job(self, context):
        # the scene's Refine Large Faces (lengths in metres, through its Unit Scale) unless told otherwise
        told = self.properties.is_property_set("refine")
        refine = prt_refined.scene_options(context.scene, self.refine if told else None)
        return make_bake_job(context, self.mode, self.order, self.rays, self.seed, self.make_single_user,
                             self.apply_modifiers, refine)


class SHLIGHT_PT_prt_bake(SubPanel, bpy.types.Panel):
    """Visibility bake: the shadows of Static geometry, baked per vertex (PRT, precomputed radiance transfer)"""

    bl_idname = "SHLIGHT_PT_prt_bake"
    bl_label = "Visibility Bake"

    def draw_header_preset(self, context):
        from .presets import SHLIGHT_PT_bake_presets
        SHLIGHT_PT_bake_presets.draw_panel_header(self.layout)

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        settings = context.scene.shlight
        layout.prop(settings, "bake_rays")
        prt_refined.draw_settings(layout, context.scene)
        row = layout.row(align=True)
        for mode, label, icon in (("SCENE", "Bake Scene", "SCENE_DATA"), ("SELF", "Bake Self", "OBJECT_DATA")):
            op = row.operator(SHLIGHT_OT_bake_visibility.bl_idname, text=label, icon=icon)
            op.mode, op.order, op.rays = mode, settings.order, settings.bake_rays  # refine: the scene's
        obj = context.object
        if obj is not None and obj.type == "MESH":
            good, message = bake_cache.bake_status(obj, settings.order)
            layout.label(text=message, icon="CHECKMARK" if good else "ERROR")
            prt_refined.draw_status(layout, context, obj)   # the bake's kind, the cost before (re-)baking
            _draw_mesh_notes(layout, context, obj, settings)
        elif obj is not None and describe_instances(obj):       # an instancer (collection instance)
            layout.label(text=describe_instances(obj))


def _draw_mesh_notes(layout, context, obj, settings):
    """Shared mesh and generative modifiers of the active object: what is wrong and the bake that fixes it."""
    users = [o.name for o in context.scene.objects if o.type == "MESH" and o.data == obj.data]
    fixes = []
    if len(users) > 1:
        col = layout.column(align=True)
        col.label(text="Mesh %s is shared by %d objects:" % (obj.data.name, len(users)), icon="ERROR")
        col.label(text="one scene bake per mesh; bake with its own copy")
        fixes.append(("make_single_user", "Bake Scene, Make Single User"))
    mods = generative_modifiers(obj, context.evaluated_depsgraph_get())
    if mods:
        col = layout.column(align=True)
        col.label(text="%s cop%s the mesh:" % (", ".join(mods), "y" if len(mods) > 1 else "ies"), icon="ERROR")
        col.label(text="its copies cannot use a base-mesh bake")
        fixes.append(("apply_modifiers", "Bake Scene, Apply Modifiers"))
    for prop, label in fixes:
        op = layout.row().operator(SHLIGHT_OT_bake_visibility.bl_idname, text=label, icon="SCENE_DATA")
        op.mode, op.order, op.rays = "SCENE", settings.order, settings.bake_rays
        setattr(op, prop, True)


classes = (SHLIGHT_OT_bake_visibility, SHLIGHT_PT_prt_bake)
