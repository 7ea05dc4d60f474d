"""THE draw module: receivers drawn with the unified SH shader (depth pre-pass, then EQUAL-depth shading).

``draw_scene(depsgraph, view_matrix, projection_matrix, settings)`` draws into whatever framebuffer is
bound (an offscreen for renders and tests, the 3D viewport for the live view) and returns a
:class:`DrawReport`. ``render_offscreen(...)`` wraps it in a float offscreen and reads the pixels back.

Caches (module level, keyed by object name + ``session_uid``):
* per receiver: topology-derived arrays (corner -> vertex indices, UVs, PRT coefficients per corner) and,
  for objects that do not deform, the GPU batch itself. Deforming objects (armature, modifiers, shape
  keys, role Dynamic) re-read positions and normals from the evaluated depsgraph every frame with
  ``foreach_get`` and get a new vertex buffer (Blender's Python API cannot refill a used static buffer);
  the topology arrays are rebuilt only when the triangle count or indices change.
* shaders per variant (order, exp method, display mode, blockers, volume); compile failures raise
  :class:`shading.shader_source.ShaderBuildError` with the GLSL log pointer.
* volume textures (``volume_gpu.VolumeTextures``) per set of baked grids (name, matrix, coefficient checksum).

Static visibility per receiver role (docs/architecture.md, "Who shadows whom"): STATIC uses its PRT bake;
STATIC_MOVING its *self* bake (object space, mode SELF) rotated to world by the object's rotation in the
vertex shader (``SHRotation`` band matrices in ``ShdObject.rot``) times the probe volume sampled at the
pixel; DYNAMIC the volume only (times a self bake if it has one). No bake and no volume: V_s = 1.
Problems (missing bake, bake order below the scene order, stale or damaged volumes, vertex-count
changes, sheared matrices) are reported in ``DrawReport.warnings``; drawing goes on without that data.
"""
from dataclasses import dataclass, field

import bpy
import gpu
import numpy as np

from ..errors import ShlightError
from ..sh.basis import SQRT_4PI
from ..shading import shader_source as src
from ..shading import tile_cull
from ..small_linalg import det3, inv3, inv4
from . import compat, frame_cache, gpu_cull, gpu_skinning, lighting_arrays
from .roles import resolved_role
from .scene_arrays import culls_back_faces, instance_receivers, matrix_to_numpy

#: roles whose receivers sample the probe volumes at the pixel (Static receivers use their PRT bake)
VOLUME_ROLES = ("STATIC_MOVING", "DYNAMIC")

_shaders = {}
_meshes = {}
#: ``ShdCaps`` UBOs of world-cell subsets, kept across frames while the frame's full caps block is unchanged
#: (the lighting of a played animation rarely changes): {"full": bytes or None, "ubos": {subset bytes: UBO}}
_caps_subsets = {"full": None, "ubos": {}}
_MAX_CAPS_SUBSETS = 512
_textures = {}


CULLING_MODES = ("NONE", "EXACT", "TILES")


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
    tile's log. With 'EXACT' or 'TILES' a frame plan passed to ``draw_scene`` is not used.
    ``skin_on_gpu``: receivers deformed by one Armature modifier alone are skinned on the GPU (``gpu_skinning``;
    False: read each frame like the others)."""

    order: int = 4
    exp_method: str = "HDE"
    display_mode: str = "SHADED"
    light_model: str = "CAPS"
    shadow_strength: float = 1.0
    culling: str = "NONE"
    theta_min: float = tile_cull.DEFAULT_THETA_MIN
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
    #: draw calls of the shading pass (one per receiver, or per draw group of a frame plan)
    draws: int = 0
    #: receivers shaded in screen space (``_resolve_gbuffer`` + ``_ResolveShade``: unit V_s, drawn from a frame plan)
    resolved: int = 0
    warnings: list = field(default_factory=list)
    #: receivers left out because their bounds lie outside the view (the tile-culled paths)
    off_screen: int = 0
    #: the frame's ``gpu_cull.TileCull`` (its lists stay readable until the next frame of that size), or None
    tile_lists: object = None


# ----------------------------------------------------------------------------------------------- shaders

def _vertex_format(vis=True):
    """Receiver vertex format: ``pos``, ``nor``, ``uv`` and (``vis``) the PRT slots ``vis0..3``."""
    fmt = gpu.types.GPUVertFormat()
    fmt.attr_add(id="pos", comp_type="F32", len=3, fetch_mode="FLOAT")
    fmt.attr_add(id="nor", comp_type="F32", len=3, fetch_mode="FLOAT")
    fmt.attr_add(id="uv", comp_type="F32", len=2, fetch_mode="FLOAT")
    for a in range(src.VERTEX_VIS_SLOTS if vis else 0):
        fmt.attr_add(id="vis%d" % a, comp_type="F32", len=4, fetch_mode="FLOAT")
    return fmt


def _declare_common(info, defs, order, volume=False, caps=False, table_ubo=False, vis=True, quad=False,
                    outputs=("frag_color",), skinned=False):
    """Resources shared by the shader variants; ``quad``: the screen rectangle of the resolve (one ``corner``
    attribute, ``shd_rect`` / ``shd_rect_z`` push constants) instead of the mesh attributes."""
    for name, value in defs.items():
        info.define(name, value)
    info.typedef_source(src.typedefs(order, volume, caps) + (src.table_typedef() if table_ubo else "")
                        + (src.group_typedef() if len(outputs) > 1 else "")
                        + (gpu_skinning.typedef() if skinned else ""))
    if skinned:                                       # SHD_SKINNED (issue 20): gpu_skinning's resources
        gpu_skinning.declare(info)
    if caps:
        info.uniform_buf(src.CAPS_UBO_SLOT, "ShdCaps", "shd_caps")
    if table_ubo:
        info.uniform_buf(src.TABLE_UBO_SLOT, "ShdTable", "shd_table")
    if not quad:
        info.push_constant("MAT4", "shd_view_projection")
        info.push_constant("MAT4", "shd_model")
    info.uniform_buf(0, "ShdScene", "shd_scene")
    info.uniform_buf(1, "ShdSpheres", "shd_spheres")
    info.uniform_buf(2, "ShdObject", "shd_object")
    if quad:
        _declare_quad(info)
    else:
        info.vertex_in(0, "VEC3", "pos")
        info.vertex_in(1, "VEC3", "nor")
        info.vertex_in(2, "VEC2", "uv")
        for a in range(src.VERTEX_VIS_SLOTS if vis else 0):
            info.vertex_in(3 + a, "VEC4", "vis%d" % a)
    for k, name in enumerate(outputs):
        info.fragment_out(k, "VEC4", name)


def _declare_quad(info):
    info.push_constant("VEC4", "shd_rect")
    info.push_constant("FLOAT", "shd_rect_z")
    info.vertex_in(0, "VEC2", "corner")


def _declare_gbuf(info, slots=(0, 1, 2)):
    for k in slots:
        info.sampler(src.GBUF_SAMPLER_SLOTS[k], "FLOAT_2D", "shd_gbuf%d" % k)


def get_shader(order, exp_method, display_mode, blockers, volume=False, depth_only=False, caps=False,
               rotate=False, table_ubo=False, unit_vs=False, stage="SHADE", tiles=False, skinned=False):
    """Compiled shader of one variant (cached). Raises ShaderBuildError with a plain message.

    ``caps``: the cap model of the distant light (``ShdCaps`` block, SHADED display only); ``rotate``: the
    vertex shader rotates self-baked (object-space) PRT to world (only receivers that need it use it).
    ``depth_only``: the pre-pass (the same vertex shader as the shading variant with this ``rotate``, so
    that the EQUAL depth test holds; empty fragment). ``table_ubo``: the blocker table's one opacity row
    comes from the ``ShdTable`` block instead of the row-set texture (frames whose spheres share one
    opacity, ``draw_scene``). ``unit_vs``: receivers without a PRT bake that sample no volume (V_s = 1;
    ``shader_source.defines``); its depth twin shares its vertex shader.
    ``stage`` (unit-V_s receivers, the screen-space resolve, ``shader_source`` GBUFFER_FRAGMENT): ``"GBUFFER"``
    the G-buffer pass (the unit-V_s vertex shader), ``"RESOLVE"`` the shading of one draw group's screen
    rectangle from the G-buffer (the same fragment code as the forward pass), ``"GROUP_DEPTH"`` /
    ``"COMPOSITE"`` the two full-screen steps around it (``_resolve_shader``). ``skinned``: the vertex shader
    skins the receiver (``SHD_SKINNED``, ``gpu_skinning``; forward passes only)."""
    if stage in ("GROUP_DEPTH", "COMPOSITE"):
        return _resolve_shader(stage)
    resolve = stage == "RESOLVE"
    if stage == "GBUFFER" or display_mode == "PLAIN":
        resolve = False
    if stage == "GBUFFER":
        blockers = volume = caps = table_ubo = False
        unit_vs, rotate = True, False
    if resolve:
        unit_vs, volume, rotate = True, False, False
    if display_mode == "PLAIN" or depth_only:
        blockers = volume = False
    caps = bool(caps) and display_mode == "SHADED" and not depth_only
    unit_vs = bool(unit_vs) and display_mode != "PLAIN"
    rotate = bool(rotate) and not unit_vs
    table_ubo = bool(table_ubo) and blockers and display_mode != "PLAIN"
    gbuffer = stage == "GBUFFER" and display_mode != "PLAIN"
    tiles = bool(tiles) and blockers and not (resolve or gbuffer or depth_only)
    skinned = bool(skinned) and stage == "SHADE"
    key = (order, exp_method, display_mode, blockers, volume, depth_only, caps, rotate, table_ubo, unit_vs,
           resolve, gbuffer, tiles) + (("skinned",) if skinned else ())
    if key in _shaders:
        return _shaders[key]
    defs = src.defines(order, exp_method, display_mode, blockers, volume, caps, rotate, table_ubo, unit_vs,
                       resolve, tiles)
    info = gpu.types.GPUShaderCreateInfo()
    _declare_common(info, defs, order, volume and not depth_only, caps, table_ubo, vis=not unit_vs, quad=resolve,
                    outputs=("shd_g0", "shd_g1", "shd_g2") if gbuffer else ("frag_color",), skinned=skinned)
    if resolve:
        _declare_gbuf(info)
        info.vertex_source(src.QUAD_VERTEX)
    else:
        iface = gpu.types.GPUStageInterfaceInfo("shd_iface_%d" % len(_shaders))
        iface.smooth("VEC3", "shd_world_pos")
        iface.smooth("VEC3", "shd_world_nor")
        iface.smooth("VEC2", "shd_uv")
        for a in range(0 if unit_vs else src.VERTEX_VIS_SLOTS):
            iface.smooth("VEC4", "shd_vis%d" % a)
        info.vertex_out(iface)
        info.vertex_source((gpu_skinning.vertex_source() if skinned else "") + src.vertex_source())
    if gbuffer:
        info.uniform_buf(src.GROUP_UBO_SLOT, "ShdGroup", "shd_group")   # (push constants are full: 2 MAT4)
        info.sampler(0, "FLOAT_2D", "shd_albedo_tex")
        info.fragment_source(src.GBUFFER_FRAGMENT)
    elif depth_only:
        info.fragment_source(src.DEPTH_FRAGMENT)
    else:
        if not resolve:
            info.sampler(0, "FLOAT_2D", "shd_albedo_tex")
        if blockers and display_mode != "PLAIN" and not table_ubo:
            info.sampler(1, "FLOAT_2D", "shd_blocker_table")
        if tiles:
            gpu_cull.declare_lists(info)
        if volume and display_mode != "PLAIN":
            from . import volume_gpu
            volume_gpu.add_to_create_info(info, src.VOLUME_SAMPLER_SLOT, src.VOLUME_UBO_SLOT, with_typedef=False)
        info.fragment_source(src.fragment_source(order, blockers, volume, display_mode))
    try:
        shader = gpu.shader.create_from_info(info)
    except Exception as exc:  # Blender raises a bare Exception; the GLSL log goes to stderr
        raise src.ShaderBuildError("SH shader (order %d, %s%s) failed to compile: %s (GLSL log on the console)"
                                   % (order, exp_method, ", depth" if depth_only else "", exc)) from exc
    _shaders[key] = shader
    return shader


def _resolve_shader(stage):
    """The resolve's full-screen steps (no SH): ``"GROUP_DEPTH"`` writes each G-buffer pixel's draw group as
    its depth, ``"COMPOSITE"`` copies the resolved colours with the surface depth (``shader_source``)."""
    key = ("resolve", stage)
    if key in _shaders:
        return _shaders[key]
    info = gpu.types.GPUShaderCreateInfo()
    _declare_quad(info)
    info.fragment_out(0, "VEC4", "frag_color")
    compat.shader_depth_write(info, "ANY")
    if stage == "GROUP_DEPTH":
        _declare_gbuf(info, (1,))
        info.sampler(src.CLUSTER_GROUP_SAMPLER_SLOT, "FLOAT_2D", "shd_cluster_group")
        info.fragment_source(src.GROUP_DEPTH_FRAGMENT)
    else:
        _declare_gbuf(info, (0, 1))
        info.sampler(src.RESOLVED_SAMPLER_SLOT, "FLOAT_2D", "shd_resolved")
        info.fragment_source(src.COMPOSITE_FRAGMENT)
    info.vertex_source(src.QUAD_VERTEX)
    try:
        shader = gpu.shader.create_from_info(info)
    except Exception as exc:
        raise src.ShaderBuildError("screen-space resolve shader (%s) failed to compile: %s (GLSL log on the "
                                   "console)" % (stage.lower(), exc)) from exc
    _shaders[key] = shader
    return shader


def _texture(key, data):
    tex = _textures.get(key)
    if tex is None:
        h, w = data.shape[:2]
        buf = gpu.types.Buffer("FLOAT", data.size, np.ascontiguousarray(data, np.float32).ravel())
        tex = gpu.types.GPUTexture((w, h), format="RGBA32F", data=buf)
        _textures[key] = tex
    return tex


def blocker_texture(order, opacities=(1.0,)):
    """``(texture, distinct (R,) float32)``: the blocker log table read by ``shl_blocker_zonal_row``, one
    row set per distinct value of ``opacities`` (clipped to [0, 1]; ``sh.glsl.blocker_table_texture``);
    a sphere's row is the position of its opacity in ``distinct`` (``opacity_rows``). The last four row
    sets stay cached (a scene's opacities rarely change; proxy nodes take their members' largest)."""
    from ..sh.glsl import blocker_table_texture
    distinct = np.unique(np.clip(np.asarray(opacities, np.float32).reshape(-1), 0.0, 1.0))
    if distinct.size == 0:
        distinct = np.ones(1, np.float32)
    key = ("blocker", order, distinct.tobytes())
    if key in _textures:                     # (the table is made only when it is not cached)
        return _textures[key], distinct
    for k in [k for k in _textures if k[0] == "blocker"][:-3]:
        del _textures[k]
    return _texture(key, blocker_table_texture(order, distinct)), distinct


#: frames whose spheres share one opacity read its table row from a uniform block (``SHD_TABLE_UBO``)
TABLE_UBO = True


def blocker_table_ubo(order, distinct):
    """``ShdTable`` uniform block of the one opacity in ``distinct (1,)`` (cached with the textures)."""
    from ..sh.glsl import blocker_table_texture
    key = ("blocker_ubo", order, np.asarray(distinct, np.float32).tobytes())
    ubo = _textures.get(key)
    if ubo is None:
        for k in [k for k in _textures if k[0] == "blocker_ubo"]:
            del _textures[k]
        data = blocker_table_texture(order, distinct)          # (1, n_alpha, 4): one vec4 per sample
        ubo = _textures[key] = gpu.types.GPUUniformBuf(np.ascontiguousarray(data, np.float32).tobytes())
    return ubo


def _blocker_table(order, opacities):
    """``(row-set texture, distinct opacities, ShdTable block or None)`` of a frame's sphere ``opacities``:
    the block when they are all one value (``TABLE_UBO``), which selects the ``table_ubo`` shader variant."""
    tex, distinct = blocker_texture(order, opacities)
    return tex, distinct, (blocker_table_ubo(order, distinct) if TABLE_UBO and len(distinct) == 1 else None)


def opacity_rows(distinct, opacities):
    """``(N,) float32`` row of each opacity in the row sets of ``blocker_texture`` (``distinct``)."""
    o = np.clip(np.asarray(opacities, np.float32).reshape(-1), 0.0, 1.0)
    if o.size == 0:
        return np.zeros(0, np.float32)
    return np.minimum(np.searchsorted(distinct, o), len(distinct) - 1).astype(np.float32)


def volume_textures(grids, order):
    """Cached ``volume_gpu.VolumeTextures`` of ``grids`` (list of ProbeGrid) at ``order``, or None if none usable."""
    from ..shading import volume_glsl
    from . import volume_gpu
    usable = volume_glsl.ordered_grids(grids)
    if not usable:
        return None
    key = ("volumes", order) + tuple((g.name, g.matrix.tobytes(), tuple(g.resolution),
                                      float(np.sum(g.coeffs, dtype=np.float64)), int(g.valid.sum()))
                                     for g in usable)
    tex = _textures.get(key)
    if tex is None:
        for k in [k for k in _textures if k[0] == "volumes"]:
            del _textures[k]  # one set at a time: a re-bake frees the old textures
        tex = volume_gpu.VolumeTextures(usable, order)
        _textures[key] = tex
    return tex


def scene_volume_grids(scene, order, report):
    """Usable probe grids of the scene (``volume_storage.scene_grids``); unusable volumes are reported."""
    from . import volume_storage
    grids = []
    for ob in volume_storage.volume_objects(scene):
        ok, msg = volume_storage.grid_status(ob, order)
        if ok:
            grid = volume_storage.read_grid(ob)
            if grid is not None and grid.valid.any():
                grids.append(grid)
            else:
                report.warnings.append("%s: every probe is inside geometry (volume ignored)" % ob.name)
        else:
            report.warnings.append("%s: %s (volume ignored)" % (ob.name, msg))
    return grids


def _white():
    return _texture(("white",), np.ones((1, 1, 4), np.float32))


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
    """Whether the evaluated object's bounding box lies outside the view-projection ``vp``'s clip volume: all
    eight corners beyond one clip plane (a plane in clip space is one in object space: exact, conservative)."""
    box = np.ones((8, 4))
    box[:, :3] = np.array(ob.bound_box, np.float64)
    clip = box @ (vp @ matrix_to_numpy(ob.matrix_world)).T
    w = clip[:, 3:4]
    return bool(np.any(np.all(clip[:, :3] > w, axis=0)) or np.any(np.all(clip[:, :3] < -w, axis=0)))


def _deforms(orig):
    if resolved_role(orig) == "DYNAMIC" or len(orig.modifiers) or orig.data.shape_keys is not None:
        return True
    return False


def scene_spheres(scene, depsgraph=None):
    """World-space sphere blockers: ``reference.SphereSet`` of ``ops_spheres.read_blockers`` (``depsgraph``: a
    render's own depsgraph)."""
    from ..shading.reference import SphereSet
    from .ops_spheres import read_blockers
    return SphereSet.from_blockers(read_blockers(scene, depsgraph=depsgraph))


def read_prt(orig, order, report, evaluated_vertices=None, mesh=None):
    """``(coeffs (V, 32) float32, meta, axes (V, 3))`` of an object's two-sided PRT bake: columns 0-15 the
    front hemisphere, 16-31 the back one (each zero padded), ``axes`` the object-space bake axes; coeffs None
    when missing or unusable (reported): no bake on a Static / Static-moving receiver, a one-sided bake of an
    older version, bake order below ``order``, damaged attributes, or ``evaluated_vertices`` (the drawn
    mesh's vertex count) differing from the bake's. ``mesh``: the mesh holding the bake (a refined copy,
    ``prt_refined.drawn_copy``; None: the object's own)."""
    from . import prt_storage
    refined = mesh is not None
    mesh = orig.data if mesh is None else mesh
    meta = prt_storage.read_meta(mesh)
    role = resolved_role(orig)
    if meta is None and getattr(orig.data, "shl_refined", None) is not None:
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
                 "vbo", "warnings", "groups", "groups_owner", "rep", "inv", "ibo", "planes", "rep_of", "uv_rep")
    # rep (U,) corner standing for each distinct (vertex, uv, normal) corner, inv (3T,) its distinct id
    # (the vbo holds U vertices; ibo / group index buffers index them: llvmpipe shades each once)
    # vbo: issue 8 per-cluster index batches share it; groups: {member clusters bytes: [GPUIndexBuf,
    # GPUBatch or None (static: cached with the vbo)]} for the cluster set ``groups_owner``


def _read_mesh(ob, orig, report, with_uv, full=True):
    """``viewport.DrawMesh`` of the evaluated object ``ob`` (one ``to_mesh``), or None when it has no
    faces or invalid coordinates (reported). ``full=False`` reads only the loop-triangle vertices
    (``corner_vert``; ``co`` is then an empty ``(V, 0)`` placeholder): enough to validate a cached
    static batch."""
    from .receiver_mesh import DrawMesh, read_draw_mesh
    from .prt_refined import drawn_copy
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
            r.uv = _read_uv(mesh, r.loops, r.loop_count)
        return r
    finally:
        if copy is None:
            ob.to_mesh_clear()


def _read_uv(mesh, loops, loop_count):
    """``(3T, 2)`` float32 active-UV of each corner (zeros without a UV map)."""
    uv_layer = mesh.uv_layers.active
    if uv_layer is None or len(uv_layer.uv) != loop_count:
        return np.zeros((len(loops), 2), np.float32)
    uv = np.empty(loop_count * 2, np.float32)
    uv_layer.uv.foreach_get("vector", uv)
    return uv.reshape(loop_count, 2)[loops]


def _uv_of(ob, read):
    """The corner UVs of ``read`` (a frame plan's DrawMesh carries none: one extra ``to_mesh`` then,
    only when the topology cache misses)."""
    if read.uv is not None:
        return read.uv
    from .prt_refined import drawn_copy
    copy = drawn_copy(ob.original)
    if copy is not None:
        return _read_uv(copy, read.loops, read.loop_count)
    mesh = ob.to_mesh()
    try:
        return _read_uv(mesh, read.loops, read.loop_count)
    finally:
        ob.to_mesh_clear()


def _mesh_entry(ob, orig, order, report, pre=None, unit_vs=False, trusted=False):
    """Cached per-object data; returns (entry, batch) with the batch valid for this frame.

    ``pre``: the frame plan's ``viewport.DrawMesh`` of this object (issue 8: the mesh was read once this
    frame, by the plan); without it the evaluated mesh is read here. ``unit_vs``: the receiver samples no
    volume this frame, so a deforming receiver without a PRT bake (whose vertex buffer is new every frame) is
    drawn by the unit-V_s variants only and its buffer leaves out the (zero) PRT slots. ``trusted``: the caller
    knows nothing was edited since this receiver's cached batch was last drawn (``frame_cache``): no re-read.
    """
    key = (orig.name, orig.session_uid)
    deforms = _deforms(orig)
    entry = _meshes.get(key)
    if trusted and pre is None and entry is not None and not deforms and entry.batch is not None \
            and entry.topo[3] == order:
        report.warnings.extend(entry.warnings)
        return entry, entry.batch
    if pre is None:
        # a cached static batch needs only the topology check (the corner vertices): read the rest
        # only when the batch must be rebuilt (always for deforming objects)
        read = _read_mesh(ob, orig, report, with_uv=entry is None, full=deforms or entry is None)
        if read is None:
            return None, None
    else:
        read = pre
    tri_v = read.corner_vert
    nt, nv = tri_v.size // 3, len(read.co)
    from . import prt_storage
    from .prt_refined import drawn_copy
    copy = drawn_copy(orig)
    meta = prt_storage.read_meta(orig.data if copy is None else copy) or {}
    # the mesh itself (an object given another mesh, Alt+D) and the bake (``bake_id``: two bakes within one second
    # share ``baked_at``) re-read the PRT
    topo = (nv, nt, int(np.sum(tri_v[::max(1, nt // 64)], dtype=np.int64)), order,
            str(meta.get("baked_at", "")), str(meta.get("bake_id", "")), int(meta.get("order", 0)),
            str(meta.get("mode", "")), orig.data.session_uid, None if copy is None else copy.session_uid)
    static_key = (topo, orig.data.session_uid, getattr(orig.data, "is_editmode", False))
    if entry is not None and entry.topo == topo and not deforms and entry.batch is not None \
            and entry.static_key == static_key:
        report.warnings.extend(entry.warnings)
        return entry, entry.batch
    if read.co.shape[1] != 3:                        # partial read (static cache check) missed: read all
        read = _read_mesh(ob, orig, report, with_uv=entry is None or entry.topo != topo)
        if read is None:
            return None, None
    if entry is None or entry.topo != topo:
        entry = _MeshEntry()
        entry.topo = topo
        entry.vbo = entry.batch = entry.static_key = None
        entry.corner_vert = tri_v.copy()
        entry.uv = np.ascontiguousarray(_uv_of(ob, read), np.float32)
        entry_report = DrawReport()
        prt, meta, axes = read_prt(orig, order, entry_report, nv, copy)
        entry.warnings = entry_report.warnings
        entry.has_prt = prt is not None
        entry.prt_mode = (meta or {}).get("mode", "SCENE")
        entry.vis = (corner_sides(prt, axes, read.co, tri_v) if prt is not None
                     else np.zeros((nt * 3, 4 * src.VERTEX_VIS_SLOTS), np.float32))
        entry.vis_slots = None
        entry.rep = entry.inv = entry.ibo = entry.rep_of = entry.uv_rep = None
        entry.groups, entry.groups_owner = {}, None
        entry.planes = None
        _meshes[key] = entry
    report.warnings.extend(entry.warnings)
    nrm = np.ascontiguousarray(read.corner_normals, np.float32)
    bits = nrm.view(np.int32)                   # exact comparison, as the merge keys (np.take: ~4x fancy indexing)
    if entry.rep is None or not np.array_equal(np.take(bits, entry.rep_of, axis=0), bits):
        _share_corners(entry, nrm)              # first frame, or merged corners' normals now differ
    rep = entry.rep
    vis = not (deforms and unit_vs and UNIT_VS_VARIANT and not entry.has_prt)
    vbo = gpu.types.GPUVertBuf(_vertex_format(vis), len(rep))
    vbo.attr_fill("pos", np.take(np.asarray(read.co, np.float32), np.take(tri_v, rep), axis=0))
    vbo.attr_fill("nor", np.take(nrm, rep, axis=0))
    vbo.attr_fill("uv", entry.uv_rep)
    for a in range(src.VERTEX_VIS_SLOTS if vis else 0):
        vbo.attr_fill("vis%d" % a, entry.vis_slots[a])
    batch = gpu.types.GPUBatch(type="TRIS", buf=vbo, elem=entry.ibo)
    if entry.vbo is not None and entry.groups:      # batches of the old vbo are stale; index buffers stay
        for g in entry.groups.values():
            g[1] = None
    entry.vbo = vbo
    entry.static_key = static_key
    entry.batch = None if deforms else batch
    return entry, batch


def _skinned_entry():
    """The ``_MeshEntry`` of a GPU-skinned receiver (``gpu_skinning``): no PRT, no plan, no cached batch here."""
    entry = _MeshEntry()
    entry.has_prt, entry.prt_mode, entry.warnings, entry.groups = False, "SCENE", [], {}
    entry.batch = entry.vbo = None
    return entry


def _share_corners(entry, corner_normals):
    """Merge the corners that carry the same vertex, UV and normal (``entry.rep`` / ``entry.inv``; exact
    float equality, so a merged vertex draws exactly what each corner did) and rebuild what indexes them:
    the PRT slots, the full index buffer and the per-group index buffers."""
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
    entry.vis_slots = [np.ascontiguousarray(vis[:, 4 * a:4 * a + 4]) for a in range(src.VERTEX_VIS_SLOTS)]
    entry.ibo = gpu.types.GPUIndexBuf(type="TRIS", seq=entry.inv.reshape(-1, 3))
    entry.groups = {}                            # group index buffers index the old vertices


def clear_caches():
    """Drop every cached batch, texture and shader (after file load or add-on reload)."""
    _meshes.clear()
    frame_cache.clear_caches()
    gpu_skinning.clear_caches()
    _instance_batches.clear()
    _textures.clear()
    _shaders.clear()
    _caps_subsets["full"] = None
    _caps_subsets["ubos"] = {}
    _resolve_textures.clear()
    _resolve_batches.clear()
    _group_ubos.clear()
    gpu_cull.clear_caches()


# ----------------------------------------------------------------------------------------------- UBOs

def _plain_sun(light):
    """(irradiance scale, unit direction (3,)) of the band-1 gradient of the distant lighting's luminance
    (``f_1(w) = g.w``): the 'sun' of the PLAIN baseline pass."""
    from ..sh.basis import eval_basis
    lum = np.asarray(light.distant_full, np.float64)[:, :3] @ np.array([0.2126, 0.7152, 0.0722])
    if lum.shape[0] < 4:
        return 0.0, np.array([0.0, 0.0, 1.0])
    g = eval_basis(np.eye(3), 2)[:, 1:4] @ lum[1:4]
    n = float(np.linalg.norm(g))
    return (np.pi * n, g / n) if n > 0 else (0.0, np.array([0.0, 0.0, 1.0]))


def _scene_ubo(light, order, spheres_n, plain=False, strength=1.0):
    return gpu.types.GPUUniformBuf(_scene_array(light, order, spheres_n, plain, strength).tobytes())


def _scene_array(light, order, spheres_n, plain=False, strength=1.0):
    """``(rows, 4)`` float32 std140 contents of the ``ShdScene`` block (shader_source.typedefs); ``light``
    rows = the SH part of the distant light (all of it for the ``plain`` baseline pass), ``light[0].w`` the
    shadow strength; ``open_light`` rows the same light, which ``_FrameUbos.scene`` leaves unfolded (the
    unshadowed picture of the strength)."""
    k = order * order
    arr = np.zeros((2 * k + 2 * src.MAX_POINT_LIGHTS + 3 * src.MAX_AREA_LIGHTS + 2, 4), np.float32)
    arr[:k, :3] = (light.distant_full if plain else light.distant)[:k]
    arr[k:2 * k, :3] = arr[:k, :3]
    arr[0, 3] = min(max(float(strength), 0.0), 1.0)
    pts = light.points[:src.MAX_POINT_LIGHTS]
    areas = light.areas[:src.MAX_AREA_LIGHTS]
    o = 2 * k
    for i, p in enumerate(pts):
        arr[o + i, :3] = p.position
        arr[o + i, 3] = p.radius
        arr[o + src.MAX_POINT_LIGHTS + i, :3] = p.power
    o += 2 * src.MAX_POINT_LIGHTS
    for i, a in enumerate(areas):
        arr[o + i, :3] = a.position
        arr[o + i, 3] = a.area
        arr[o + src.MAX_AREA_LIGHTS + i, :3] = a.normal
        arr[o + 2 * src.MAX_AREA_LIGHTS + i, :3] = a.power
    o += 3 * src.MAX_AREA_LIGHTS
    arr[o] = (spheres_n, len(pts), len(areas), spheres_n)   # w: the spheres the cap suns test (all)
    e, d = _plain_sun(light)
    arr[o + 1] = (e, d[0], d[1], d[2])
    return arr


def _spheres_ubo(spheres, source_ids, rows=None):
    """``ShdSpheres``: centre + radius; opacity, source id, opacity row (``opacity_rows``) per sphere."""
    arr = np.zeros((2 * src.MAX_SPHERES, 4), np.float32)
    n = min(len(spheres), src.MAX_SPHERES)
    arr[:n, :3] = spheres.centers[:n]
    arr[:n, 3] = spheres.radii[:n]
    arr[src.MAX_SPHERES:src.MAX_SPHERES + n, 0] = spheres.opacity[:n]
    arr[src.MAX_SPHERES:src.MAX_SPHERES + n, 1] = [source_ids.get(s, -1.0) for s in spheres.source[:n]]
    if rows is not None:
        arr[src.MAX_SPHERES:src.MAX_SPHERES + n, 2] = np.asarray(rows, np.float32)[:n]
    return gpu.types.GPUUniformBuf(arr.tobytes())


def _object_ubo(albedo, use_tex, has_prt, receiver_id, rotation, order, use_volume=False, model=None):
    """``ShdObject``: albedo, flags, the SH rotation blocks of a self bake, the normal matrix of ``model``."""
    arr = np.zeros((26, 4), np.float32)
    m3 = np.eye(3) if model is None else np.asarray(model, np.float64)[:3, :3]
    try:
        nmat = inv3(m3).T
    except np.linalg.LinAlgError:           # a zero scale: no usable normals, keep the shader finite
        nmat = np.eye(3)
    arr[23:26, :3] = nmat.T                  # columns (GLSL mat3(c0, c1, c2))
    arr[0, :3] = albedo
    arr[0, 3] = 1.0 if use_tex else 0.0
    arr[1] = (1.0 if has_prt else 0.0, 1.0 if use_volume else 0.0, receiver_id,
              1.0 if rotation is not None else 0.0)
    if rotation is not None:
        from ..sh.rotation import SHRotation
        rot = SHRotation(rotation, 4)
        flat = np.concatenate([rot.band_matrices[l].ravel() for l in range(1, 4)])
        arr[2:].reshape(-1)[:flat.size] = flat
    return gpu.types.GPUUniformBuf(arr.tobytes())


def _albedo(orig, report, cache=None):
    mat = orig.active_material
    alb = cache.albedo(mat) if cache is not None else lighting_arrays.material_albedo(mat)
    tex = None
    if alb.image is not None:
        try:
            tex = gpu.texture.from_image(alb.image)
        except Exception as exc:  # missing file, unsupported format
            report.warnings.append("%s: albedo image %s unusable (%s)" % (orig.name, alb.image.name, exc))
    return alb.color, tex


# ----------------------------------------------------------------------------------------------- drawing

def draw_scene(depsgraph, view_matrix, projection_matrix, settings=None, report=None, sphere_lists=None, cache=None):
    """Draw all receivers into the bound framebuffer (colour + depth; caller clears). Returns DrawReport.

    sphere_lists: optional ``viewport.FramePlan`` (issue 8): receivers it covers are shaded cluster by
    cluster, each with only its culled spheres (``_cluster_draws``). A plan whose cull was deferred
    (``prepare_frame(defer=True)``) is finished here once the screen-space resolve's G-buffer pass is queued,
    so the software rasteriser draws it while the cull runs.

    view_matrix / projection_matrix: mathutils.Matrix or (4, 4) arrays (world -> view -> clip).
    cache: the viewport's ``frame_cache.SceneCache`` (lighting, sphere constants, albedos, static batches kept
    until an edit), or None (renders: everything read this frame).
    """
    scene = depsgraph.scene
    settings = settings or DrawSettings.from_scene(scene)
    report = report or DrawReport()
    order = int(settings.order)
    from ..shading.reference import SphereSet
    plan = sphere_lists
    if settings.culling not in CULLING_MODES:
        raise ShlightError("unknown culling %r (one of %s)" % (settings.culling, ", ".join(CULLING_MODES)))
    tiled = settings.culling != "NONE"
    if tiled:
        plan = None                       # the GPU tile cull decides the lists
    if plan is not None and int(getattr(plan, "order", order)) != order:
        plan = None                       # planned (and folded) for another order: draw unculled
    lit = getattr(plan, "lighting_report", None) if plan is not None else None
    if lit is None:      # --- frame_cache (issue 20): the viewport keeps the lighting until an edit
        lit = (cache.scene_lighting(scene, depsgraph, order, settings.light_model) if cache is not None
               else lighting_arrays.scene_lighting(scene, depsgraph, order, settings.light_model))
    report.warnings.extend(lit.warnings)
    # the plan read the spheres and the lighting this frame already (one read of each per frame)
    spheres = (SphereSet.from_blockers(plan.spheres) if plan is not None else
               SphereSet.from_blockers(cache.blockers(scene)) if cache is not None else scene_spheres(scene, depsgraph))
    if len(spheres) > src.MAX_SPHERES:
        report.warnings.append("%d spheres: only the first %d cast" % (len(spheres), src.MAX_SPHERES))
    plain = settings.display_mode == "PLAIN"
    blockers = len(spheres) > 0 and not plain
    volumes = (None if plain else
               cache.volumes(scene, order, report, lambda rep: volume_textures(scene_volume_grids(scene, order, rep),
                                                                                order))
               if cache is not None else volume_textures(scene_volume_grids(scene, order, report), order))
    caps = lit.lighting.cap_model and settings.display_mode == "SHADED"
    caps_bytes = ((cache.caps_bytes(lit, order) if cache is not None else src.caps_array(lit.lighting, order).tobytes())
                  if caps else None)
    caps_ubo = gpu.types.GPUUniformBuf(caps_bytes) if caps else None
    # issue 8 + caps: draw groups whose pixels all face away from some world cells loop over the others only
    cell_view = _cell_view(lit.lighting, view_matrix, projection_matrix) if (caps and CELL_SUBSETS) else None
    distinct, tbl_tex, table_ubo = np.ones(1, np.float32), None, None
    if blockers:
        # the culling's proxy nodes take the largest of their members' opacities, so the spheres' own
        # opacities are every row the lists can need (the plan's cull may not have run yet)
        tbl_tex, distinct, table_ubo = _blocker_table(order, spheres.opacity)
    objects = cache.receivers(depsgraph, receivers) if cache is not None else receivers(depsgraph)   # (frame_cache)
    source_ids = {ob.original.name: float(i) for i, ob in enumerate(objects)}
    vp = np.asarray(projection_matrix, np.float64) @ np.asarray(view_matrix, np.float64)
    skip = set(_plan_off_screen(plan, vp))
    scene_ubo = _scene_ubo(lit.lighting, order, min(len(spheres), src.MAX_SPHERES) if blockers else 0, plain,
                           settings.shadow_strength)
    sph_ubo = _spheres_ubo(spheres, source_ids, opacity_rows(distinct, spheres.opacity))
    skin_on_gpu = settings.skin_on_gpu     # (the viewport passes Scene.shlight, which has it too)
    items = []          # (batch, model, object UBO, albedo texture, kind, mirrored, cull back)
    plans, entries = [], []   # per item: its viewport.ReceiverPlan (issue 8) or None, and its _MeshEntry
    indexed = list(enumerate(objects))
    two_part = TWO_PART_RESOLVE and SCREEN_RESOLVE and blockers and UNIT_VS_VARIANT and plan is not None
    if plan is not None and not two_part:
        plan.read_rest()                      # (a plan whose deforming receivers were not read yet)
    planned = plan.by_name(read=False) if plan is not None else {}
    # deforming receivers of the plan with neither a bake nor a volume (walkers) get their items (a new
    # vertex buffer each frame) and G-buffer draws after the receivers that do not deform have been culled
    # and their shading started (TWO_PART_RESOLVE): llvmpipe shades the floor meanwhile; so do the receivers
    # the plan has not read yet (``FramePlan.read_rest``: their reads wait until then too)
    unread = plan.reads_pending if plan is not None else False
    later = [(i, ob) for i, ob in indexed
             if (unread and ob.original.name not in planned)
             or _postponed(ob.original, planned.get(ob.original.name), volumes)] if two_part else []
    later_ids = {i for i, _ob in later}

    def read_later():
        """The plan's deforming receivers' reads, clusters and cull inputs, if they still wait."""
        if plan is not None and plan.reads_pending:
            plan.read_rest()
            planned.update(plan.by_name(read=False))
            skip.update(_plan_off_screen(plan, vp))

    def add_items(objs):
        """Append the items of ``objs`` (``[(receiver id, evaluated object)]``); returns their indices."""
        added = []
        for i, ob in objs:
            orig = ob.original
            if orig.name in skip:
                continue                           # outside the view frustum (the plan's bounds test)
            if tiled and outside_view(ob, vp):
                report.off_screen += 1             # not read or drawn; its spheres still cast
                continue
            rp = planned.get(orig.name)
            if rp is not None and rp.session_uid != orig.session_uid:
                rp = None
            use_volume = volumes is not None and resolved_role(orig) in VOLUME_ROLES
            # --- GPU skinning (issue 20): a receiver deformed by one Armature modifier draws its cached rest
            # batch, skinned by the vertex shader from this frame's bones; not read, not in the plan
            skin = (gpu_skinning.skinned(orig, mode=depsgraph.mode, verdicts=cache.skin_verdicts if cache is not None else None)[0]
                    if skin_on_gpu else None)
            if skin is not None:
                entry, batch, rp = _skinned_entry(), gpu_skinning.SkinnedBatch(skin, ob, depsgraph), None
            else:                                       # --- end GPU skinning
                if frame_cache.take_edited(orig):          # a geometry edit: the kept batch is stale
                    _meshes.pop((orig.name, orig.session_uid), None)
                trusted = cache is not None and cache.static_unchanged(orig)     # (frame_cache: no edit since)
                entry, batch = _mesh_entry(ob, orig, order, report, getattr(rp, "draw_mesh", None) if rp else None,
                                           unit_vs=not use_volume, trusted=trusted)
                if cache is not None and entry is not None and entry.batch is not None:
                    cache.note_static(orig)
            if entry is None:
                continue
            model = matrix_to_numpy(ob.matrix_world)
            rotation = None
            has_prt = entry.has_prt
            if has_prt and entry.prt_mode == "SELF":  # object-space bake: rotate it to world
                r3 = model[:3, :3] / np.maximum(np.linalg.norm(model[:3, :3], axis=0), 1e-30)[None]
                if det3(r3) > 0 and np.allclose(r3 @ r3.T, np.eye(3), atol=1e-4):
                    rotation = r3
                else:
                    has_prt = False
                    report.warnings.append("%s: shear or mirror in its matrix; its self PRT bake cannot be rotated "
                                           "(ignored)" % orig.name)
            color, tex = _albedo(orig, report, cache)
            cull_back = culls_back_faces(orig)
            kind = (rotation is not None, UNIT_VS_VARIANT and not has_prt and not use_volume)   # (rotate, unit V_s)
            kind = kind + (True,) if skin is not None else kind       # (rotate, unit V_s, skinned): SHD_SKINNED
            items.append((batch, model, _object_ubo(color, tex is not None, has_prt, float(i), rotation, order,
                                                    use_volume, model), tex, kind,
                          bool(det3(model[:3, :3]) < 0.0), cull_back))
            plans.append(rp if (blockers and _plan_covers(entry, rp)) else None)
            entries.append(entry)
            added.append(len(items) - 1)
        return added
    add_items([(i, ob) for i, ob in indexed if i not in later_ids])
    if cache is None or cache.may_instance(depsgraph):   # (frame_cache: a scene without instancers skips the walk)
        _add_instance_items(depsgraph, order, report, volumes, len(objects), items, plans, entries)
    report.spheres = len(spheres)
    kinds = sorted({it[4] for it in items} | ({(False, True)} if later else set()))  # (rotate, unit V_s):
    # self-baked receivers rotate their PRT; receivers with neither a bake nor a volume sample skip the static
    # visibility (the postponed ones: that kind)

    def variants(**kw):
        """``{(rotate, unit V_s): shader}`` of the variants this frame's receivers need (one a postponed
        receiver turns out to need is made when it is drawn)."""
        out = _Variants(lambda k: get_shader(order, settings.exp_method, settings.display_mode, rotate=k[0],
                                             unit_vs=k[1], skinned=len(k) > 2, **kw))
        for k in kinds:
            out[k]
        return out

    # unit-V_s receivers drawn from a plan are shaded in screen space, each pixel once (_resolve_gbuffer, _ResolveShade),
    # chosen by their cluster count (each cluster is one group depth; the groups come with the cull); the
    # others (and any past the 16-bit group depths) forward, sorted for one shader switch per kind
    resolved, budget = [], 0

    def resolve_of(ks):
        """Those of the items ``ks`` shaded in screen space (appended to ``resolved``)."""
        nonlocal budget
        out = []
        for k in ks:
            it, rp = items[k], plans[k]
            if (SCREEN_RESOLVE and rp is not None and it[4] == (False, True) and settings.display_mode != "PLAIN"
                    and np.any(np.diff(rp.clusters.triangle_offsets) > 0)
                    and budget + len(rp.clusters) <= src.MAX_RESOLVE_GROUPS):
                out.append(k)
                budget += len(rp.clusters)
        resolved.extend(out)
        return out
    resolve_of(range(len(items)))
    depth_variants = variants(blockers=False, depth_only=True)    # all compiled before any state or draw
    tiled = tiled and blockers
    shade_variants = variants(blockers=blockers, volume=volumes is not None, caps=caps,
                              table_ubo=table_ubo is not None, tiles=tiled)
    resolve_shaders = None
    if resolved or later:
        try:
            resolve_shaders = {stage: get_shader(order, settings.exp_method, settings.display_mode, blockers,
                                                 caps=caps, table_ubo=table_ubo is not None, unit_vs=True,
                                                 stage=stage)
                               for stage in ("GBUFFER", "RESOLVE", "GROUP_DEPTH", "COMPOSITE")}
        except src.ShaderBuildError as exc:      # the forward pass draws the same frame, only slower
            report.warnings.append("%s; shading triangle by triangle instead" % exc)
            resolved.clear()
            read_later()
            add_items(later)                     # (no part to overlap)
            later = []
    blend = gpu.state.blend_get()
    gpu.state.blend_set("NONE")           # opaque colours; the G-buffer's fourth channels are data, not alpha
    try:
        gbuffer = None
        if resolved:                      # queued first: llvmpipe rasterises it while the cull below runs
            gbuffer = _resolve_gbuffer([(items[k], plans[k], entries[k]) for k in resolved], vp,
                                       resolve_shaders["GBUFFER"])
        frame = dict(vp=vp, caps_ubo=caps_ubo, table_ubo=table_ubo, tbl_tex=tbl_tex, blockers=blockers)
        shading = _ResolveShade(gbuffer, frame, resolve_shaders) if gbuffer is not None else None
        cluster_draws = [None] * len(items)  # per item None or [(index batch or None, scene, spheres, caps ubo or
        frame_ubos = None                    # None, members)]
        # the resolved receivers that do not deform (a floor) first: their part of the deferred cull, their
        # groups' blocks, then their shading is queued and started, and llvmpipe shades them while the CPU
        # reads the postponed receivers' vertex buffers, draws their G-buffer, culls the others (walkers) and
        # makes their blocks
        early = ([k for k in resolved if plans[k].static] if (TWO_PART_RESOLVE and shading is not None and blockers)
                 else [])
        if len(early) == len(resolved) and not later:
            early = []                        # nothing to overlap: one part
        def make_groups(ks, names):
            """The plan's cull of ``names`` (None: all still waiting), then the draw groups of the items ``ks``."""
            nonlocal frame_ubos
            if plan is not None:
                plan.finish(names)                 # the deferred cull, if any
            if frame_ubos is None and plan is not None and blockers:
                # issue 8: the plan's lists index plan.draw_spheres (its spheres, then culling's merged proxies)
                frame_ubos = _FrameUBOs(lit.lighting, order, getattr(plan, "draw_spheres", plan.spheres),
                                        source_ids, distinct, caps_bytes, settings.shadow_strength)
            in_resolve = set(resolved)
            for k in ks:
                it, rp, entry = items[k], plans[k], entries[k]
                cluster_draws[k] = (_cluster_draws(entry, rp, frame_ubos, cell_view, it[6], batches=k not in in_resolve)
                                    if (rp is not None and frame_ubos) else None)
        if early:
            make_groups(early, [plans[k].name for k in early])
            shading.shade([(resolved.index(k), items[k], cluster_draws[k]) for k in early])
            _flush(gbuffer.tex)
        if later:                                  # the postponed receivers: items, then their G-buffer draws
            read_later()
            new = resolve_of(add_items(later))
            cluster_draws.extend([None] * (len(items) - len(cluster_draws)))
            if new:
                gbuffer = _resolve_gbuffer([(items[k], plans[k], entries[k]) for k in new], vp,
                                           resolve_shaders["GBUFFER"], gbuffer)
                shading = shading or _ResolveShade(gbuffer, frame, resolve_shaders)
        make_groups([k for k in range(len(items)) if k not in early], None)
        in_resolve = set(resolved)
        report.objects = len(items)
        tile_lists = None
        if tiled and items:
            vx, vy, vw, vh = gpu.state.viewport_get()
            tile_lists = gpu_cull.tile_cull_for(vw, vh, order)
            tile_lists.run(items, vp, scene_ubo, sph_ubo, caps_ubo, tbl_tex, float(settings.theta_min),
                           list_all=settings.culling == "EXACT")
        report.tile_lists = tile_lists
        draws = sorted(((items[k], cluster_draws[k]) for k in range(len(items)) if k not in in_resolve),
                       key=lambda d: d[0][4])
        gpu.state.depth_test_set("LESS_EQUAL")
        gpu.state.depth_mask_set(True)
        gpu.state.color_mask_set(False, False, False, False)
        current = None
        # (the resolved receivers' depth comes with their composite, which writes it: no pre-pass for them)
        for (batch, model, obj_ubo, tex, rot, mirrored, cull), _cd in draws:
            _set_facing(mirrored, cull)
            if depth_variants[rot] is not current:
                current = depth_shader = depth_variants[rot]
                _bind_frame(depth_shader, vp, scene_ubo, sph_ubo)
            depth_shader.uniform_float("shd_model", _mat(model))
            depth_shader.uniform_block("shd_object", obj_ubo)
            batch.draw(depth_shader)
        gpu.state.color_mask_set(True, True, True, True)
        gpu.state.depth_mask_set(False)
        gpu.state.depth_test_set("EQUAL")
        current = None
        for (batch, model, obj_ubo, tex, rot, mirrored, cull), cdraws in draws:
            _set_facing(mirrored, cull)
            if shade_variants[rot] is not current:
                current = shader = shade_variants[rot]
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
            shader.uniform_float("shd_model", _mat(model))
            shader.uniform_block("shd_object", obj_ubo)
            shader.uniform_sampler("shd_albedo_tex", tex if tex is not None else _white())
            if cdraws is None:
                batch.draw(shader)
                report.draws += 1
                continue
            bound = (None, None, caps_ubo)
            for cbatch, c_scene_ubo, c_sph_ubo, c_caps_ubo, _m in cdraws:  # issue 8: one draw per group
                if c_scene_ubo is not bound[0]:
                    shader.uniform_block("shd_scene", c_scene_ubo)
                if c_sph_ubo is not bound[1]:
                    shader.uniform_block("shd_spheres", c_sph_ubo)
                c_caps_ubo = c_caps_ubo if c_caps_ubo is not None else caps_ubo
                if c_caps_ubo is not bound[2]:
                    shader.uniform_block("shd_caps", c_caps_ubo)
                bound = (c_scene_ubo, c_sph_ubo, c_caps_ubo)
                cbatch.draw(shader)
                report.draws += 1
            shader.uniform_block("shd_scene", scene_ubo)
            shader.uniform_block("shd_spheres", sph_ubo)
            if bound[2] is not caps_ubo:
                shader.uniform_block("shd_caps", caps_ubo)
        if shading is not None:
            shading.shade([(i, items[k], cluster_draws[k]) for i, k in enumerate(resolved) if k not in early])
            shading.composite()
            report.draws += shading.draws
            report.resolved = len(resolved)
    finally:
        gpu.state.depth_test_set("NONE")
        gpu.state.depth_mask_set(False)
        gpu.state.color_mask_set(True, True, True, True)
        _set_facing(False, False)
        gpu.state.blend_set(blend)
    return report


def _add_instance_items(depsgraph, order, report, volumes, first_id, items, plans, entries):
    """Append draw items for the mesh instances of the evaluated depsgraph (collection and geometry-nodes
    instances; ``scene_arrays.instance_receivers``). An instance with a PRT scene bake of its own place (made by
    the scene bake for Static instances and stored on its instancer, ``instance_storage``) is drawn with it, as
    a Static object is; any other instance (not Static, not baked, or moved since) has no per-place bake: it is
    lit by the SH volumes (when the scene has any) and the blockers, times its source's SELF bake rotated by the
    instance's matrix when the source has one (as Static-moving receivers are); a SCENE bake of the source
    belongs to the source's own place and is not used. Drawn forward (no frame plan covers them)."""
    from .instance_storage import read_instance_bake
    inst, left = instance_receivers(depsgraph)
    for name in sorted(set(left)):
        report.warnings.append("%s: geometry-nodes instances of geometry that is not an object are not drawn "
                               "(Realize Instances to draw them)" % name)
    made, moved = {}, set()
    for j, (orig, model, holder, key) in enumerate(inst):
        if orig.name not in made:
            ob = orig.evaluated_get(depsgraph)
            entry, batch = _mesh_entry(ob, orig, order, report, None, unit_vs=volumes is None)
            made[orig.name] = (ob, entry, batch, _albedo(orig, report), culls_back_faces(orig))
        ob, entry, batch, (color, tex), cull_back = made[orig.name]
        if entry is None:
            continue
        holder_ob = bpy.data.objects.get(holder)
        sides, why = (read_instance_bake(holder_ob, key, order, entry.topo[0], model)
                       if holder_ob is not None and resolved_role(orig) == "STATIC" else (None, ""))
        rotation, use_volume = None, volumes is not None
        if sides is not None:
            batch = _instance_batch(ob, orig, entry, (holder, key, why), sides, report)
            has_prt, use_volume = batch is not None, False
            batch = batch if batch is not None else made[orig.name][2]
        else:
            if why == "the instance moved since its bake":
                moved.add(holder)
            if entry.has_prt and entry.prt_mode == "SELF":
                r3 = model[:3, :3] / np.maximum(np.linalg.norm(model[:3, :3], axis=0), 1e-30)[None]
                if det3(r3) > 0 and np.allclose(r3 @ r3.T, np.eye(3), atol=1e-4):
                    rotation = r3
            has_prt = rotation is not None
        kind = (rotation is not None, UNIT_VS_VARIANT and not has_prt and not use_volume)
        items.append((batch, model, _object_ubo(color, tex is not None, has_prt, float(first_id + j), rotation, order,
                                                use_volume, model), tex, kind,
                      bool(det3(model[:3, :3]) < 0.0), cull_back))
        plans.append(None)
        entries.append(entry)
    for holder in sorted(moved):
        report.warnings.append("%s: instances moved since their PRT bake (bake the scene again)" % holder)


_instance_batches = {}   # (instancer, key, bake id, source topology) -> GPUBatch with the instance's own PRT


def _instance_batch(ob, orig, entry, ident, sides, report):
    """The batch of one baked instance: the source's geometry (its entry's merged corners and index buffer)
    with the instance's two-sided PRT (``sides`` = front, back, axes) in the visibility slots, each corner's
    halves ordered by its triangle's winding (:func:`corner_sides`); cached per instance bake and source
    topology."""
    ck = ident + (entry.topo,)
    batch = _instance_batches.get(ck)
    if batch is not None:
        return batch
    read = _read_mesh(ob, orig, report, with_uv=False)
    front, back, axes = sides
    if read is None or len(read.co) != front.shape[0] or entry.rep is None:
        return None
    k = min(front.shape[1], 16)
    vis32 = np.zeros((front.shape[0], 32), np.float32)
    vis32[:, :k] = front[:, :k]
    vis32[:, 16:16 + k] = back[:, :k]
    tri_v = entry.corner_vert
    vis = np.take(corner_sides(vis32, axes, read.co, tri_v), entry.rep, axis=0)
    vbo = gpu.types.GPUVertBuf(_vertex_format(True), len(entry.rep))
    vbo.attr_fill("pos", np.take(np.asarray(read.co, np.float32), np.take(tri_v, entry.rep), axis=0))
    vbo.attr_fill("nor", np.take(np.ascontiguousarray(read.corner_normals, np.float32), entry.rep, axis=0))
    vbo.attr_fill("uv", entry.uv_rep)
    for a in range(src.VERTEX_VIS_SLOTS):
        vbo.attr_fill("vis%d" % a, np.ascontiguousarray(vis[:, 4 * a:4 * a + 4]))
    batch = gpu.types.GPUBatch(type="TRIS", buf=vbo, elem=entry.ibo)
    if not _deforms(orig):
        if len(_instance_batches) > 4096:
            _instance_batches.clear()
        _instance_batches[ck] = batch
    return batch


class _Variants(dict):
    """Shader variants by kind, made on first use."""

    def __init__(self, make):
        super().__init__()
        self.make = make

    def __missing__(self, key):
        value = self[key] = self.make(key)
        return value


def _postponed(orig, rp, volumes):
    """Whether ``draw_scene`` makes the item of ``orig`` (planned as ``rp``) after the static receivers'
    shading has started: a deforming receiver of the plan with no PRT bake and no volume sampling (a walker,
    drawn by the unit-V_s variants, its vertex buffer new each frame)."""
    if rp is None or getattr(rp, "static", True) or rp.session_uid != orig.session_uid:
        return False
    if volumes is not None and resolved_role(orig) in VOLUME_ROLES:
        return False
    from . import prt_storage
    return not (prt_storage.read_meta(orig.data) or getattr(orig.data, "shl_refined", None) is not None)


def _plan_off_screen(plan, vp):
    """The receivers ``plan`` left out as off screen (``viewport.FramePlan.off_screen``), when the plan was made
    for this view-projection ``vp`` (else none: a plan made for another view must not hide what this one
    sees)."""
    if plan is None or not getattr(plan, "off_screen", None) or getattr(plan, "view_projection", None) is None:
        return frozenset()
    return plan.off_screen if np.array_equal(vp, plan.view_projection) else frozenset()


#: unit-V_s receivers drawn from a frame plan are shaded once per pixel in screen space (``_ResolveShade``;
#: the same image as the forward pass; tests turn it off to compare)
SCREEN_RESOLVE = True
#: the resolved receivers that do not deform are culled and shaded first, while the CPU culls the others
#: (``_ResolveShade`` in two parts; the same image; tests turn it off to compare)
TWO_PART_RESOLVE = True
_resolve_textures = {}      # (width, height) -> _ResolveTextures (a few sizes: several 3D views)
_MAX_RESOLVE_SIZES = 4
_BOX = np.array([[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0) for sz in (-1.0, 1.0)])


class _ResolveTextures:
    """The screen-space resolve's targets at one size: the G-buffer (``gbuf`` three RGBA32F: position + depth,
    normal + cluster index, albedo; ``gbuf_depth``) and the resolved colours (``color``) with the group depth
    (``group_depth``). Textures are shared between GPU contexts; the framebuffers are made per frame."""

    def __init__(self, width, height):
        size = (int(width), int(height))
        self.gbuf = [gpu.types.GPUTexture(size, format="RGBA32F") for _ in range(3)]
        self.gbuf_depth = gpu.types.GPUTexture(size, format="DEPTH_COMPONENT32F")
        self.color = gpu.types.GPUTexture(size, format="RGBA32F")
        self.group_depth = gpu.types.GPUTexture(size, format="DEPTH_COMPONENT32F")
        self.flush = gpu.types.GPUTexture((4, 4), format="RGBA8")   # _flush's own target


def _resolve_targets(width, height):
    key = (int(width), int(height))
    tex = _resolve_textures.get(key)
    if tex is None:
        if len(_resolve_textures) >= _MAX_RESOLVE_SIZES:
            _resolve_textures.clear()
        tex = _resolve_textures[key] = _ResolveTextures(*key)
    return tex


_resolve_batches = {}       # "quad": _quad_batch, "tri": _flush's shader and triangle (made once)
_group_ubos = []            # ShdGroup blocks of cluster indices 0, 1, ... (the same every frame)


def _group_ubo(g):
    """The ``ShdGroup`` block holding the (cluster) index ``g`` the G-buffer writes (made once per index)."""
    while len(_group_ubos) <= g:
        _group_ubos.append(gpu.types.GPUUniformBuf(np.array([len(_group_ubos), 0, 0, 0], np.float32).tobytes()))
    return _group_ubos[g]


def _quad_batch():
    """Two triangles over the unit square (``corner``), placed by the quad shaders' ``shd_rect`` (made once)."""
    batch = _resolve_batches.get("quad")
    if batch is not None:
        return batch
    fmt = gpu.types.GPUVertFormat()
    fmt.attr_add(id="corner", comp_type="F32", len=2, fetch_mode="FLOAT")
    vbo = gpu.types.GPUVertBuf(fmt, 6)
    vbo.attr_fill("corner", [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 0.0), (1.0, 1.0), (0.0, 1.0)])
    batch = _resolve_batches["quad"] = gpu.types.GPUBatch(type="TRIS", buf=vbo)
    return batch


def cluster_rects(centres, radii, view_projection, pad=(0.0, 0.0)):
    """``(C, 4)`` NDC rectangles ``(x0, y0, x1, y1)`` holding the screen projection of each bounding ball
    (``centres (C, 3)``, ``radii (C,)``, world; ``view_projection (4, 4)`` world -> clip): the projected box of
    the ball's 8 corners, widened by ``pad`` (NDC x, y), clamped to the screen; the whole screen for a ball
    whose box reaches the eye plane."""
    c = np.asarray(centres, float).reshape(-1, 3)
    r = np.asarray(radii, float).reshape(-1)
    m = np.asarray(view_projection, float)
    pts = c[:, None, :] + r[:, None, None] * _BOX[None]                               # (C, 8, 3)
    clip = np.einsum("cpk,jk->cpj", pts, m[:, :3]) + m[:, 3]                         # no BLAS (llvmpipe)
    w = clip[..., 3]
    behind = np.any(w <= 1e-6, axis=1)
    ndc = clip[..., :2] / np.where(w > 1e-6, w, 1.0)[..., None]
    lo = ndc.min(axis=1) - np.asarray(pad, float)
    hi = ndc.max(axis=1) + np.asarray(pad, float)
    lo[behind], hi[behind] = -1.0, 1.0
    return np.clip(np.concatenate([lo, hi], axis=1), -1.0, 1.0)


def _group_rects(rects, members):
    """``[(x0, y0, x1, y1)]`` per draw group: the union of its member clusters' rectangles (``rects (C, 4)``
    from ``cluster_rects``; None, or a group without members: the whole screen)."""
    full = (-1.0, -1.0, 1.0, 1.0)
    if rects is None or not members:
        return [full] * len(members)
    counts = np.array([len(m) for m in members])
    if np.any(counts == 0):
        return [full if len(m) == 0 else tuple(map(float, np.concatenate([rects[m, :2].min(0), rects[m, 2:].max(0)])))
                for m in members]
    sub = rects[np.concatenate(members)]
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    out = np.concatenate([np.minimum.reduceat(sub[:, :2], starts, axis=0),
                          np.maximum.reduceat(sub[:, 2:], starts, axis=0)], axis=1)
    return [tuple(r) for r in out.tolist()]


class _GBuffer:
    """The queued G-buffer pass of a frame's resolve (``_resolve_gbuffer``): targets, viewport, the screen
    rectangle of each cluster drawn into it (global cluster index = ``offsets[receiver] + cluster``)."""

    __slots__ = ("tex", "viewport", "rects", "offsets", "union")


def _resolve_gbuffer(resolve, vp, gb, append=None):
    """Step (1) of the resolve for ``resolve`` (``[(item, ReceiverPlan, _MeshEntry)]``): the G-buffer pass, one
    draw per cluster writing its global cluster index (``_ResolveShade`` maps it to the cluster's draw
    group), then ``_flush`` hands the queued pass to llvmpipe's rasteriser threads so it runs while the
    caller culls. Needs nothing of the cull; returns a ``_GBuffer`` for ``_ResolveShade``, or None when the
    viewport is empty. ``append``: a ``_GBuffer`` of this frame to add these receivers to (depth tested against
    what it holds, their clusters numbered after its own; nothing cleared)."""
    x, y, w, h = gpu.state.viewport_get() if append is None else append.viewport
    if w <= 0 or h <= 0:
        return None
    if append is None:
        out = _GBuffer()
        out.tex = tex = _resolve_targets(x + w, y + h)
        out.viewport = (x, y, w, h)
        out.rects, out.offsets = [], []
        offset = 0
    else:
        out, tex = append, append.tex
        offset = (out.offsets[-1] + len(out.rects[-1])) if out.offsets else 0
    pad = (4.0 / w, 4.0 / h)                      # two pixels: the rectangles are conservative
    rects, offsets = out.rects, out.offsets
    gbuf_fb = gpu.types.GPUFrameBuffer(depth_slot=tex.gbuf_depth, color_slots=tuple(tex.gbuf))
    try:
        with gbuf_fb.bind():
            gpu.state.viewport_set(x, y, w, h)
            if append is None:
                gbuf_fb.clear(color=(0.0, 0.0, 0.0, -1.0), depth=1.0)
            gpu.state.depth_test_set("LESS_EQUAL")
            gpu.state.depth_mask_set(True)
            gb.bind()
            gb.uniform_float("shd_view_projection", _mat(vp))
            for (batch, model, obj_ubo, albedo_tex, _rot, mirrored, cull), rp, entry in resolve:
                _set_facing(mirrored, cull)
                gb.uniform_float("shd_model", _mat(model))
                gb.uniform_block("shd_object", obj_ubo)
                gb.uniform_sampler("shd_albedo_tex", albedo_tex if albedo_tex is not None else _white())
                for cbatch, c in _cluster_batches(entry, rp):
                    gb.uniform_block("shd_group", _group_ubo(offset + c))     # (< 2**16 - 1: draw_scene)
                    cbatch.draw(gb)
                # each cluster's bounding ball (the plan's, or made here for a plan without cones: unculled)
                balls = (rp.cones[2], rp.cones[3]) if rp.cones is not None else rp.clusters.bounds(rp.vertices)
                rects.append(cluster_rects(balls[0], balls[1], vp, pad))
                offsets.append(offset)
                offset += len(rp.clusters)
        _set_facing(False, False)
        if append is None:
            resolve_fb = gpu.types.GPUFrameBuffer(depth_slot=tex.group_depth, color_slots=(tex.color,))
            with resolve_fb.bind():
                gpu.state.viewport_set(x, y, w, h)
                resolve_fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)     # (and the G-buffer pass is queued)
        _flush(tex)
    finally:
        gpu.state.viewport_set(x, y, w, h)
    r = np.concatenate(rects) if rects else np.zeros((0, 4))
    out.union = ((float(r[:, 0].min()), float(r[:, 1].min()), float(r[:, 2].max()), float(r[:, 3].max()))
                 if len(r) else (-1.0, -1.0, 1.0, 1.0))
    return out


def _flush(tex):
    """Hand what is queued to the rasteriser without waiting: a one-pixel triangle drawn into a small target of
    its own (``tex.flush``; llvmpipe starts a queued pass when a draw goes to another framebuffer, and the
    Python gpu module has no flush). Identity matrices, so the viewport's own stack does not move it."""
    from mathutils import Matrix
    t = _resolve_batches.get("tri")
    if t is None:
        from gpu_extras.batch import batch_for_shader
        sh = gpu.shader.from_builtin("UNIFORM_COLOR")
        t = _resolve_batches["tri"] = (sh, batch_for_shader(sh, "TRIS", {"pos": [(-1, -1, 0), (1, -1, 0), (-1, 1, 0)]}))
    sh, batch = t
    fb = gpu.types.GPUFrameBuffer(color_slots=(tex.flush,))
    with fb.bind():
        vp = gpu.state.viewport_get()
        gpu.state.viewport_set(0, 0, 4, 4)
        with gpu.matrix.push_pop(), gpu.matrix.push_pop_projection():
            gpu.matrix.load_identity()
            gpu.matrix.load_projection_matrix(Matrix.Identity(4))
            sh.bind()
            sh.uniform_float("color", (0.0, 0.0, 0.0, 1.0))
            batch.draw(sh)
        gpu.state.viewport_set(*vp)


class _ResolveShade:
    """Steps (2)-(4) of the resolve, in one or more parts: each G-buffer pixel's draw group as a depth
    (GROUP_DEPTH_FRAGMENT: the pixel's cluster, looked up in a per-frame cluster -> group texture made from the
    cull's groups), one screen rectangle per group tested EQUAL against it and shaded with the group's uniform
    blocks, and the composite into the bound framebuffer (whose depth already holds the pre-pass: the colours
    land where these surfaces are the nearest).

    ``shade(parts)`` takes ``[(k, item, cluster draws)]`` (``k``: the receiver's index in ``_resolve_gbuffer``'s
    order) of receivers whose groups are known: it writes the group depth of every pixel whose cluster has a
    group so far (the others stay at the far depth, where no rectangle lands) and shades those groups only.
    A later ``shade`` appends its groups (the earlier ones keep their depths, and the colours they wrote: its
    group depth pass writes depth only), so receivers whose lists come first (a static floor) are shaded
    while the CPU culls the others. ``composite()`` ends the frame's resolve. ``draws``: group draws so far."""

    def __init__(self, gbuffer, frame, shaders):
        self.gbuffer, self.frame, self.shaders = gbuffer, frame, shaders
        total = (gbuffer.offsets[-1] + len(gbuffer.rects[-1])) if gbuffer.offsets else 0
        self.cluster_group = np.full(max(total, 1), -1.0, np.float32)
        self.groups = []            # (rect, object UBO, scene UBO, spheres UBO, caps UBO or None)
        self.draws = 0
        self.parts = 0

    def shade(self, parts):
        gbuffer, frame = self.gbuffer, self.frame
        x, y, w, h = gbuffer.viewport
        tex = gbuffer.tex
        quad = _quad_batch()
        rs, gd = self.shaders["RESOLVE"], self.shaders["GROUP_DEPTH"]
        first = len(self.groups)
        total = (gbuffer.offsets[-1] + len(gbuffer.rects[-1])) if gbuffer.offsets else 0
        if total > len(self.cluster_group):       # receivers appended to the G-buffer since
            self.cluster_group = np.concatenate([self.cluster_group,
                                                 np.full(total - len(self.cluster_group), -1.0, np.float32)])
        areas = []                       # the part's receivers' screen rectangles (the group depth pass)
        for k, (_b, _m, obj_ubo, _t, _r, _mi, _c), cdraws in parts:
            rects, offset = gbuffer.rects[k], gbuffer.offsets[k]
            if len(rects):
                areas.append((float(rects[:, 0].min()), float(rects[:, 1].min()), float(rects[:, 2].max()),
                              float(rects[:, 3].max())))
            members = [d[4] for d in cdraws]
            for (_cb, c_scene_ubo, c_sph_ubo, c_caps_ubo, mem), rect in zip(cdraws, _group_rects(rects, members)):
                self.cluster_group[offset + mem] = len(self.groups)
                self.groups.append((rect, obj_ubo, c_scene_ubo, c_sph_ubo, c_caps_ubo))
        cluster_group = self.cluster_group
        width = min(len(cluster_group), 4096)
        height = -(-len(cluster_group) // width)
        data = np.full(width * height, -1.0, np.float32)
        data[:len(cluster_group)] = cluster_group
        map_tex = gpu.types.GPUTexture((width, height), format="R32F",
                                       data=gpu.types.Buffer("FLOAT", data.size, data))
        resolve_fb = gpu.types.GPUFrameBuffer(depth_slot=tex.group_depth, color_slots=(tex.color,))
        try:
            with resolve_fb.bind():
                gpu.state.viewport_set(x, y, w, h)
                gpu.state.depth_test_set("ALWAYS")
                gpu.state.depth_mask_set(True)
                if self.parts:                 # the colours of the earlier parts stay
                    gpu.state.color_mask_set(False, False, False, False)
                gd.bind()
                gd.uniform_sampler("shd_gbuf1", tex.gbuf[1])
                gd.uniform_sampler("shd_cluster_group", map_tex)
                gd.uniform_float("shd_rect_z", 0.0)
                # the first part writes every pixel (the others' clusters at the far depth); a later one only
                # the rectangles of its receivers, where its pixels are
                for area in ([gbuffer.union] if not self.parts else areas):
                    gd.uniform_float("shd_rect", area)
                    quad.draw(gd)
                gpu.state.color_mask_set(True, True, True, True)
                gpu.state.depth_test_set("EQUAL")      # early depth test: only the group's own pixels are shaded
                gpu.state.depth_mask_set(False)
                rs.bind()
                if frame["table_ubo"] is not None:
                    rs.uniform_block("shd_table", frame["table_ubo"])
                elif frame["blockers"]:
                    rs.uniform_sampler("shd_blocker_table", frame["tbl_tex"])
                for q in range(3):
                    rs.uniform_sampler("shd_gbuf%d" % q, tex.gbuf[q])
                caps_ubo = frame["caps_ubo"]
                bound = (None, None, None, None)
                for g in range(first, len(self.groups)):
                    rect, obj_ubo, c_scene_ubo, c_sph_ubo, c_caps_ubo = self.groups[g]
                    if rect[0] >= rect[2] or rect[1] >= rect[3]:
                        continue                      # off screen: the group has no pixels
                    c_caps_ubo = c_caps_ubo if c_caps_ubo is not None else caps_ubo
                    if obj_ubo is not bound[0]:
                        rs.uniform_block("shd_object", obj_ubo)
                    if c_scene_ubo is not bound[1]:
                        rs.uniform_block("shd_scene", c_scene_ubo)
                    if c_sph_ubo is not bound[2]:
                        rs.uniform_block("shd_spheres", c_sph_ubo)
                    if c_caps_ubo is not None and c_caps_ubo is not bound[3]:
                        rs.uniform_block("shd_caps", c_caps_ubo)
                    bound = (obj_ubo, c_scene_ubo, c_sph_ubo, c_caps_ubo)
                    rs.uniform_float("shd_rect", rect)
                    rs.uniform_float("shd_rect_z", src.group_rect_depth(g))
                    quad.draw(rs)
                    self.draws += 1
        finally:
            gpu.state.color_mask_set(True, True, True, True)
            gpu.state.viewport_set(x, y, w, h)
        self.parts += 1

    def composite(self):
        """The resolved surfaces into the bound framebuffer: its depth holds Blender's scene and the forward
        receivers' pre-pass; the composite writes the resolved surfaces' depth into it (what Blender draws
        after the handler is tested against them)."""
        tex, quad, cp = self.gbuffer.tex, _quad_batch(), self.shaders["COMPOSITE"]
        gpu.state.depth_test_set("LESS_EQUAL")
        gpu.state.depth_mask_set(True)
        cp.bind()
        cp.uniform_sampler("shd_gbuf0", tex.gbuf[0])
        cp.uniform_sampler("shd_gbuf1", tex.gbuf[1])
        cp.uniform_sampler("shd_resolved", tex.color)
        cp.uniform_float("shd_rect", self.gbuffer.union)
        cp.uniform_float("shd_rect_z", 0.0)
        quad.draw(cp)
        gpu.state.depth_mask_set(False)


def _plan_covers(entry, rp):
    """Whether the receiver plan ``rp`` can draw this mesh entry cluster by cluster: a vertex buffer and the
    plan's triangles are the entry's current topology."""
    return (rp is not None and getattr(entry, "vbo", None) is not None
            and 3 * len(rp.triangles) == entry.corner_vert.size)


def _own_groups(entry, rp):
    """Keep ``entry``'s cached group index buffers only while they belong to ``rp``'s clustering."""
    if entry.groups_owner is not rp.clusters or len(entry.groups) > _MAX_CACHED_GROUPS:
        entry.groups, entry.groups_owner = {}, rp.clusters     # reclustered: index buffers are stale


def _group_batch(entry, members, tris):
    """The index batch of the triangles ``tris`` of the member clusters ``members`` (int64): index buffers
    cached per receiver by the members (``_own_groups``), batches with them for receivers that do not deform
    (same vbo)."""
    gkey = members.tobytes()
    cached = entry.groups.get(gkey)
    if cached is None:
        idx = entry.inv[3 * np.asarray(tris, np.int64)[:, None] + np.arange(3, dtype=np.int64)[None, :]]
        cached = entry.groups[gkey] = [gpu.types.GPUIndexBuf(type="TRIS", seq=idx), None]
    batch = cached[1]
    if batch is None:
        batch = gpu.types.GPUBatch(type="TRIS", buf=entry.vbo, elem=cached[0])
        if entry.batch is not None:              # static receiver: the vbo stays, keep the batch
            cached[1] = batch
    return batch


def _cluster_batches(entry, rp):
    """``[(batch, cluster)]``: one index batch per cluster of ``rp`` that has triangles (the resolve's G-buffer
    pass; a one-cluster group's batch)."""
    _own_groups(entry, rp)
    off, order_t = rp.clusters.triangle_offsets, rp.clusters.triangle_order
    return [(_group_batch(entry, np.array([c], np.int64), order_t[off[c]:off[c + 1]]), c)
            for c in np.flatnonzero(np.diff(off) > 0).tolist()]


def _bind_frame(shader, vp, scene_ubo, sph_ubo):
    """Bind ``shader`` with what every receiver of the frame shares: view-projection, scene and spheres."""
    shader.bind()
    shader.uniform_float("shd_view_projection", _mat(vp))
    shader.uniform_block("shd_scene", scene_ubo)
    shader.uniform_block("shd_spheres", sph_ubo)


def _set_facing(mirrored, cull_back):
    """GPU face state of one receiver: a mirrored model matrix (negative determinant) turns its front faces
    clockwise on screen (the shader's ``gl_FrontFacing`` two-sided normal flip must still see them as
    front), and ``cull_back`` skips the faces pointing away (the material's Backface Culling)."""
    gpu.state.front_facing_set(bool(mirrored))
    gpu.state.face_culling_set("BACK" if cull_back else "NONE")


# ---- issue 8 (viewport.py): per-cluster sphere lists ----------------------------------------------------
class _FrameUBOs:
    """Per-frame builder of the per-group UBOs (issue 8), vectorised and de-duplicated.

    The constant parts are built once per frame: the scene block (point / area lights, the PLAIN pass
    sun) with only ``light`` rows and the sphere count changing per group, and the sphere rows
    ``(S, 4)`` centre + radius and ``(S, 4)`` opacity + source id; a group's spheres UBO is a gather of
    its kept rows. Groups with the same kept list (or the same lighting and count) share one UBO.
    """

    def __init__(self, lighting, order, spheres, source_ids, distinct=None, caps_full=None, strength=1.0):
        self.lighting, self.order, self.k = lighting, order, order * order
        self.template = _scene_array(lighting, order, 0, strength=strength)
        self.count_row = self.template.shape[0] - 2          # the ``counts`` vec4 (x spheres, w sun spheres)
        n = len(spheres)
        self.rows = np.zeros((n, 4), np.float32)
        self.info = np.zeros((n, 4), np.float32)
        if n:
            self.rows[:, :3] = spheres.centers
            self.rows[:, 3] = spheres.radii
            self.info[:, 0] = spheres.opacity
            names = np.asarray(spheres.source, dtype=object)
            uniq, inv = np.unique(names.astype(str), return_inverse=True)
            self.info[:, 1] = np.array([source_ids.get(u, -1.0) for u in uniq], np.float32)[inv]
            if distinct is not None:
                self.info[:, 2] = opacity_rows(distinct, spheres.opacity)
        self._spheres, self._scenes = {}, {}
        self.caps_full = caps_full                             # the frame's full ShdCaps bytes (``caps``)
        self._caps_checked = False

    def spheres(self, keep, pixel_log=None):
        """Spheres block of the rows ``keep``; ``pixel_log (K,)`` (``culling.SphereLists.pixel_log`` of the
        group's clusters, or None) goes in ``info[i].w``, where the shader starts each pixel's log sum."""
        plog = None if pixel_log is None or not np.any(pixel_log) else np.asarray(pixel_log, np.float32)
        key = keep.tobytes() if plog is None else keep.tobytes() + b"|" + plog.tobytes()
        ubo = self._spheres.get(key)
        if ubo is None:
            arr = np.zeros((2 * src.MAX_SPHERES, 4), np.float32)
            n = min(len(keep), src.MAX_SPHERES)
            arr[:n] = self.rows[keep[:n]]
            arr[src.MAX_SPHERES:src.MAX_SPHERES + n] = self.info[keep[:n]]
            if plog is not None:
                arr[src.MAX_SPHERES:src.MAX_SPHERES + len(plog), 3] = plog
            ubo = self._spheres[key] = gpu.types.GPUUniformBuf(arr.tobytes())
        return ubo

    def caps(self, cells):
        """``ShdCaps`` with only the world cells ``cells`` (indices; shared by the groups that need the same,
        and by later frames while the full caps block is the same, ``_caps_subsets``)."""
        if not self._caps_checked:
            self._caps_checked = True
            if self.caps_full is None:
                self.caps_full = src.caps_array(self.lighting, self.order).tobytes()
            if _caps_subsets["full"] != self.caps_full or len(_caps_subsets["ubos"]) > _MAX_CAPS_SUBSETS:
                _caps_subsets["full"], _caps_subsets["ubos"] = self.caps_full, {}
        key = np.asarray(cells, np.int64).tobytes()
        ubo = _caps_subsets["ubos"].get(key)
        if ubo is None:
            ubo = _caps_subsets["ubos"][key] = gpu.types.GPUUniformBuf(
                src.caps_array(self.lighting, self.order, cells).tobytes())
        return ubo

    def scene(self, distant, count, sun_count=None):
        """Scene block with ``distant`` (None: the scene's) in its ``light`` rows (``open_light`` keeps the
        scene's: the strength's unshadowed light has no folded sphere), ``count`` spheres, of which the first
        ``sun_count`` (default all) may overlap a cap sun's cap (the shader's ``counts.w``)."""
        sun_count = int(count) if sun_count is None else min(int(sun_count), int(count))
        key = (b"" if distant is None else np.asarray(distant, np.float32).tobytes(), int(count), sun_count)
        ubo = self._scenes.get(key)
        if ubo is None:
            arr = self.template.copy()
            if distant is not None:
                arr[:self.k, :3] = np.asarray(distant)[:self.k]
            arr[self.count_row, 0] = float(count)
            arr[self.count_row, 3] = float(sun_count)
            ubo = self._scenes[key] = gpu.types.GPUUniformBuf(arr.tobytes())
        return ubo


_MAX_CACHED_GROUPS = 4096


#: draw groups facing away from some world cells get a ``ShdCaps`` without them (exact; tests turn it off)
CELL_SUBSETS = True


def _cell_view(lighting, view_matrix, projection_matrix):
    """``(cell dirs (M, 3), eye (3,) or None, towards the camera (3,) or None)`` for ``_group_cells``: the cap
    model's world cells and where the camera is (``culling.camera_side``), or None without cells."""
    cells = getattr(lighting, "world_cells", None)
    if cells is None or len(cells.dirs) == 0:
        return None
    from ..shading.culling import camera_side
    return (np.asarray(cells.dirs, float),) + camera_side(view_matrix, projection_matrix)


def _front_clusters(entry, rp, cull_back, cell_view):
    """``(front (C,) bool, back (C,) bool)``: ``culling.front_clusters`` of the receiver plan ``rp`` for this
    frame's camera, and (two-sided receivers, exact cones) the clusters it sees only from behind, whose
    pixels all have the flipped normals of the flipped cone. The face planes come with the plan
    (``rp.planes``) or are made here and kept on ``entry`` while the geometry is the same."""
    from ..shading import culling
    _axes, half, _centres, _radii, exact = rp.cones
    facing = None
    back = np.zeros(len(half), bool)
    if exact and not cull_back:
        sides = getattr(rp, "sides", None)
        if sides is not None and _same_camera(sides[0], cell_view[1:]):
            facing, back = sides[1], sides[2]                # the plan's, made for this camera
        else:
            planes = getattr(rp, "planes", None)
            if planes is None:
                cached = getattr(entry, "planes", None)
                if cached is not None and cached[0] is rp.vertices:
                    planes = cached[1]                       # static receiver: the same vertex array
                else:
                    planes = culling.FacePlanes(rp.vertices, rp.triangles)
                    entry.planes = (rp.vertices, planes)
            facing, back = culling.cluster_sides(planes, rp.clusters, cell_view[1], cell_view[2])
    return culling.front_clusters(exact, cull_back, len(half), facing), back


def _same_camera(a, b):
    """Whether two ``culling.camera_side`` results ``(eye, towards)`` are the same camera."""
    return all((x is None and y is None) or (x is not None and y is not None and np.array_equal(x, y))
               for x, y in zip(a, b))


def _cluster_cells(entry, rp, cull_back, cell_view):
    """``(C, M) bool``: per cluster of ``rp`` the world cells its pixels can face this frame (clusters not
    known to face one way get all cells), from ``_front_clusters`` (camera dependent; its face planes are
    cached on the entry) and ``shader_source.cells_facing`` (of the flipped cone where seen from behind)."""
    axes, half = rp.cones[0], rp.cones[1]
    front, back = _front_clusters(entry, rp, cull_back, cell_view)
    need = np.ones((len(half), len(cell_view[0])), bool)
    if front.any():
        need[front] = src.cells_facing(cell_view[0], axes[front], half[front])
    if back.any():
        need[back] = src.cells_facing(cell_view[0], -axes[back], half[back])
    return need


def _group_cells(members, need):
    """Indices of the world cells a draw group's pixels can face (the union of its members' rows of
    ``_cluster_cells``, as ``shader_source.cells_facing``), or None when it needs all of them."""
    g = need[members[0]] if len(members) == 1 else need[members].any(axis=0)
    return None if g.all() else np.flatnonzero(g)


def _split_by_cells(rp, need, groups):
    """``groups`` (``ReceiverPlan.draw_group_members``) with each group split by its members' world-cell needs
    (``_cluster_cells`` rows; None: unchanged): members needing the same cells draw together, so a group
    mixing clusters that face different ways (a room's walls and floor, all with one sphere list) loops over
    each part's cells rather than their union. A group whose parts would all need every cell stays whole."""
    if need is None:
        yield from groups
        return
    offsets = rp.clusters.triangle_offsets
    order = rp.clusters.triangle_order
    for members, tris, keep, distant, sun_count in groups:
        if len(members) < 2:
            yield members, tris, keep, distant, sun_count
            continue
        rows = need[members]
        if rows.all():
            yield members, tris, keep, distant, sun_count
            continue
        _, label = np.unique(np.packbits(rows, axis=1), axis=0, return_inverse=True)
        label = label.reshape(-1)
        if label.max() == 0:
            yield members, tris, keep, distant, sun_count
            continue
        for g in range(label.max() + 1):
            sub = members[label == g]
            parts = [order[offsets[c]:offsets[c + 1]] for c in sub]
            yield sub, np.concatenate(parts), keep, distant, sun_count


def _cluster_draws(entry, rp, frame_ubos, cell_view=None, cull_back=False, batches=True):
    """``[(index batch, scene UBO, spheres UBO, ShdCaps of a world-cell subset or None, member clusters)]`` per
    draw group of
    the receiver plan ``rp`` (``viewport.ReceiverPlan``), or None when the plan does not cover the
    receiver's current topology. ``cell_view`` (``_cell_view``) and ``cull_back`` decide the cell subsets.

    Index buffers are cached per receiver by the member clusters of a group (their triangles only change
    with the clustering); for receivers that do not deform the batches are cached with them (same vbo).
    ``batches=False`` (resolved receivers, whose G-buffer is drawn by cluster): the batch is None.
    """
    if not _plan_covers(entry, rp):
        return None
    _own_groups(entry, rp)
    out = []
    need = (_cluster_cells(entry, rp, cull_back, cell_view)
            if (cell_view is not None and getattr(rp, "cones", None) is not None) else None)
    # clusters sharing a sphere list and lighting are merged (viewport.ReceiverPlan.draw_group_members);
    # distant: (K, 3) light with the far spheres folded in, or None for the scene's own
    plog = rp.lists.pixel_log            # per cluster, the same within a group (draw_group_members)
    for members, tris, keep, distant, sun_count in _split_by_cells(rp, need, rp.draw_group_members(src.MAX_SPHERES)):
        batch = _group_batch(entry, members, tris) if batches else None
        cells = _group_cells(members, need) if need is not None else None
        out.append((batch, frame_ubos.scene(distant, len(keep), sun_count),
                    frame_ubos.spheres(keep, None if plog is None else plog[members[0]]),
                    None if cells is None else frame_ubos.caps(cells), members))
    return out


def _mat(m):
    """(4, 4) array -> mathutils.Matrix (the gpu module's matrix argument type)."""
    from mathutils import Matrix
    return Matrix(np.asarray(m, dtype=np.float64).tolist())


def camera_matrices(scene, depsgraph, width, height):
    """(view (4, 4), projection (4, 4)) numpy arrays of the scene camera for a width x height image."""
    cam = scene.camera
    if cam is None:
        raise ShlightError("the scene has no camera")
    cam_eval = cam.evaluated_get(depsgraph)
    view = inv4(matrix_to_numpy(cam_eval.matrix_world))
    proj = matrix_to_numpy(cam_eval.calc_matrix_camera(depsgraph, x=int(width), y=int(height)))
    return view, proj


def prepare_resources(depsgraph, settings=None):
    """Create (cache) the GPU textures and shaders a draw of this scene needs, before a framebuffer is bound.

    Creating textures while an offscreen is bound has been seen to leave the following draws outside it
    (llvmpipe, after a Cycles render in the same session): nothing drawn, depth all 1.
    """
    scene = depsgraph.scene
    settings = settings or DrawSettings.from_scene(scene)
    order = int(settings.order)
    _white()
    if settings.skin_on_gpu:
        gpu_skinning.prepare(depsgraph)          # skinned receivers' textures (issue 20)
    if settings.display_mode == "PLAIN":
        return
    vols = volume_textures(scene_volume_grids(scene, order, DrawReport()), order)
    sph = scene_spheres(scene)
    blockers = len(sph) > 0
    table_ubo = _blocker_table(order, sph.opacity)[2] if blockers else None
    for unit_vs in (False, True):        # receivers with and without static visibility
        get_shader(order, settings.exp_method, settings.display_mode, blockers, vols is not None,
                   caps=settings.light_model == "CAPS", table_ubo=table_ubo is not None, unit_vs=unit_vs)
        get_shader(order, settings.exp_method, settings.display_mode, False, depth_only=True, unit_vs=unit_vs)


#: receivers with no PRT bake that sample no volume use the ``unit_vs`` shader variant (tests compare with False)
UNIT_VS_VARIANT = True

def render_offscreen(depsgraph, view_matrix, projection_matrix, width, height, settings=None,
                     background=(0.0, 0.0, 0.0, 0.0), after=None):
    """Render into a float offscreen: returns ``(rgba (H, W, 4) float32 bottom-up, depth (H, W), report)``
    (``settings.culling``: default 'NONE', every sphere at every pixel). ``after(view_matrix, projection_matrix)``, when given, draws into the same
    offscreen after the receivers, before the read-back (the render engine's world background)."""
    off = gpu.types.GPUOffScreen(int(width), int(height), format="RGBA32F")
    prepare_resources(depsgraph, settings)
    plan = None
    try:
        for attempt in range(2):
            with off.bind():
                fb = gpu.state.active_framebuffer_get()
                fb.clear(color=background, depth=1.0)
                report = draw_scene(depsgraph, view_matrix, projection_matrix, settings, sphere_lists=plan)
                if after is not None:
                    after(view_matrix, projection_matrix)
                # np.array(Buffer) mis-strides multi-dimensional buffers in 5.0.1, and to_list() takes ~1 s at
                # 960 x 540: read into flat (1-D) buffers, which convert directly (~30 ms)
                n = int(width) * int(height)
                color_buf, depth_buf = gpu.types.Buffer("FLOAT", n * 4), gpu.types.Buffer("FLOAT", n)
                fb.read_color(0, 0, int(width), int(height), 4, 0, "FLOAT", data=color_buf)
                fb.read_depth(0, 0, int(width), int(height), data=depth_buf)
                rgba, depth = np.array(color_buf, np.float32), np.array(depth_buf, np.float32)
            # Seen on llvmpipe after a Cycles render in the same session: the first draw of a freshly built
            # shader variant can be lost (nothing drawn, depth all 1.0). Draw once more in that case; a view
            # that really shows no receiver costs one extra (empty) pass.
            if report.objects == 0 or depth.min() < 1.0:
                break
    finally:
        off.free()
        _resolve_textures.pop((int(width), int(height)), None)   # a one-off size: do not keep its targets
        gpu_cull.forget(width, height)
    return rgba.reshape(int(height), int(width), 4), depth.reshape(int(height), int(width)), report
