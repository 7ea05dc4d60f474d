"""The draw of a frame: receivers drawn with the unified SH shader (depth pre-pass, then EQUAL-depth shading).

``draw_scene(depsgraph, view_matrix, projection_matrix, settings)`` draws into whatever framebuffer is
bound (an offscreen for renders and tests, the 3D viewport for the live view) and returns a
:class:`DrawReport`; ``offscreen.render_offscreen`` wraps it in a float offscreen and reads the pixels back.
Which spheres shade which pixels is ``DrawSettings.culling``: every sphere at every pixel, or the GPU tile
cull's lists (``gpu_cull``). The receivers' buffers come from ``receiver_cache``, the shaders from
``shader_variants``, the textures from ``gpu_resources``, the receivers' draw items (their ``ShdObject``
and bone blocks) from ``receiver_items``; the frame's shared blocks are packed here.

Static visibility per receiver role (docs/architecture.md, "Who shadows whom"): STATIC uses its PRT bake;
STATIC_MOVING its *self* bake (object space, mode SELF) rotated to world by the object's rotation in the
vertex shader (``SHRotation`` band matrices in ``ShdObject.rot``) times the probe volume sampled at the
pixel; DYNAMIC the volume only (times a self bake if it has one). No bake and no volume: V_s = 1.
Problems (missing bake, bake order below the scene order, stale or damaged volumes, vertex-count
changes, sheared matrices) are reported in ``DrawReport.warnings``; drawing goes on without that data.
"""
import atexit
import operator
from dataclasses import dataclass, field

import bpy
import gpu
import numpy as np

from ..errors import ShlightError
from ..shading import draw_blocks
from ..shading import shader_source as src
from ..shading import tile_cull
from ..shading.reference import SphereSet
from ..small_linalg import det3
from . import (frame_cache, gpu_cull, gpu_resources, gpu_skinning, instance_copies, lighting_arrays, receiver_cache,
               receiver_items, shader_variants)
from .receiver_items import Item, albedo_texture, frame_items, outside_view_all, self_rotation
from .instance_storage import read_instance_bake, read_refined_instance
from .ops_spheres import read_blockers
from .roles import resolved_role
from .scene_arrays import culls_back_faces, instance_receivers, matrix_to_numpy

_textures = {}   # the ShdTable blocks (blocker_table_ubo)


CULLING_MODES = ("NONE", "EXACT", "TILES")
_KIND = operator.attrgetter("kind")


@dataclass
class DrawSettings:
    """Shader choices: ``order`` 2..4, ``exp_method`` 'HDE'|'OL', ``display_mode`` 'SHADED'|'VISIBILITY'
    (or 'PLAIN': albedo x (ambient + n.l), no SH; the benchmark's baseline pass), ``light_model``
    'CAPS'|'SH' (``lighting_arrays.scene_lighting``), ``shadow_strength`` in [0, 1] (the picture mixed
    towards the unshadowed one: ``reference.shade(strength=)``); ``culling``: 'NONE' every sphere at every
    pixel (the picture of ``shading.reference``; renders); 'EXACT' the GPU tile lists with nothing folded: the
    same picture, each tile's sun loop testing only the spheres that may cover a sun from it and no sphere
    below every tangent plane of the tile; 'TILES' (the viewport) the GPU tile cull (``gpu_cull``): each pixel
    loops over its tile's list, spheres subtending less than ``theta_min`` from the whole tile folded into the
    tile's log. ``table_ubo``: frames whose spheres share one opacity read its blocker-table row from a
    uniform block (``ShdTable``) instead of the row-set texture (the same picture). ``unit_vs_variant``:
    receivers with no PRT bake that sample no volume are drawn by the variant without visibility attributes
    (V_s = 1; the same picture). ``skin_on_gpu``: receivers deformed by one Armature modifier alone are
    skinned on the GPU (``gpu_skinning``; False: read each frame like the others)."""

    order: int = 4
    exp_method: str = "HDE"
    display_mode: str = "SHADED"
    light_model: str = "CAPS"
    shadow_strength: float = 1.0
    culling: str = "NONE"
    theta_min: float = tile_cull.DEFAULT_THETA_MIN
    table_ubo: bool = True
    unit_vs_variant: bool = True
    skin_on_gpu: bool = True

    @classmethod
    def from_scene(cls, scene):
        s = scene.shlight
        return cls(int(s.order), s.exp_method, s.display_mode, s.light_model, float(s.shadow_strength),
                   skin_on_gpu=bool(s.skin_on_gpu))


@dataclass
class DrawReport:
    objects: int = 0
    spheres: int = 0
    #: draw calls of the shading pass (one per receiver)
    draws: int = 0
    warnings: list = field(default_factory=list)
    #: receivers left out because their bounds lie outside the view (culling 'EXACT' and 'TILES')
    off_screen: int = 0
    #: the frame's ``gpu_cull.TileCull`` (its lists stay readable until the next frame of that size), or None
    tile_lists: object = None
    #: shading draws made with the unit-V_s variant (``DrawSettings.unit_vs_variant``)
    unit_vs_draws: int = 0
    #: whether the blocker table came from the ``ShdTable`` block (``DrawSettings.table_ubo``, one opacity)
    table_block: bool = False


# ----------------------------------------------------------------------------------------------- blocker table

def blocker_table_ubo(order, distinct):
    """``ShdTable`` uniform block of the one opacity in ``distinct (1,)`` (cached with the textures)."""
    key = ("blocker_ubo", order, np.asarray(distinct, np.float32).tobytes())
    ubo = _textures.get(key)
    if ubo is None:
        for k in [k for k in _textures if k[0] == "blocker_ubo"]:
            del _textures[k]
        ubo = _textures[key] = gpu.types.GPUUniformBuf(draw_blocks.pack_table(order, distinct))
    return ubo


def blocker_table(order, opacities, use_ubo=True):
    """``(row-set texture, distinct opacities, ShdTable block or None)`` of a frame's sphere ``opacities``:
    the block when they are all one value and ``use_ubo`` (``DrawSettings.table_ubo``), which selects the
    ``table_ubo`` shader variant."""
    tex, distinct = gpu_resources.blocker_texture(order, opacities)
    return tex, distinct, (blocker_table_ubo(order, distinct) if use_ubo and len(distinct) == 1 else None)


# ----------------------------------------------------------------------------------------------- scene data

def receivers(depsgraph, view_layer=None):
    """Evaluated mesh objects that receive SH shading (role not IGNORE, not shlight's own empties)."""
    out = []
    for inst in depsgraph.object_instances:
        ob = inst.object
        if ob.type != "MESH" or inst.is_instance:
            continue
        orig = ob.original
        if orig.shlight.kind != "NONE" or resolved_role(orig) == "IGNORE":
            continue
        if not orig.visible_get(view_layer=view_layer or depsgraph.view_layer):
            continue
        out.append(ob)
    return out


def outside_view(ob, vp):
    """Whether the evaluated object's bounding box lies outside the view-projection ``vp``'s clip volume
    (``receiver_items.outside_view_all`` of one object)."""
    return bool(outside_view_all(np.array(ob.bound_box, np.float64), matrix_to_numpy(ob.matrix_world), vp)[0])


def scene_spheres(scene, depsgraph=None):
    """World-space sphere blockers: ``reference.SphereSet`` of ``ops_spheres.read_blockers`` (``depsgraph``: a
    render's own depsgraph)."""
    return SphereSet.from_blockers(read_blockers(scene, depsgraph=depsgraph))


# ----------------------------------------------------------------------------------------------- UBOs

def _scene_ubo(light, order, spheres_n, plain=False, strength=1.0):
    return gpu.types.GPUUniformBuf(_scene_array(light, order, spheres_n, plain, strength).tobytes())


def _scene_array(light, order, spheres_n, plain=False, strength=1.0):
    """``(rows, 4)`` float32 contents of the ``ShdScene`` block (``draw_blocks.pack_scene``)."""
    raw = bytearray(draw_blocks.pack_scene(light, order, spheres_n, plain, strength))
    return np.frombuffer(raw, np.float32).reshape(-1, 4)


def _object_ubo(albedo, use_tex, has_prt, receiver_id, rotation, order, use_volume=False, model=None):
    """``ShdObject`` block (``draw_blocks.pack_object``)."""
    return gpu.types.GPUUniformBuf(draw_blocks.pack_object(albedo, use_tex, has_prt, receiver_id, rotation,
                                                           use_volume, model))


def _albedo(orig, report):
    alb = lighting_arrays.material_albedo(orig.active_material)
    return alb.color, albedo_texture(alb, orig.name, report)


# ----------------------------------------------------------------------------------------------- drawing

def draw_scene(depsgraph, view_matrix, projection_matrix, settings=None, report=None, cache=None):
    """Draw all receivers into the bound framebuffer (colour + depth; caller clears). Returns DrawReport.

    view_matrix / projection_matrix: mathutils.Matrix or (4, 4) arrays (world -> view -> clip).
    cache: the viewport's ``frame_cache.SceneCache`` (lighting, sphere constants, albedos, static batches kept
    until an edit), or None (renders: everything read this frame).
    """
    scene = depsgraph.scene
    settings = settings or DrawSettings.from_scene(scene)
    report = report or DrawReport()
    order = int(settings.order)
    if settings.culling not in CULLING_MODES:
        raise ShlightError("unknown culling %r (one of %s)" % (settings.culling, ", ".join(CULLING_MODES)))
    tiled = settings.culling != "NONE"
    lit = (cache.scene_lighting(scene, depsgraph, order, settings.light_model) if cache is not None
           else lighting_arrays.scene_lighting(scene, depsgraph, order, settings.light_model))
    report.warnings.extend(lit.warnings)
    spheres = SphereSet.from_blockers(cache.blockers(scene)) if cache is not None else scene_spheres(scene, depsgraph)
    if len(spheres) > src.MAX_SPHERES:
        report.warnings.append("%d spheres: only the first %d cast" % (len(spheres), src.MAX_SPHERES))
    plain = settings.display_mode == "PLAIN"
    blockers = len(spheres) > 0 and not plain
    def make_volumes(rep):
        return gpu_resources.volume_textures(gpu_resources.scene_volume_grids(scene, order, rep), order)
    volumes = None if plain else (cache.volumes(scene, order, report, make_volumes) if cache is not None
                                  else make_volumes(report))
    caps = lit.lighting.cap_model and settings.display_mode == "SHADED"
    caps_bytes = None
    if caps:
        caps_bytes = cache.caps_bytes(lit, order) if cache is not None else src.caps_array(lit.lighting, order).tobytes()
    caps_ubo = None
    if caps:
        caps_ubo = (cache.kept_ubo("caps", lit, order, lambda: caps_bytes) if cache is not None
                    else gpu.types.GPUUniformBuf(caps_bytes))
    distinct, tbl_tex, table_ubo = np.ones(1, np.float32), None, None
    if blockers:
        tbl_tex, distinct, table_ubo = blocker_table(order, spheres.opacity, settings.table_ubo)
    report.table_block = table_ubo is not None
    objects = cache.receivers(depsgraph, receivers) if cache is not None else receivers(depsgraph)
    source_ids = {ob.original.name: float(i) for i, ob in enumerate(objects)}
    vp = np.asarray(projection_matrix, np.float64) @ np.asarray(view_matrix, np.float64)
    scene_args = (lit.lighting, order, min(len(spheres), src.MAX_SPHERES) if blockers else 0, plain,
                  float(settings.shadow_strength))
    scene_ubo = (cache.kept_ubo("scene", lit, scene_args[1:], lambda: _scene_array(*scene_args).tobytes())
                 if cache is not None else _scene_ubo(*scene_args))
    sph_bytes = draw_blocks.pack_spheres(spheres, source_ids, gpu_resources.opacity_rows(distinct, spheres.opacity))
    sph_ubo = cache.updated_ubo("spheres", sph_bytes) if cache is not None else gpu.types.GPUUniformBuf(sph_bytes)
    items = frame_items(objects, vp, tiled, order, report, volumes, settings, depsgraph, cache)
    if cache is None or cache.may_instance(depsgraph):   # (a scene without instancers skips the walk)
        _add_instance_items(depsgraph, order, report, volumes, len(objects), items, settings.unit_vs_variant)
    report.spheres = len(spheres)
    report.objects = len(items)
    kinds = sorted({it.kind for it in items})   # (rotate, unit V_s[, skinned]): self-baked receivers rotate their
    # PRT; receivers with neither a bake nor a volume sample skip the static visibility; GPU-skinned ones skin

    def variants(**kw):
        """``{(rotate, unit V_s[, skinned]): shader}`` of the variants this frame's receivers need."""
        out = _Variants(lambda k: shader_variants.get_shader(order, settings.exp_method, settings.display_mode,
                                                             rotate=k[0], unit_vs=k[1], skinned=len(k) > 2, **kw))
        for k in kinds:
            out[k]
        return out

    depth_variants = variants(blockers=False, depth_only=True)    # all compiled before any state or draw
    tiled = tiled and blockers
    shade_variants = variants(blockers=blockers, volume=volumes is not None, caps=caps,
                              table_ubo=table_ubo is not None, tiles=tiled)
    blend = gpu.state.blend_get()
    gpu.state.blend_set("NONE")           # opaque colours
    try:
        tile_lists = None
        draws = sorted(items, key=_KIND)      # one shader switch per kind
        if tiled and items:
            _vx, _vy, vw, vh = gpu.state.viewport_get()
            tile_lists = gpu_cull.tile_cull_for(vw, vh, order)
            tile_lists.run(draws, vp, scene_ubo, sph_ubo, caps_ubo, tbl_tex, float(settings.theta_min),
                           list_all=settings.culling == "EXACT")
        report.tile_lists = tile_lists
        gpu.state.depth_test_set("LESS_EQUAL")
        gpu.state.depth_mask_set(True)
        gpu.state.color_mask_set(False, False, False, False)
        receiver_items.draw_pass(draws, depth_variants, lambda sh: _bind_frame(sh, vp, scene_ubo, sph_ubo))
        gpu.state.color_mask_set(True, True, True, True)
        gpu.state.depth_mask_set(False)
        gpu.state.depth_test_set("EQUAL")

        def bind_shading(shader):
            _bind_frame(shader, vp, scene_ubo, sph_ubo)
            if table_ubo is not None:
                shader.uniform_block("shd_table", table_ubo)
            elif blockers:
                shader.uniform_sampler("shd_blocker_table", tbl_tex)
            if volumes is not None:
                volumes.bind(shader)
            if caps_ubo is not None:
                shader.uniform_block("shd_caps", caps_ubo)
            if tile_lists is not None:
                tile_lists.bind(shader)
        receiver_items.draw_pass(draws, shade_variants, bind_shading, gpu_resources.white())
        report.draws += len(draws)
        report.unit_vs_draws += sum(1 for it in draws if it.kind[1])
    finally:
        gpu.state.depth_test_set("NONE")
        gpu.state.depth_mask_set(False)
        gpu.state.color_mask_set(True, True, True, True)
        gpu_resources.set_facing(False, False)
        gpu.state.blend_set(blend)
    return report


def _add_instance_items(depsgraph, order, report, volumes, first_id, items, unit_vs_variant=True):
    """Append draw items for the mesh instances of the evaluated depsgraph (collection and geometry-nodes
    instances; ``scene_arrays.instance_receivers``). An instance with a PRT scene bake of its own place (made by
    the scene bake for Static instances and stored on its instancer, ``instance_storage``) is drawn with it, as
    a Static object is; any other instance (not Static, not baked, or moved since) has no per-place bake: it is
    lit by the SH volumes (when the scene has any) and the blockers, times its source's SELF bake rotated by the
    instance's matrix when the source has one (as Static-moving receivers are); a SCENE bake of the source
    belongs to the source's own place and is not used."""
    inst, left = instance_receivers(depsgraph)
    for name in sorted(set(left)):
        report.warnings.append("%s: geometry-nodes instances of geometry that is not an object are not drawn "
                               "(Realize Instances to draw them)" % name)
    made, moved = {}, set()
    for j, (orig, model, holder, key) in enumerate(inst):
        if orig.name not in made:
            ob = orig.evaluated_get(depsgraph)
            entry, batch = receiver_cache.mesh_entry(ob, orig, order, report, unit_vs=volumes is None,
                                                     unit_vs_variant=unit_vs_variant)
            made[orig.name] = (ob, entry, batch, _albedo(orig, report), culls_back_faces(orig))
        ob, entry, batch, (color, tex), cull_back = made[orig.name]
        if entry is None:
            continue
        holder_ob = bpy.data.objects.get(holder)
        static = holder_ob is not None and resolved_role(orig) == "STATIC"
        copy, bake_id = (read_refined_instance(holder_ob, key, order, len(ob.data.vertices), model) if static
                         else (None, ""))
        sides, why = (read_instance_bake(holder_ob, key, order, entry.topo[0], model)
                      if static and copy is None else (None, bake_id))
        rotation, use_volume = None, volumes is not None
        copy_drawn = copy is not None and instance_copies.copy_batch(orig, copy, order, (holder, key, bake_id), report)
        if copy_drawn:             # baked on a refined copy (large faces), as an object is: drawn with it
            batch, has_prt, use_volume = copy_drawn, True, False
        elif sides is not None:
            batch = receiver_cache.instance_batch(ob, orig, entry, (holder, key, why), sides, report)
            has_prt, use_volume = batch is not None, False
            batch = batch if batch is not None else made[orig.name][2]
        else:
            if why == "the instance moved since its bake":
                moved.add(holder)
            if entry.has_prt and entry.prt_mode == "SELF":
                rotation = self_rotation(model)
            has_prt = rotation is not None
        kind = (rotation is not None, unit_vs_variant and not has_prt and not use_volume)
        items.append(Item(batch, gpu_resources.gpu_matrix(model),
                          _object_ubo(color, tex is not None, has_prt, float(first_id + j), rotation, order, use_volume,
                                      model), tex, kind, bool(det3(model[:3, :3]) < 0.0), cull_back))
    for holder in sorted(moved):
        report.warnings.append("%s: instances moved since their PRT bake (bake the scene again)" % holder)


class _Variants(dict):
    """Shader variants by kind, made on first use."""

    def __init__(self, make):
        super().__init__()
        self.make = make

    def __missing__(self, key):
        value = self[key] = self.make(key)
        return value


def _bind_frame(shader, vp, scene_ubo, sph_ubo):
    """Bind ``shader`` with what every receiver of the frame shares: view-projection, scene and spheres."""
    shader.bind()
    shader.uniform_float("shd_view_projection", gpu_resources.gpu_matrix(vp))
    shader.uniform_block("shd_scene", scene_ubo)
    shader.uniform_block("shd_spheres", sph_ubo)


def clear_caches():
    """Drop every cached batch, texture, block and shader of the draw (after file load or add-on reload)."""
    _textures.clear()
    receiver_cache.clear_caches()
    instance_copies.clear_caches()
    frame_cache.clear_caches()
    gpu_skinning.clear_caches()
    gpu_resources.clear_caches()
    shader_variants.clear_caches()
    gpu_cull.clear_caches()


# GPU objects left in the caches when a bpy-module process ends are freed after Blender's GPU module is gone
# (a crash in Python's finalisation): drop them first
atexit.register(clear_caches)
