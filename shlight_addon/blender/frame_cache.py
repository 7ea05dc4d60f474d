"""The viewport frame's scene-derived data, kept from frame to frame until an edit says it changed (issue 20).

Per frame the viewport then reads only transforms (the spheres' matrices in one ``foreach_get``, the lights'
matrices), uploads them and draws. What :class:`SceneCache` keeps, per scene and view layer:

* the lighting (``lighting_arrays.scene_lighting``) per SH order and light model, re-made when a light's matrix
  differs from the one it was made with (checked per frame, one read per light);
* the casting spheres' constants (``ops_spheres.blocker_layout``: which empties, their sizes, opacities, sources);
* each material's albedo (``lighting_arrays.material_albedo``);
* the receivers (originals; each frame their evaluated copies) and whether the scene can hold instances;
* the SH volumes' textures, re-made when a volume empty's matrix changed;
* which static receivers' cached batches the draw may use without re-reading their mesh (``static_unchanged``);
* the ``ShdScene`` and ``ShdCaps`` blocks (while the lighting report and the frame's settings are the same) and
  the ``ShdSpheres`` block (updated in place each frame);
* each receiver's draw slot (``receiver_items.Slot``: role, skinning verdict, albedo, its ``ShdObject`` block)
  and which skinned receivers' rest matrices were compared (``rest_checked``).

Invalidation: a ``depsgraph_update_post`` whose updates are all pure transforms of objects keeps everything (the
matrices are read per frame anyway); any other update (a light's energy, the world, a material, a property, an
object added, removed, hidden or edited) drops every scene's cache; ``frame_change_post`` drops the lighting and
the albedos where a light, the world or a material is animated (or a light is an instance), and the sphere
constants where a sphere has animation data of its own; file loads, undo and redo drop everything. Offscreen
renders do not use it (their frame is read from scratch).
"""
import bpy
import gpu
import numpy as np

from . import app_handlers, lighting_arrays, ops_spheres

_caches = {}
#: session_uids of objects whose geometry an edit changed, until the draw drops their kept batch (``take_edited``)
_edited = set()


def _animated(idb):
    return idb is not None and idb.animation_data is not None


def _tree_animated(idb):
    return _animated(idb) or (idb is not None and getattr(idb, "node_tree", None) is not None
                              and _animated(idb.node_tree))


class SceneCache:
    """The kept data of one scene and view layer (see the module's doc)."""

    def __init__(self, key):
        self.key = key
        self.lighting = {}            # (order, model) -> LightingReport
        self.lights = None            # [light objects] the lighting was made from, or None (re-read)
        self.light_matrices = None    # (L, 16) their matrices then
        self.lighting_animated = False
        self.layout = None            # ops_spheres.BlockerLayout
        self.albedos = {}             # material session_uid (or None) -> Albedo
        self.static = set()           # session_uids of receivers whose cached batch needs no re-read
        self.skin_verdicts = {}       # (session_uid, mode) -> gpu_skinning.skinning_problem of a receiver
        self.slots = {}               # session_uid -> receiver_items.Slot
        self.rest_checked = set()     # session_uids of skinned receivers whose rest pose was compared
        self._caps = (None, None)     # (LightingReport, {order: ShdCaps bytes})
        self.volume_objects = None    # the scene's SH Volume empties
        self._receivers = None        # the receivers' originals (draw.receivers of the first frame)
        self._instancing = None       # whether instances may exist (may_instance)
        self._receivers_animated = False
        self._volumes = {}            # order -> (their matrices, volume textures or None, warnings)
        self._ubos = {}               # name -> (LightingReport, key, GPUUniformBuf): kept_ubo / updated_ubo

    # ------------------------------------------------------------------------------------------ lighting
    def _light_state(self, depsgraph):
        lights, animated = [], _tree_animated(depsgraph.scene.world)
        for inst in depsgraph.object_instances:
            ob = inst.object
            if ob.type != "LIGHT":
                continue
            if inst.is_instance:
                animated = True        # an instanced light moves with its instancer: re-read every frame
                continue
            orig = ob.original
            lights.append(orig)
            animated = animated or _animated(orig) or _animated(orig.data)
        return lights, animated

    @staticmethod
    def _matrices(lights):
        return np.array([np.array(o.matrix_world, np.float32).ravel() for o in lights], np.float32).reshape(-1, 16)

    def scene_lighting(self, scene, depsgraph, order, model):
        """``lighting_arrays.scene_lighting(scene, depsgraph, order, model)``, kept while no light moved."""
        model = model or scene.shlight.light_model
        if self.lights is not None and self.lighting:
            try:
                same = np.array_equal(self._matrices(self.lights), self.light_matrices)
            except ReferenceError:     # a light was deleted (its update drops the cache; this is the guard)
                same = False
            if not same:
                self.lighting.clear()
        key = (int(order), model)
        lit = self.lighting.get(key)
        if lit is None:
            if not self.lighting:
                self.lights, self.lighting_animated = self._light_state(depsgraph)
                self.light_matrices = self._matrices(self.lights)
            lit = self.lighting[key] = lighting_arrays.scene_lighting(scene, depsgraph, order, model)
        return lit

    def caps_bytes(self, lit, order):
        """``shader_source.caps_array(lit.lighting, order)`` bytes, kept with the lighting report ``lit``."""
        from ..shading.shader_source import caps_array
        if self._caps[0] is not lit:
            self._caps = (lit, {})
        out = self._caps[1].get(int(order))
        if out is None:
            out = self._caps[1][int(order)] = caps_array(lit.lighting, order).tobytes()
        return out

    def kept_ubo(self, name, lit, key, make):
        """The uniform block ``name`` of ``make()`` (bytes), kept while it is asked for with the same lighting
        report ``lit`` (the same object: a re-made lighting is a new one) and ``key`` (a tuple of plain values)."""
        hit = self._ubos.get(name)
        if hit is None or hit[0] is not lit or hit[1] != key:
            hit = self._ubos[name] = (lit, key, gpu.types.GPUUniformBuf(make()))
        return hit[2]

    def updated_ubo(self, name, data):
        """The uniform block ``name`` kept from frame to frame, its contents replaced by ``data`` (bytes of one
        size; made on first use)."""
        hit = self._ubos.get(name)
        if hit is None:
            hit = self._ubos[name] = (None, None, gpu.types.GPUUniformBuf(data))
        else:
            hit[2].update(data)
        return hit[2]

    def volumes(self, scene, order, report, make):
        """``make(report)`` (the draw's volume textures of the scene's usable grids at ``order``), kept while
        the SH Volume empties keep their matrices (a moved volume is stale: re-checked); its warnings are
        repeated into ``report.warnings`` on every frame that uses the kept result."""
        from . import volume_storage
        if self.volume_objects is None:
            self.volume_objects = volume_storage.volume_objects(scene)
            self._volumes.clear()
        try:
            mats = self._matrices(self.volume_objects)
        except ReferenceError:
            self.volume_objects, mats = volume_storage.volume_objects(scene), None
        hit = self._volumes.get(int(order))
        if hit is not None and mats is not None and np.array_equal(hit[0], mats):
            report.warnings.extend(hit[2])
            return hit[1]
        first = len(report.warnings)
        tex = make(report)
        self._volumes[int(order)] = (self._matrices(self.volume_objects), tex, list(report.warnings[first:]))
        return tex

    # ------------------------------------------------------------------------------------------ spheres
    def blockers(self, scene, view_layer=None):
        """``ops_spheres.read_blockers(scene, view_layer)``: this frame's matrices, the kept constants."""
        if self.layout is None or self.layout.count != len(scene.objects):
            self.layout = ops_spheres.blocker_layout(scene, view_layer)
        return ops_spheres.blockers_of(self.layout, scene)

    # ------------------------------------------------------------------------------------------ receivers
    def receivers(self, depsgraph, find):
        """``find(depsgraph)`` (the draw's receivers: evaluated objects), their originals kept: later frames
        take each one's evaluated copy instead of walking every object instance of the depsgraph."""
        if self._receivers is not None:
            try:
                return [o.evaluated_get(depsgraph) for o in self._receivers]
            except ReferenceError:     # (deleted: its update drops the cache; this is the guard)
                self._receivers = None
        out = find(depsgraph)
        self._receivers = [ob.original for ob in out]
        self._receivers_animated = any(o.animation_data is not None for o in self._receivers)
        return out

    def may_instance(self, depsgraph):
        """Whether the depsgraph may hold instances (checked once: an object instancing a collection, faces or
        vertices, or with a modifier that can make instances (geometry nodes) keeps the per-frame walk)."""
        if self._instancing is None:
            self._instancing = any(inst.is_instance for inst in depsgraph.object_instances) or any(
                ob.instance_type != "NONE" or any(m.type == "NODES" for m in ob.modifiers)
                for ob in depsgraph.scene.objects)
        return self._instancing

    # ------------------------------------------------------------------------------------------ materials
    def albedo(self, material):
        """``lighting_arrays.material_albedo(material)``, kept per material unless it is animated."""
        uid = None if material is None else material.session_uid
        alb = self.albedos.get(uid)
        if alb is None:
            alb = lighting_arrays.material_albedo(material)
            if not _tree_animated(material):
                self.albedos[uid] = alb
        return alb

    # ------------------------------------------------------------------------------------------ receivers
    def static_unchanged(self, obj):
        """Whether the static receiver ``obj`` (original) was drawn from its cached batch since the last edit."""
        return obj.session_uid in self.static

    def note_static(self, obj):
        self.static.add(obj.session_uid)

    def frame_changed(self):
        if self.lighting_animated:
            self.lighting.clear()
        if self._receivers_animated:   # (a keyed visibility or role: the receivers are found again)
            self._receivers = None
            self.slots.clear()
        if self.layout is not None and self.layout.animated:
            self.layout = None


def material_animated(material):
    """Whether ``material`` (or its node tree) is animated: its albedo is read every frame."""
    return _tree_animated(material)


def for_scene(scene, view_layer=None):
    """The :class:`SceneCache` of ``scene`` and its view layer (made on first use)."""
    view_layer = view_layer or bpy.context.view_layer
    key = (scene.session_uid, view_layer.name, bool(scene.shlight.show_spheres))
    cache = _caches.get(key)
    if cache is None:
        if len(_caches) >= 8:
            _caches.clear()
        cache = _caches[key] = SceneCache(key)
    return cache


def clear_caches():
    _caches.clear()
    _edited.clear()


def only_transforms(updates):
    """Whether the depsgraph ``updates`` are all pure transforms of objects other than lights (nothing to drop)."""
    for u in updates:
        idb = u.id
        if not (isinstance(idb, bpy.types.Object) and u.is_updated_transform and not u.is_updated_geometry
                and not u.is_updated_shading):
            return False
        if idb.type == "LIGHT":
            return False
    return True


def take_edited(obj):
    """Whether the geometry of ``obj`` (original) was edited since the draw last asked (then forgotten): the draw
    module's kept batch of a static receiver is checked by topology only, which a vertex edit keeps."""
    if obj.session_uid in _edited:
        _edited.discard(obj.session_uid)
        return True
    return False


def _note_edits(updates):
    meshes = set()
    for u in updates:
        if not u.is_updated_geometry:
            continue
        if isinstance(u.id, bpy.types.Object):
            _edited.add(u.id.original.session_uid)
        elif isinstance(u.id, bpy.types.Mesh):
            meshes.add(u.id.original.session_uid)
    if meshes:                        # (at edit time only: every user of an edited mesh)
        _edited.update(o.session_uid for o in bpy.data.objects
                       if o.type == "MESH" and o.data is not None and o.data.session_uid in meshes)


@bpy.app.handlers.persistent
def shl_frame_cache_depsgraph_update(scene, depsgraph=None):
    if depsgraph is not None:
        _note_edits(depsgraph.updates)
    if _caches and (depsgraph is None or not only_transforms(depsgraph.updates)):
        _caches.clear()


@bpy.app.handlers.persistent
def shl_frame_cache_frame_change(scene, depsgraph=None):
    for cache in _caches.values():
        cache.frame_changed()


@bpy.app.handlers.persistent
def shl_frame_cache_reset(*_args):
    clear_caches()


_HANDLERS = (("depsgraph_update_post", shl_frame_cache_depsgraph_update),
             ("frame_change_post", shl_frame_cache_frame_change),
             ("load_post", shl_frame_cache_reset), ("undo_post", shl_frame_cache_reset),
             ("redo_post", shl_frame_cache_reset))

classes = ()


def register_extra():
    unregister_extra()
    app_handlers.add(_HANDLERS)


def unregister_extra():
    app_handlers.remove(_HANDLERS)
    clear_caches()
