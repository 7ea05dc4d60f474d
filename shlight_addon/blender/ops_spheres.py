"""Shadow Spheres (sphere blockers) in Blender: ``shlight.fit_spheres``, ``shlight.clear_spheres``,
``shlight.show_spheres``, the "Shadow Spheres" sub-panel, and :func:`read_blockers` (what the shading reads
every frame).

Storage (docs/architecture.md): one empty per sphere, ``empty_display_type='SPHERE'``, world radius =
``empty_display_size x`` the largest world-scale axis, ``shlight.kind='BLOCKER'``, ``opacity``,
``blocker_enabled``, ``proxy_source``; collection ``"Shadow Spheres / <object>"`` inside ``"Shadow Spheres"``
(files from before the name carry ``"SH Blockers"``: found by :func:`fit_collection` and
:func:`root_collections`, renamed when the object is fitted again).
The collection holds the fit report as ID property ``shl_sphere_fit`` (dict).

Skinned meshes (an Armature modifier): vertices of the *rest* shape are grouped by their dominant deform
bone, the budget is spread by region volume, each region is fitted, and every sphere is bone-parented
with ``matrix_parent_inverse = (A . B_rest . T(0, length, 0))^-1`` (bone parenting is relative to the
tail), so ``world(t) = A P_b(t) B_rest^-1 A^-1 X``: exactly the linear-blend motion of a vertex
weighted fully to that bone. Other meshes: spheres parented to the object.
"""
import threading
from dataclasses import dataclass

import bpy
import numpy as np
from bpy.props import BoolProperty, IntProperty
from mathutils import Matrix

from ..errors import CancelledError, InvalidGeometryError
from ..proxies.solid_sampling import build_solid, check_mesh
from ..proxies.sphere_fit import cover_points, fit_sphere_set, surface_sampler
from ..proxies.sphere_metrics import grid_errors, nearest_index
from .jobs import Job, JobOperatorMixin
from .scene_arrays import evaluated_mesh_arrays, matrix_to_numpy, mesh_arrays_from_mesh
from .panel import SubPanel

ROOT_COLLECTION = "Shadow Spheres"
LEGACY_ROOT = "SH Blockers"   # the collections' name in files saved before "Shadow Spheres"
REPORT_KEY = "shl_sphere_fit"


def collection_name(obj_name, root=ROOT_COLLECTION):
    return "%s / %s" % (root, obj_name)


def fit_collection(obj_name):
    """The collection holding ``obj_name``'s spheres (or its legacy-named one), or None."""
    return (bpy.data.collections.get(collection_name(obj_name))
            or bpy.data.collections.get(collection_name(obj_name, LEGACY_ROOT)))


def root_collections():
    """The top collections of the spheres: ``"Shadow Spheres"`` and a legacy ``"SH Blockers"`` if present."""
    return [c for c in (bpy.data.collections.get(n) for n in (ROOT_COLLECTION, LEGACY_ROOT)) if c is not None]


@dataclass
class BlockerSet:
    """Enabled, visible sphere blockers: ``centers (S, 3)`` world, ``radii (S,)`` world, ``opacity (S,)``,
    ``source (S,)`` fitted object names, ``names (S,)`` empty names."""

    centers: np.ndarray
    radii: np.ndarray
    opacity: np.ndarray
    source: np.ndarray
    names: np.ndarray

    def __len__(self):
        return len(self.radii)


def _blocker_visible(obj, view_layer, show_all, in_layer):
    """Whether blocker ``obj`` casts in ``view_layer``; ``in_layer`` the set of the layer's object names (one
    ``keys()`` read for all blockers instead of one lookup each)."""
    if obj.name not in in_layer:
        return False
    if obj.visible_get(view_layer=view_layer):
        return True
    # "Show Shadow Spheres" off hides their collections in the viewport only: they still cast
    return not show_all and not obj.hide_get(view_layer=view_layer) and not obj.hide_viewport


@dataclass
class BlockerLayout:
    """The per-empty constants of a scene's casting blockers (what changes only with an edit, never with a
    transform): ``pick (S,)`` their positions in ``scene.objects``, ``count`` its length when read, display
    ``size (S,)``, ``opacity``, ``source``, ``names``, ``objects`` (for a render's evaluated matrices) and
    ``animated`` (one of them has animation data or drivers of its own: its constants may change per frame)."""

    pick: np.ndarray
    count: int
    size: np.ndarray
    opacity: np.ndarray
    source: np.ndarray
    names: np.ndarray
    objects: list
    animated: bool


def blocker_layout(scene, view_layer=None):
    """The :class:`BlockerLayout` of ``scene``'s enabled, casting blockers (one Python pass over the objects)."""
    view_layer = view_layer or bpy.context.view_layer
    show_all = bool(scene.shlight.show_spheres)
    in_layer = set(view_layer.objects.keys())
    every = scene.objects
    # (index, object) pairs in one pass: indexing the collection (``every[i]``) walks it from the start
    # each time (2.5 ms for 256 blockers among 338 objects)
    found = [(i, o) for i, o in enumerate(every) if o.type == "EMPTY" and o.shlight.kind == "BLOCKER"
             and o.shlight.blocker_enabled and _blocker_visible(o, view_layer, show_all, in_layer)]
    objs = [o for _, o in found]
    return BlockerLayout(np.array([i for i, _ in found], np.int64), len(every),
                         np.array([o.empty_display_size for o in objs], dtype=np.float64),
                         np.array([o.shlight.opacity for o in objs], dtype=np.float64),
                         np.array([o.shlight.proxy_source for o in objs], dtype=object),
                         np.array([o.name for o in objs], dtype=object), objs,
                         any(o.animation_data is not None for o in objs))


def blockers_of(layout, scene, depsgraph=None):
    """The :class:`BlockerSet` of ``layout`` at this frame: the matrices of every object of the scene in one
    ``foreach_get`` (a render's depsgraph: its evaluated copies'), the layout's constants."""
    n = len(layout.pick)
    if n == 0:
        z = np.zeros(0)
        return BlockerSet(np.zeros((0, 3)), z, z.copy(), np.zeros(0, object), np.zeros(0, object))
    every = scene.objects
    if depsgraph is not None and depsgraph.mode == "RENDER":
        mats = np.array([np.array(o.evaluated_get(depsgraph).matrix_world) for o in layout.objects],
                        dtype=np.float64)
    else:
        flat = np.empty(len(every) * 16, np.float32)
        every.foreach_get("matrix_world", flat)       # all objects in one read (column-major 4 x 4 each)
        mats = flat.reshape(-1, 4, 4).transpose(0, 2, 1)[layout.pick].astype(np.float64)       # (S, 4, 4)
    scale = np.linalg.norm(mats[:, :3, :3], axis=1).max(axis=1)  # column norms = axis scales
    return BlockerSet(mats[:, :3, 3].copy(), layout.size * scale, layout.opacity.copy(), layout.source.copy(),
                      layout.names.copy())


def read_blockers(scene, view_layer=None, depsgraph=None):
    """World-space sphere blockers of ``scene`` that are enabled and visible: a :class:`BlockerSet`.

    ``depsgraph``: a render's own depsgraph (``mode == 'RENDER'``) is evaluated apart from the objects'
    ``matrix_world`` (which follow the view layer's depsgraph): the matrices are then read from its
    evaluated copies. (The viewport's frame keeps the layout across frames: ``frame_cache``.)"""
    return blockers_of(blocker_layout(scene, view_layer), scene, depsgraph)


# -- reading the object ---------------------------------------------------------------------------
def _armature_modifier(obj):
    for mod in obj.modifiers:
        if mod.type == "ARMATURE" and mod.object is not None and mod.show_viewport:
            return mod
    return None


def _dominant_bones(obj, arm):
    """Per vertex of ``obj.data`` the index into ``names`` of its heaviest deform bone (-1 if none)."""
    deform = {b.name for b in arm.data.bones if b.use_deform}
    if not deform:
        raise InvalidGeometryError("armature %s has no deform bones: nothing to attach spheres to" % arm.name)
    groups = {vg.index: vg.name for vg in obj.vertex_groups if vg.name in deform}
    if not groups:
        raise InvalidGeometryError("%s has no vertex groups named after deform bones of %s"
                                   % (obj.name, arm.name))
    names = sorted(set(groups.values()))
    col = {gi: names.index(nm) for gi, nm in groups.items()}
    nv = len(obj.data.vertices)
    # one pass over the vertex-group memberships (Blender exposes no array access to them)
    vi, gi, wt = [], [], []
    for v in obj.data.vertices:
        for g in v.groups:
            if g.group in col:
                vi.append(v.index)
                gi.append(col[g.group])
                wt.append(g.weight)
    w = np.zeros((nv, len(names)))
    if vi:
        np.add.at(w, (np.array(vi), np.array(gi)), np.array(wt))
    label = np.where(w.max(axis=1) > 0, w.argmax(axis=1), -1)
    if not (label >= 0).any():
        raise InvalidGeometryError("no vertex of %s is weighted to a deform bone of %s" % (obj.name, arm.name))
    return label, names


class FitSpheresJob(Job):
    title = "Fitting spheres"

    def __init__(self, obj, count, seed):
        self.obj_name = obj.name
        self.count, self.seed = int(count), int(seed)
        self.notes = []
        mod = _armature_modifier(obj)
        self.armature_name = mod.object.name if mod else None
        if mod is not None:
            arrays = mesh_arrays_from_mesh(obj.data, matrix_to_numpy(obj.matrix_world), obj.name)
            self.vertex_bone, self.bone_names = _dominant_bones(obj, mod.object)
        else:
            arrays = evaluated_mesh_arrays(obj, bpy.context.evaluated_depsgraph_get(), "WORLD")
            self.vertex_bone, self.bone_names = None, None
        self.vertices, self.triangles = check_mesh(arrays.vertices, arrays.triangles, obj.name)
        n_vert = len(np.unique(self.triangles))
        if self.count > n_vert:
            raise InvalidGeometryError("%d spheres requested but %s has only %d vertices; use at most %d"
                                       % (self.count, obj.name, n_vert, n_vert))
        self.result = None

    def steps(self):
        self.status = "voxelising"
        yield 0.02
        solid = build_solid(self.vertices, self.triangles, seed=self.seed, what=self.obj_name)
        yield 0.1
        used = np.unique(self.triangles)
        pts = cover_points(solid, self.vertices[used], rng=np.random.default_rng(self.seed))
        if self.vertex_bone is None:
            self.status = "fitting %d spheres" % self.count
            fit = _in_thread(lambda tick: fit_sphere_set(
                solid, pts, self.count, seed=self.seed, progress=tick,
                surface_fn=surface_sampler(self.vertices, self.triangles)), 0.1, 0.95)
            c, r, _, _ = yield from fit
            bones = [None] * len(r)
        else:
            c, r, bones = [], [], []
            regions = self._regions(solid, pts, used)
            total = sum(k for _, _, k, _ in regions) or 1
            done = 0
            for name, region_pts, k, region_tris in regions:
                self.status = "bone %s: %d spheres" % (name, k)
                lo = 0.1 + 0.85 * done / total
                fit = _in_thread(lambda tick: fit_sphere_set(
                    solid, region_pts, k, seed=self.seed, max_teleports=6, progress=tick,
                    surface_fn=surface_sampler(self.vertices, region_tris)), lo, lo + 0.85 * k / total)
                cc, rr, _, _ = yield from fit
                c.append(cc)
                r.append(rr)
                bones += [name] * k
                done += k
                yield 0.1 + 0.85 * done / total
            c, r = np.concatenate(c), np.concatenate(r)
        self.status = "measuring"
        errors = grid_errors(solid, c, r)
        self.result = (c, r, bones, errors)
        yield 1.0

    def _regions(self, solid, pts, used):
        """``[(bone name, cover points (P, 3), sphere count, triangles (T, 3))]``: budget by region volume.

        Every sample and triangle belongs to the region of its nearest bone-weighted vertex.
        """
        vb = self.vertex_bone
        labelled = np.nonzero(vb >= 0)[0]
        labelled = labelled[np.isin(labelled, used)]
        vpos = self.vertices[labelled]
        point_bone = vb[labelled[nearest_index(pts, vpos)]]
        cell_bone = vb[labelled[nearest_index(solid.interior, vpos)]]
        vol = np.bincount(cell_bone, minlength=len(self.bone_names)).astype(float)
        order = np.argsort(-vol, kind="stable")
        keep = [int(b) for b in order if vol[b] > 0][:self.count]
        n_regions = len(np.nonzero(vol > 0)[0])
        if len(keep) < n_regions:
            # fewer spheres than regions: small regions join the kept region nearest to them
            kept_v = np.isin(vb[labelled], keep)
            kv = labelled[kept_v]
            point_bone = vb[kv[nearest_index(pts, self.vertices[kv])]]
            cell_bone = vb[kv[nearest_index(solid.interior, self.vertices[kv])]]
            vol = np.bincount(cell_bone, minlength=len(self.bone_names)).astype(float)
        share = vol[keep] / vol[keep].sum() * self.count
        k = np.maximum(1, np.floor(share).astype(int))
        while k.sum() > self.count:
            k[np.argmax(k)] -= 1
        rest = share - k
        while k.sum() < self.count:
            j = int(np.argmax(rest))
            k[j] += 1
            rest[j] -= 1.0
        tri_centres = self.vertices[self.triangles].mean(axis=1)
        tri_bone = vb[kv[nearest_index(tri_centres, self.vertices[kv])]] if len(keep) < n_regions else \
            vb[labelled[nearest_index(tri_centres, vpos)]]
        out = []
        for b, kb in zip(keep, k):
            p = pts[point_bone == b]
            kb = int(min(kb, len(p)))
            tris = self.triangles[tri_bone == b]
            if kb > 0 and len(tris):
                out.append((self.bone_names[b], p, kb, tris))
        return out

    def commit(self, context):
        if self.result is None:
            raise InvalidGeometryError("the sphere fit did not finish")
        obj = bpy.data.objects.get(self.obj_name)
        if obj is None:
            raise InvalidGeometryError("%s no longer exists" % self.obj_name)
        arm = bpy.data.objects.get(self.armature_name) if self.armature_name else None
        if self.armature_name and arm is None:
            raise InvalidGeometryError("armature %s no longer exists" % self.armature_name)
        c, r, bones, errors = self.result
        scene = context.scene
        remove_spheres(obj.name)
        coll = _ensure_collection(scene, obj.name)
        for i in range(len(r)):
            e = bpy.data.objects.new("%s_sphere_%03d" % (obj.name, i), None)
            e.empty_display_type = "SPHERE"
            e.empty_display_size = float(r[i])
            e.shlight.kind = "BLOCKER"
            e.shlight.opacity = 1.0
            e.shlight.blocker_enabled = True
            e.shlight.proxy_source = obj.name
            coll.objects.link(e)
            location = Matrix.Translation(tuple(float(x) for x in c[i]))
            if bones[i] is not None:
                bone = arm.data.bones[bones[i]]
                e.parent = arm
                e.parent_type = "BONE"
                e.parent_bone = bone.name
                tail = Matrix.Translation((0.0, bone.length, 0.0))
                e.matrix_parent_inverse = (arm.matrix_world @ bone.matrix_local @ tail).inverted()
            else:
                e.parent = obj
                e.matrix_parent_inverse = obj.matrix_world.inverted()
            e.matrix_basis = location
        report = {k: v for k, v in errors.items()}
        report.update(count=len(r), skinned=arm is not None)
        coll[REPORT_KEY] = report
        return ("%d spheres on %s: outside volume %.3f, uncovered %.4f, max protrusion %.3g (%s)"
                % (len(r), obj.name, errors["outside_volume"], errors["uncovered"],
                   errors["max_protrusion"], errors["solid_method"]))


def _in_thread(work, lo, hi, poll=0.01):
    """Generator running ``work(tick)`` (pure numpy, no bpy) in a worker thread, yielding progress in
    ``[lo, hi]`` from its ``tick()`` calls (one per Lloyd iteration); returns its result.

    Closing the generator (Esc, :func:`jobs.request_cancel`) makes the next ``tick`` raise, so the
    worker stops within one iteration and nothing is kept.
    """
    state = {"ticks": 0, "stop": False, "result": None, "error": None}

    def tick():
        state["ticks"] += 1
        if state["stop"]:
            raise CancelledError("sphere fit cancelled")

    def run():
        try:
            state["result"] = work(tick)
        except BaseException as exc:  # handed to the main thread below
            state["error"] = exc

    worker = threading.Thread(target=run, name="shlight-sphere-fit", daemon=True)
    worker.start()
    try:
        while worker.is_alive():
            worker.join(poll)
            yield lo + (hi - lo) * (1.0 - np.exp(-state["ticks"] / 40.0))
    finally:
        state["stop"] = True
    if state["error"] is not None:
        raise state["error"]
    return state["result"]


def _ensure_collection(scene, obj_name):
    roots = root_collections()
    root = roots[0] if roots else bpy.data.collections.new(ROOT_COLLECTION)
    root.name = ROOT_COLLECTION               # a legacy "SH Blockers" takes the new name
    if root.name not in scene.collection.children:
        scene.collection.children.link(root)
    name = collection_name(obj_name)
    coll = fit_collection(obj_name)
    if coll is None:
        coll = bpy.data.collections.new(name)
    coll.name = name
    if coll.name not in root.children:
        root.children.link(coll)
    return coll


def remove_spheres(obj_name):
    """Delete the sphere empties fitted to ``obj_name`` (its collection too); returns how many."""
    n = 0
    for o in [o for o in bpy.data.objects if o.type == "EMPTY" and o.shlight.kind == "BLOCKER"
              and o.shlight.proxy_source == obj_name]:
        bpy.data.objects.remove(o, do_unlink=True)
        n += 1
    coll = fit_collection(obj_name)
    if coll is not None:
        scene = bpy.context.scene
        for o in list(coll.objects):  # anything else the user put there is kept in the scene
            if len(o.users_collection) == 1:
                scene.collection.objects.link(o)
        bpy.data.collections.remove(coll)
    return n


def _source_of(obj):
    if obj is None:
        return None
    if obj.shlight.kind == "BLOCKER" and obj.shlight.proxy_source:
        return obj.shlight.proxy_source
    return obj.name


def set_spheres_shown(show):
    """Show or hide the Shadow Spheres' collections in the viewport (``Scene.shlight.show_spheres``'s update)."""
    for root in root_collections():
        for coll in [root] + list(root.children):
            coll.hide_viewport = not show


def _fit_target_problem(obj):
    """Why Fit Spheres cannot run on ``obj`` (a sentence), or None."""
    if obj is None:
        return "Make the mesh to fit spheres to the active object"
    if obj.type != "MESH":
        return "%s is not a mesh: Shadow Spheres are fitted to meshes" % obj.name
    if obj.shlight.kind != "NONE":
        return "%s is shlight's own empty: make the mesh to fit spheres to the active object" % obj.name
    return None


def _has_spheres(name):
    return any(o.type == "EMPTY" and o.shlight.kind == "BLOCKER" and o.shlight.proxy_source == name
               for o in bpy.data.objects)


class SHLIGHT_OT_fit_spheres(JobOperatorMixin, bpy.types.Operator):
    """Fit Shadow Spheres to the active mesh; on a character they follow its armature's bones"""
    bl_idname = "shlight.fit_spheres"
    bl_label = "Fit Shadow Spheres"

    count: IntProperty(name="Spheres", default=24, min=1, max=1024, description="Number of spheres")
    seed: IntProperty(name="Seed", default=0, min=0)

    @classmethod
    def poll(cls, context):
        problem = _fit_target_problem(getattr(context, "active_object", None))
        if problem:
            cls.poll_message_set(problem)
            return False
        return True

    def make_job(self, context):
        obj = context.active_object
        problem = _fit_target_problem(obj)
        if problem:
            raise InvalidGeometryError(problem)
        return FitSpheresJob(obj, self.count, self.seed)


class SHLIGHT_OT_clear_spheres(bpy.types.Operator):
    """Delete the Shadow Spheres of the active object (or of the active sphere's object)"""
    bl_idname = "shlight.clear_spheres"
    bl_label = "Clear Shadow Spheres"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        name = _source_of(getattr(context, "active_object", None))
        if name is None:
            cls.poll_message_set("No active object: select the object whose Shadow Spheres to delete")
            return False
        if not _has_spheres(name):
            cls.poll_message_set("%s has no Shadow Spheres" % name)
            return False
        return True

    def execute(self, context):
        name = _source_of(context.active_object)
        if name is None:
            self.report({"ERROR"}, "No active object")
            return {"CANCELLED"}
        n = remove_spheres(name)
        self.report({"INFO"}, "Removed %d Shadow Spheres of %s" % (n, name))
        return {"FINISHED"}


class SHLIGHT_OT_show_spheres(bpy.types.Operator):
    """Show or hide the Shadow Spheres in the viewport (hidden spheres still cast shadows)"""
    bl_idname = "shlight.show_spheres"
    bl_label = "Show Shadow Spheres"
    bl_options = {"REGISTER", "UNDO"}

    show: BoolProperty(name="Show", default=True)

    @classmethod
    def poll(cls, context):
        if not root_collections():
            cls.poll_message_set("There are no Shadow Spheres: fit some first (Fit Shadow Spheres)")
            return False
        return True

    def execute(self, context):
        context.scene.shlight.show_spheres = self.show
        set_spheres_shown(self.show)  # also when the setting already had this value
        return {"FINISHED"}


class SHLIGHT_PT_spheres(SubPanel, bpy.types.Panel):
    bl_idname = "SHLIGHT_PT_spheres"
    bl_label = "Shadow Spheres"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        scene = context.scene
        obj = context.active_object
        col = layout.column(align=True)
        col.prop(scene.shlight, "sphere_count")
        col.prop(scene.shlight, "sphere_seed")
        row = layout.row(align=True)
        op = row.operator("shlight.fit_spheres", icon="MESH_UVSPHERE", text="Fit")
        op.count, op.seed = scene.shlight.sphere_count, scene.shlight.sphere_seed
        row.operator("shlight.clear_spheres", icon="TRASH", text="Clear")
        layout.prop(scene.shlight, "show_spheres")
        if obj is not None and obj.shlight.kind == "BLOCKER":
            box = layout.box()
            box.label(text=obj.name, icon="SPHERE")
            box.prop(obj.shlight, "opacity")
            box.prop(obj.shlight, "blocker_enabled")
            box.label(text="Fitted to %s" % obj.shlight.proxy_source)
        name = _source_of(obj)
        coll = fit_collection(name) if name else None
        report = coll.get(REPORT_KEY) if coll is not None else None
        if report:
            box = layout.box()
            box.label(text="%d Spheres%s" % (report.get("count", 0), " (on Bones)" if report.get("skinned") else ""))
            box.label(text="Outside Volume: %.3f" % report.get("outside_volume", 0.0))
            box.label(text="Uncovered: %.2f %%" % (100.0 * report.get("uncovered", 0.0)))
            box.label(text="Protrusion: Mean %.3g, Max %.3g" % (report.get("mean_protrusion", 0.0),
                                                                report.get("max_protrusion", 0.0)))
            box.label(text="Interior: %s" % report.get("solid_method", "?"))


classes = (SHLIGHT_OT_fit_spheres, SHLIGHT_OT_clear_spheres, SHLIGHT_OT_show_spheres, SHLIGHT_PT_spheres)
