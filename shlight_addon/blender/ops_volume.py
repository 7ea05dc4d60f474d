"""SH volumes in Blender: ``shlight.add_volume``, ``shlight.bake_volume``, the "SH volumes" sub-panel and
the probe overlay (a POST_VIEW draw handler calling :func:`draw_probes`).

A volume is an empty with ``empty_display_type='CUBE'`` and ``Object.shlight.kind == 'VOLUME'``; its
box (display size 1, so ``[-1, 1]^3`` in object space) is mapped to the world by ``matrix_world``.
Probe data lives on the empty (see :mod:`.volume_storage`).
"""
import time
from datetime import datetime, timezone

import bpy
import numpy as np
from bpy.props import FloatProperty, IntProperty

from ..bake.probe_volume import (ProbeGrid, bake_probes_steps, check_matrix, check_resolution,
                                 probe_positions, resolution_from_spacing)
from ..bake.ray_engine import RayScene, embree_status
from ..errors import InvalidGeometryError, InvalidSettingsError, MissingDependencyError
from ..sh.basis import SQRT_4PI, check_order
from .jobs import Job, JobOperatorMixin
from .panel import SubPanel
from .scene_arrays import matrix_to_numpy, objects_with_role, static_caster_arrays
from .volume_storage import grid_status, is_volume, read_grid, volume_objects, write_grid


# -- add ----------------------------------------------------------------------------------------------

def world_bounds(objects, depsgraph):
    """``(lo (3,), hi (3,))`` of the evaluated bounding boxes of ``objects`` in world space, or None."""
    corners = []
    for obj in objects:  # one 8-corner box per object, not per vertex
        ob_eval = obj.evaluated_get(depsgraph)
        box = np.array([tuple(c) for c in ob_eval.bound_box], dtype=np.float64)
        m = matrix_to_numpy(ob_eval.matrix_world)
        corners.append(box @ m[:3, :3].T + m[:3, 3])
    if not corners:
        return None
    pts = np.concatenate(corners)
    if not np.all(np.isfinite(pts)):
        raise InvalidGeometryError("the objects to fit have NaN or infinite coordinates")
    return pts.min(axis=0), pts.max(axis=0)


def fit_box(lo, hi, margin):
    """Centre and half extents ``(3,)`` of a box around ``[lo, hi]`` grown by ``margin`` x the largest extent.

    Flat axes (a floor plane) get the margin as their half extent; a zero-size box raises.
    """
    ext = np.asarray(hi, float) - np.asarray(lo, float)
    size = float(ext.max())
    if not np.isfinite(size) or size <= 1e-6:
        raise InvalidGeometryError("the objects to fit have zero size (bounds %s to %s)"
                                   % (np.round(lo, 4).tolist(), np.round(hi, 4).tolist()))
    pad = max(float(margin), 1e-3) * size
    return (np.asarray(lo) + np.asarray(hi)) * 0.5, ext * 0.5 + pad


def _volume_fit_objects(context):
    """The meshes Add SH Volume fits its box to: the selected ones, or every visible Static mesh."""
    selected = [o for o in getattr(context, "selected_objects", None) or ()
                if o.type == "MESH" and o.shlight.kind == "NONE"]
    return selected or objects_with_role(context.scene, "STATIC", context.view_layer)


NOTHING_TO_FIT = "Nothing to fit the volume to: select meshes, or give the room's meshes the role Static"


class SHLIGHT_OT_add_volume(bpy.types.Operator):
    """Add an SH Volume (a box of visibility probes) fitted to the selected meshes, or to every Static mesh"""

    bl_idname = "shlight.add_volume"
    bl_label = "Add SH Volume"
    bl_options = {"REGISTER", "UNDO"}

    margin: FloatProperty(name="Margin", default=0.02, min=0.0, max=1.0, subtype="FACTOR",
                          description="Extra room around the bounds, as a fraction of their largest side")

    @classmethod
    def poll(cls, context):
        if getattr(context, "mode", "OBJECT") != "OBJECT":
            cls.poll_message_set("Switch to Object Mode to add an SH Volume")
            return False
        if not _volume_fit_objects(context):
            cls.poll_message_set(NOTHING_TO_FIT)
            return False
        return True

    def execute(self, context):
        objects = _volume_fit_objects(context)
        if not objects:
            self.report({"ERROR"}, NOTHING_TO_FIT)
            return {"CANCELLED"}
        try:
            lo, hi = world_bounds(objects, context.evaluated_depsgraph_get())
            centre, half = fit_box(lo, hi, self.margin)
        except InvalidGeometryError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        empty = bpy.data.objects.new("SH Volume", None)
        empty.empty_display_type = "CUBE"
        empty.empty_display_size = 1.0
        empty.location = centre.tolist()
        empty.scale = half.tolist()
        empty.shlight.kind = "VOLUME"
        empty.shlight.role = "IGNORE"
        context.collection.objects.link(empty)
        for obj in context.selected_objects:
            obj.select_set(False)
        empty.select_set(True)
        context.view_layer.objects.active = empty
        self.report({"INFO"}, "Added %s around %d object%s (%.2f x %.2f x %.2f m)"
                    % (empty.name, len(objects), "" if len(objects) == 1 else "s", *(2 * half)))
        return {"FINISHED"}


# -- bake ---------------------------------------------------------------------------------------------

def volume_resolution(empty, order=4):
    """Probes per axis of an SH Volume empty from its settings (explicit or from the spacing), checked for
    a bake at SH ``order``."""
    settings = empty.shlight
    if settings.volume_use_spacing:
        res = resolution_from_spacing(matrix_to_numpy(empty.matrix_world), settings.volume_spacing)
    else:
        res = np.array(tuple(settings.volume_resolution), dtype=np.int64)
    return check_resolution(res, order)


class VolumeBakeJob(Job):
    """Bake the probes of several volumes with one ray scene of the Static casters; writes only in commit."""

    title = "SH volume bake"

    def __init__(self, targets, vertices, triangles, seed=0):
        self.targets = targets  # list of dicts: name, matrix, resolution, order, rays
        self.vertices, self.triangles = vertices, triangles
        self.seed = seed
        self.results = []
        self.notes = []

    def steps(self):
        self.status = "building the ray scene"
        yield 0.0
        t0 = time.perf_counter()
        scene = RayScene(self.vertices, self.triangles)
        total = sum(int(np.prod(t["resolution"])) * t["rays"] for t in self.targets)
        done = 0
        results = []
        for n, target in enumerate(self.targets):
            self.status = "volume %d/%d: %s" % (n + 1, len(self.targets), target["name"])
            positions = probe_positions(target["matrix"], target["resolution"])
            work = int(np.prod(target["resolution"])) * target["rays"]
            gen = bake_probes_steps(scene, positions.reshape(-1, 3), target["order"], target["rays"], self.seed)
            try:
                while True:
                    try:
                        frac = next(gen)
                    except StopIteration as stop:
                        coeffs, valid, _ = stop.value
                        break
                    yield min(1.0, (done + frac * work) / total)
            finally:
                gen.close()  # on cancel: stop the worker chunks now
            done += work
            grid = ProbeGrid(target["matrix"], target["resolution"], target["order"], coeffs, valid,
                             name=target["name"])
            if valid.any():
                self.status = "volume %d/%d: fallback index" % (n + 1, len(self.targets))
                yield min(1.0, done / total)
                grid.nearest_valid()
            results.append((target, grid))
        self.seconds = time.perf_counter() - t0
        self.results = results  # only complete bakes reach commit

    def commit(self, context):
        stamp = datetime.now(timezone.utc).isoformat(timespec="seconds")
        written, probes, invalid = 0, 0, 0
        for target, grid in self.results:
            empty = bpy.data.objects.get(target["name"])
            if not is_volume(empty):
                self.notes.append(("WARNING", "%s was deleted during the bake; its probes were dropped"
                                   % target["name"]))
                continue
            valid = grid.valid
            write_grid(empty, grid, rays=int(target["rays"]), seed=int(self.seed), baked_at=stamp,
                       seconds=float(self.seconds))
            written += 1
            probes += valid.size
            invalid += int((~valid).sum())
            if not valid.any():
                self.notes.append(("WARNING", "every probe of %s is inside geometry: it has no effect"
                                   % empty.name))
        for area in (context.screen.areas if context.screen else ()):
            area.tag_redraw()
        return "Baked %d SH volume%s: %d probes (%d inside geometry) in %.1f s" % (
            written, "" if written == 1 else "s", probes, invalid, self.seconds)


class SHLIGHT_OT_bake_volume(JobOperatorMixin, bpy.types.Operator):
    """Bake SH visibility probes of the selected SH volumes (all of them when none is selected)"""

    bl_idname = "shlight.bake_volume"
    bl_label = "Bake SH Volumes"

    order: IntProperty(name="SH Order", default=4, min=2, max=6,
                       description="SH order (when not set, the scene's SH Order)")
    rays: IntProperty(name="Rays per Probe", default=256, min=16, max=4096,
                      description="Rays per probe (when not set, each volume's own Rays per Probe)")
    seed: IntProperty(name="Seed", default=0, min=0, description="Seed of the random rotation of the ray set")

    @classmethod
    def poll(cls, context):
        ok, message = embree_status()
        if not ok:
            cls.poll_message_set(message)
            return False
        if not volume_objects(context.scene):
            cls.poll_message_set("No SH Volume to bake: add one first (Add SH Volume)")
            return False
        return True

    def make_job(self, context):
        ok, message = embree_status()
        if not ok:
            raise MissingDependencyError(message)
        scene = context.scene
        volumes = [o for o in context.selected_objects if is_volume(o)] or volume_objects(scene)
        if not volumes:
            raise InvalidSettingsError("No SH volume to bake: add one with Add SH Volume first")
        targets = []
        for empty in volumes:
            matrix = matrix_to_numpy(empty.matrix_world)
            try:
                check_matrix(matrix)
            except InvalidGeometryError as exc:
                raise InvalidGeometryError("%s: %s" % (empty.name, exc)) from None
            order = self.order if self.properties.is_property_set("order") else scene.shlight.order
            rays = self.rays if self.properties.is_property_set("rays") else empty.shlight.volume_rays
            try:
                res = volume_resolution(empty, order)
            except InvalidSettingsError as exc:
                raise InvalidSettingsError("%s: %s" % (empty.name, exc)) from None
            targets.append({"name": empty.name, "matrix": matrix, "resolution": res,
                            "order": check_order(order), "rays": int(rays)})
        vertices, triangles, _, objects, skipped = static_caster_arrays(
            scene, context.evaluated_depsgraph_get(), context.view_layer)
        if len(triangles) == 0:
            raise InvalidGeometryError("No Static casters: give the room's meshes the role Static (Object > "
                                       "SH Light > Set Role) before baking volumes")
        job = VolumeBakeJob(targets, vertices, triangles, seed=self.seed)
        job.notes = [("WARNING", "%s skipped: %s" % (name, why)) for name, why in skipped]
        return job


# -- overlay ------------------------------------------------------------------------------------------

#: at most this many probes are drawn per volume (a regular stride thins bigger grids)
MAX_DRAWN_PROBES = 16384
#: colour of probes inside geometry
INVALID_COLOUR = (0.85, 0.1, 0.6)

_shader = None
_batches = {}   # object name -> (key, batch)
_handle = None


def _sphere_template(rings=5, segments=8):
    """Unit UV sphere: ``(vertices (V, 3), triangles (T, 3))``."""
    theta = np.linspace(0.0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    v = np.vstack([[0, 0, 1], ring, [0, 0, -1]])
    tris = []
    for s in range(segments):
        s1 = (s + 1) % segments
        tris.append((0, 1 + s, 1 + s1))
        last = 1 + (rings - 2) * segments
        tris.append((len(v) - 1, last + s1, last + s))
        for r in range(rings - 2):
            a, b = 1 + r * segments + s, 1 + r * segments + s1
            c, d = a + segments, b + segments
            tris += [(a, c, d), (a, d, b)]
    return v, np.array(tris, dtype=np.int64)


def probe_colours(grid):
    """``(P, 3)`` overlay colours: grey DC/sqrt(4 pi) (visible fraction of the sphere) or the invalid colour."""
    grey = np.clip(grid.coeffs[..., 0].reshape(-1) / SQRT_4PI, 0.0, 1.0)
    col = np.repeat(grey[:, None], 3, axis=1)
    col[~grid.valid.reshape(-1)] = INVALID_COLOUR
    return col


def probe_mesh(grid):
    """Overlay geometry of one grid: ``(positions (V, 3) f32, colours (V, 4) f32, triangles (T, 3) i32)``."""
    pos = grid.positions()
    col = probe_colours(grid).reshape(tuple(grid.resolution) + (3,))
    step = max(1, int(np.ceil((pos[..., 0].size / MAX_DRAWN_PROBES) ** (1.0 / 3.0))))
    pos = pos[::step, ::step, ::step].reshape(-1, 3)
    col = col[::step, ::step, ::step].reshape(-1, 3)
    spacing = 2.0 * np.linalg.norm(grid.matrix[:3, :3], axis=0) / (grid.resolution - 1) * step
    radius = 0.12 * float(spacing.min())
    sv, st = _sphere_template()
    shade = 0.8 + 0.2 * sv[:, 2]  # a little top light so the spheres read as spheres
    verts = (pos[:, None, :] + radius * sv[None]).reshape(-1, 3)
    cols = (col[:, None, :] * shade[None, :, None]).reshape(-1, 3)
    cols = np.hstack([cols, np.ones((len(cols), 1))])
    tris = (st[None] + (np.arange(len(pos)) * len(sv))[:, None, None]).reshape(-1, 3)
    return verts.astype(np.float32), cols.astype(np.float32), tris.astype(np.int32)


def _probe_shader():
    global _shader
    if _shader is None:
        import gpu
        info = gpu.types.GPUShaderCreateInfo()
        info.push_constant("MAT4", "viewProjectionMatrix")
        iface = gpu.types.GPUStageInterfaceInfo("shl_probe_iface")
        iface.smooth("VEC4", "colour")
        info.vertex_in(0, "VEC3", "pos")
        info.vertex_in(1, "VEC4", "col")
        info.vertex_out(iface)
        info.fragment_out(0, "VEC4", "fragColor")
        info.vertex_source("void main() { colour = col; gl_Position = viewProjectionMatrix * vec4(pos, 1.0); }")
        info.fragment_source("void main() { fragColor = colour; }")
        _shader = gpu.shader.create_from_info(info)
    return _shader


def _batch_for(empty, grid):
    from gpu_extras.batch import batch_for_shader
    data = empty.get("shl_volume")
    key = (str(data.get("baked_at", "")), tuple(grid.resolution), float(grid.coeffs.reshape(-1)[:64].sum()))
    cached = _batches.get(empty.name)
    if cached is not None and cached[0] == key:
        return cached[1]
    verts, cols, tris = probe_mesh(grid)
    batch = batch_for_shader(_probe_shader(), "TRIS", {"pos": verts, "col": cols}, indices=tris)
    _batches[empty.name] = (key, batch)
    return batch


def draw_probes(view_projection_matrix, scene=None):
    """Draw every baked volume's probes of ``scene`` into the bound framebuffer (depth-tested).

    view_projection_matrix: ``(4, 4)`` world-to-clip (``RegionView3D.perspective_matrix``; numpy or
    mathutils). Volumes are looked up by name each call; stale bakes are drawn too (where they were baked).
    """
    import gpu
    from mathutils import Matrix
    scene = scene or bpy.context.scene
    shader = _probe_shader()
    vp = Matrix(np.asarray(view_projection_matrix, dtype=np.float64).reshape(4, 4).tolist())
    gpu.state.depth_test_set("LESS_EQUAL")
    gpu.state.depth_mask_set(True)
    try:
        shader.bind()
        shader.uniform_float("viewProjectionMatrix", vp)
        names = set()
        for empty in volume_objects(scene):
            grid = read_grid(empty)
            if grid is None:
                continue
            names.add(empty.name)
            _batch_for(empty, grid).draw(shader)
        for name in [n for n in _batches if n not in names]:
            del _batches[name]
    finally:
        gpu.state.depth_mask_set(False)
        gpu.state.depth_test_set("NONE")


def _draw_callback():
    context = bpy.context
    scene = context.scene
    if scene is None or not scene.shlight.show_probes or context.region_data is None:
        return
    draw_probes(context.region_data.perspective_matrix, scene)


# -- panel --------------------------------------------------------------------------------------------

class SHLIGHT_PT_volumes(SubPanel, bpy.types.Panel):
    bl_idname = "SHLIGHT_PT_volumes"
    bl_label = "SH Volumes"

    def draw_header_preset(self, context):
        if is_volume(context.object):
            from .presets import SHLIGHT_PT_volume_presets
            SHLIGHT_PT_volume_presets.draw_panel_header(self.layout)

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        row = layout.row(align=True)
        row.operator("shlight.add_volume", icon="ADD", text="Add")
        row.operator("shlight.bake_volume", icon="LIGHTPROBE_VOLUME", text="Bake")
        layout.prop(context.scene.shlight, "show_probes")
        obj = context.object
        if not is_volume(obj):
            n = len(volume_objects(context.scene))
            layout.label(text="%d SH Volume%s in the scene" % (n, "" if n == 1 else "s"), icon="INFO")
            return
        s = obj.shlight
        col = layout.column(align=True)
        col.prop(s, "volume_use_spacing")
        if s.volume_use_spacing:
            col.prop(s, "volume_spacing")
        else:
            col.prop(s, "volume_resolution")
        col.prop(s, "volume_rays")
        ok, message = grid_status(obj, context.scene.shlight.order)
        layout.label(text=message, icon="CHECKMARK" if ok else "ERROR")


classes = (SHLIGHT_OT_add_volume, SHLIGHT_OT_bake_volume, SHLIGHT_PT_volumes)


def register_extra():
    global _handle
    if _handle is None:
        _handle = bpy.types.SpaceView3D.draw_handler_add(_draw_callback, (), "WINDOW", "POST_VIEW")


def unregister_extra():
    global _handle, _shader
    if _handle is not None:
        bpy.types.SpaceView3D.draw_handler_remove(_handle, "WINDOW")
        _handle = None
    _batches.clear()
    _shader = None
