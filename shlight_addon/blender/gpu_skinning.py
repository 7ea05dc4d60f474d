"""GPU skinning of deforming receivers whose deformation is one Armature modifier (issue 20).

Such a receiver is not read from the evaluated depsgraph each frame. Its rest-pose vertex buffer (the draw
module's per-corner layout, corners merged by vertex and UV), the vertex groups' bone weights and the mesh's
corner adjacency are cached once (:func:`skinned`); per frame only the armature's pose matrices are read
(``pose.bones.foreach_get("matrix")``, one call) and uploaded as the ``ShdBones`` uniform block
(:func:`upload_bones`, all skinned receivers of a frame at once). The vertex shader variant ``SHD_SKINNED`` (``shading/glsl/skinning.glsl``) blends the
positions and recomputes the vertex (or smooth-fan) normals from the skinned neighbours (Blender's normals of
the deformed mesh). What is not reproduced exactly takes the read path, with the reason on the panel
(:func:`skinning_problem`; docs/decisions.md, "GPU skinning").

Caches (``_cache``, keyed by object ``session_uid``) are dropped by ``depsgraph_update_post`` geometry updates
of the object or its mesh (a mesh, weight or vertex-group edit) and by file loads; the rest pose is compared
(one ``foreach_get`` of ``matrix_local``) once per kept viewport frame cache, which an armature edit drops, and
on every frame of a render.
"""
import bpy
import gpu
import numpy as np

from ..shading import shader_source as src
from ..shading import skinning as sk
from ..small_linalg import SingularMatrixError, inv4
from . import app_handlers, compat
from .scene_arrays import matrix_to_numpy, read_positions

#: sampler slots of the skinning textures and the ``ShdBones`` block's slot (after the draw module's own: the
#: tile lists take 11 and 12, which the ``SHD_SKINNED`` + ``SHD_TILES`` variant declares beside these)
DATA_SAMPLER_SLOT = 13
ADJACENCY_SAMPLER_SLOT = 14
BONES_UBO_SLOT = 7
#: vertex inputs after ``pos``, ``nor``, ``uv`` and the PRT slots
VERT_ATTR = 3 + src.VERTEX_VIS_SLOTS
#: a fan's custom-normal frame counts as found when its decode is this close to Blender's rest normal
CUSTOM_NORMAL_MATCH = 1e-3

_cache = {}


def _armature_modifier(obj):
    mods = list(obj.modifiers)
    if len(mods) == 1 and mods[0].type == "ARMATURE":
        return mods[0]
    return None


def skinning_problem(obj, mode="VIEWPORT"):
    """Why ``obj`` (an original mesh object) is not skinned on the GPU, or None when it is: its deformation
    must be one Armature modifier with vertex groups alone, as ``shading.skinning`` reproduces it. ``mode``:
    the depsgraph's (``'RENDER'``: the modifier's render toggle counts)."""
    me = obj.data
    if obj.type != "MESH" or me is None:
        return "not a mesh"
    if obj.mode == "EDIT" or me.is_editmode:
        return "edit mode"
    if me.shape_keys is not None:
        return "shape keys"
    if obj.parent is not None and obj.parent_type == "ARMATURE":
        return "armature parent deform"
    mods = list(obj.modifiers)
    if not mods:
        return "no armature modifier"
    mod = _armature_modifier(obj)
    if mod is None:
        other = next((m for m in mods if m.type != "ARMATURE"), mods[-1])
        return "%s modifier" % other.type.replace("_", " ").lower() if len(mods) == 1 else \
            "a second modifier (%s)" % other.name
    if not (mod.show_render if mode == "RENDER" else mod.show_viewport):
        return "armature modifier off"
    arm = mod.object
    if arm is None or arm.type != "ARMATURE":
        return "armature modifier without an armature"
    if arm.mode == "EDIT":
        return "armature in edit mode"
    if mod.use_deform_preserve_volume:
        return "preserve volume"
    if mod.use_bone_envelopes:
        return "bone envelopes"
    if not mod.use_vertex_groups:
        return "vertex groups off"
    if mod.use_multi_modifier:
        return "multi modifier"
    if mod.vertex_group:
        return "modifier vertex group"
    bones = arm.data.bones
    if any(b.use_deform and b.bbone_segments > 1 for b in bones):
        return "B-Bones"
    if any(b.use_deform and b.use_envelope_multiply for b in bones):
        return "envelope multiply"
    if len(arm.pose.bones) > sk.BLOCK_BONES:
        return "more than %d bones" % sk.BLOCK_BONES
    if me.shl_refined is not None:
        return "refined bake copy"
    if me.has_custom_normals and not compat.custom_normals_encoded(me):
        return "custom normals not readable in this Blender version"
    if me.attributes.get("shl_vis_0") is not None:
        return "visibility bake"
    return None


class _Skin:
    """One skinned receiver: ``key``, ``armature`` (object), ``pose_rest`` (pose bone -> data bone index),
    ``rest`` (the ``matrix_local`` floats last read) and ``rest_inv (B, 4, 4)``, ``weights``, the GPU data
    (``data_tex``, ``adj_tex``, ``batch``) or ``problem`` (text) when the cached mesh cannot be skinned."""

    __slots__ = ("key", "armature", "pose_rest", "rest", "rest_inv", "weights", "data_tex", "adj_tex", "batch",
                 "problem", "ubo")


def _key(obj, mod):
    me, arm = obj.data, mod.object
    return (obj.session_uid, me.session_uid, len(me.vertices), len(me.loops), len(me.polygons),
            len(obj.vertex_groups), arm.session_uid, len(arm.pose.bones))


def _read_weights(obj, arm):
    """``shading.skinning.SkinWeights`` of the mesh's vertex groups (a Python pass over the memberships:
    at cache time only; Blender exposes no array of them)."""
    me = obj.data
    counts = np.fromiter((len(v.groups) for v in me.vertices), np.int64, len(me.vertices))
    n = int(counts.sum())
    group = np.fromiter((g.group for v in me.vertices for g in v.groups), np.int64, n)
    weight = np.fromiter((g.weight for v in me.vertices for g in v.groups), np.float64, n)
    index = {pb.name: i for i, pb in enumerate(arm.pose.bones) if pb.bone.use_deform}
    group_bone = np.array([index.get(g.name, -1) for g in obj.vertex_groups], np.int64)
    return sk.skin_weights(len(me.vertices), np.repeat(np.arange(len(me.vertices)), counts), group, weight,
                           group_bone)


def _texture(texels):
    img = sk.texture_rows(texels)
    buf = gpu.types.Buffer("FLOAT", img.size, img.ravel())
    return gpu.types.GPUTexture((img.shape[1], img.shape[0]), format="RGBA32F", data=buf)


def _vertex_format():
    fmt = gpu.types.GPUVertFormat()
    fmt.attr_add(id="pos", comp_type="F32", len=3, fetch_mode="FLOAT")
    fmt.attr_add(id="nor", comp_type="F32", len=3, fetch_mode="FLOAT")
    fmt.attr_add(id="uv", comp_type="F32", len=2, fetch_mode="FLOAT")
    for a in range(src.VERTEX_VIS_SLOTS):
        fmt.attr_add(id="vis%d" % a, comp_type="F32", len=4, fetch_mode="FLOAT")
    fmt.attr_add(id="skin_vert", comp_type="F32", len=1, fetch_mode="FLOAT")
    fmt.attr_add(id="skin_adj", comp_type="F32", len=2, fetch_mode="FLOAT")
    fmt.attr_add(id="skin_ref", comp_type="F32", len=4, fetch_mode="FLOAT")
    fmt.attr_add(id="skin_clnor", comp_type="F32", len=2, fetch_mode="FLOAT")
    return fmt


def _inspect(obj, mod):
    """The CPU part of the cache entry of ``obj`` (no GPU): weights, or ``problem`` when they or the faces
    cannot be skinned exactly."""
    me, arm = obj.data, mod.object
    skin = _Skin()
    skin.key, skin.armature, skin.problem = _key(obj, mod), arm, None
    skin.data_tex = skin.adj_tex = skin.batch = skin.ubo = None
    names = {b.name: i for i, b in enumerate(arm.data.bones)}
    skin.pose_rest = np.array([names[pb.name] for pb in arm.pose.bones], np.int64)
    skin.rest, skin.rest_inv = None, None
    skin.weights = _read_weights(obj, arm)
    if not skin.weights.fits():
        skin.problem = "%d bone influences on a vertex (the shader blends %d)" % (skin.weights.max_influences,
                                                                                   sk.MAX_INFLUENCES)
    elif len(me.polygons) == 0:
        skin.problem = "no faces"
    else:
        size = np.empty(len(me.polygons), np.int64)
        me.polygons.foreach_get("loop_total", size)
        if size.max() > sk.MAX_FACE_CORNERS:
            skin.problem = "faces with more than %d corners" % sk.MAX_FACE_CORNERS
    return skin


def face_corners(me):
    """``(start (F,) int64, size (F,) int64, corner_vert (L,) int32)``: each face's first corner and corner count,
    and each corner's vertex."""
    start = np.empty(len(me.polygons), np.int64)
    size = np.empty(len(me.polygons), np.int64)
    me.polygons.foreach_get("loop_start", start)
    me.polygons.foreach_get("loop_total", size)
    corner_vert = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("vertex_index", corner_vert)
    return start, size, corner_vert


def _upload(skin, obj):
    """The GPU part: the rest-pose batch (corners merged by vertex and UV) and the two skinning textures."""
    me = obj.data
    nv = len(me.vertices)
    start, size, corner_vert_all = face_corners(me)
    group, groups = normal_groups(me, start, size, corner_vert_all)
    entries, first, count = sk.corner_adjacency(start, size, corner_vert_all, nv, group, groups)
    co = read_positions(me)
    normals = np.empty(len(me.loops) * 3, np.float32)
    me.corner_normals.foreach_get("vector", normals)
    normals = normals.reshape(-1, 3)
    frames = None
    if me.has_custom_normals:
        frames = sk.custom_normal_frames(co, start, size, corner_vert_all, group, groups,
                                         compat.custom_normal_data(me), normals)
        if not np.all(frames[5] <= CUSTOM_NORMAL_MATCH):
            skin.problem = "custom normals whose frames could not be matched"
            return
    me.calc_loop_triangles()
    loops = np.empty(len(me.loop_triangles) * 3, np.int32)
    me.loop_triangles.foreach_get("loops", loops)
    uv = _corner_uv(me, loops)
    cv = corner_vert_all[loops]
    fan = group[loops].astype(np.int32)
    key = np.empty((cv.size, 4), np.float32)
    key[:, 0] = cv.view(np.float32)
    key[:, 1:3] = uv
    key[:, 3] = fan.view(np.float32)
    rows = np.ascontiguousarray(key).view(np.dtype((np.void, 16))).reshape(-1)
    _, rep, inv = np.unique(rows, return_index=True, return_inverse=True)
    vert = cv[rep]
    vbo = gpu.types.GPUVertBuf(_vertex_format(), len(rep))
    vbo.attr_fill("pos", np.ascontiguousarray(co[vert], np.float32))
    vbo.attr_fill("nor", np.ascontiguousarray(normals[loops[rep]], np.float32))
    vbo.attr_fill("uv", np.ascontiguousarray(uv[rep], np.float32))
    zeros = np.zeros((len(rep), 4), np.float32)
    for a in range(src.VERTEX_VIS_SLOTS):
        vbo.attr_fill("vis%d" % a, zeros)
    vbo.attr_fill("skin_vert", vert.astype(np.float32).reshape(-1, 1))
    vbo.attr_fill("skin_adj", np.stack([first[fan[rep]], count[fan[rep]]], axis=1).astype(np.float32))
    ref, clnor = np.zeros((len(rep), 4), np.float32), np.zeros((len(rep), 2), np.float32)
    if frames is not None:                           # custom normals: the fans' reference edges and data
        _centre, f_ref, f_other, f_extra, f_clnor, _err = frames
        g = fan[rep]
        ref[:] = np.stack([f_ref[g], f_other[g], f_extra[g], np.ones(len(rep))], axis=1)
        clnor[:] = f_clnor[g]
    vbo.attr_fill("skin_ref", ref)
    vbo.attr_fill("skin_clnor", clnor)
    ibo = gpu.types.GPUIndexBuf(type="TRIS", seq=inv.reshape(-1, 3).astype(np.int32))
    skin.batch = gpu.types.GPUBatch(type="TRIS", buf=vbo, elem=ibo)
    skin.data_tex = _texture(sk.skin_data_texels(co, skin.weights))
    skin.adj_tex = _texture(entries)


def normal_groups(me, start, size, corner_vert):
    """``(group (L,), groups)``: the corners whose faces make each corner's normal, as Blender groups them:
    the corner's vertex (smooth vertex normals, ``normals_domain == 'POINT'``), else its smooth fan
    (``shading.skinning.corner_fans``: sharp edges, flat faces, non-manifold edges bound fans)."""
    if me.normals_domain == "POINT":
        return corner_vert.astype(np.int64), len(me.vertices)
    corner_edge = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("edge_index", corner_edge)
    flags = []
    for name, items in (("sharp_edge", len(me.edges)), ("sharp_face", len(me.polygons))):
        attr = me.attributes.get(name)
        if attr is None or attr.data_type != "BOOLEAN":
            flags.append(None)
            continue
        v = np.empty(items, bool)
        attr.data.foreach_get("value", v)
        flags.append(v)
    return sk.corner_fans(start, size, corner_vert, corner_edge, len(me.edges), *flags)


def _corner_uv(me, loops):
    """``(3T, 2)`` active-UV of each loop-triangle corner (zeros without a UV map), as the draw module reads it."""
    uv_layer = me.uv_layers.active
    n = len(me.loops)
    if uv_layer is None or len(uv_layer.uv) != n:
        return np.zeros((len(loops), 2), np.float32)
    uv = np.empty(n * 2, np.float32)
    uv_layer.uv.foreach_get("vector", uv)
    return uv.reshape(n, 2)[loops]


def skinned(obj, upload=True, mode="VIEWPORT", verdicts=None):
    """``(_Skin, None)`` when ``obj`` (original) is drawn skinned on the GPU this frame, else ``(None, reason)``.
    Builds the cache on first use or after an edit; ``upload=False`` (the panel): no GPU data is made;
    ``mode``: the depsgraph's (``skinning_problem``); ``verdicts``: a dict keeping ``skinning_problem`` per
    ``(session_uid, mode)`` that the caller empties on every edit (``frame_cache``), or None (checked now)."""
    vkey = (obj.session_uid, mode)
    if verdicts is not None and vkey in verdicts:
        problem = verdicts[vkey]
    else:
        problem = skinning_problem(obj, mode)
        if verdicts is not None:
            verdicts[vkey] = problem
    if problem is not None:
        _cache.pop(obj.session_uid, None)
        return None, problem
    mod = _armature_modifier(obj)
    skin = _cache.get(obj.session_uid)
    if skin is None or skin.key != _key(obj, mod) or skin.armature != mod.object:
        skin = _cache[obj.session_uid] = _inspect(obj, mod)
    if skin.problem is not None:
        return None, skin.problem
    if upload and skin.batch is None:
        _upload(skin, obj)
        if skin.problem is not None:
            return None, skin.problem
    return skin, None


def path_text(obj):
    """The panel's line for a deforming receiver: which path draws it and why."""
    skin, why = skinned(obj, upload=False)
    if skin is not None:
        return "%s: skinned on the GPU" % obj.name
    return "%s: mesh read each frame (%s)" % (obj.name, why)


def _check_rest(skin, arm_eval):
    """Re-invert the rest matrices of ``skin`` when ``bones.matrix_local`` (one ``foreach_get``) changed."""
    rest = np.empty(len(arm_eval.data.bones) * 16, np.float32)
    arm_eval.data.bones.foreach_get("matrix_local", rest)
    if skin.rest is None or not np.array_equal(rest, skin.rest):      # a rest-pose change
        r = rest.reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)[skin.pose_rest]
        inv = np.empty_like(r)
        for b in range(len(r)):
            try:
                inv[b] = inv4(r[b])
            except SingularMatrixError:
                inv[b] = np.eye(4)
        skin.rest, skin.rest_inv = rest, inv


def bone_matrices(skin, obj_eval, depsgraph):
    """``(B, 4, 4)`` object-space skinning matrices of this frame (``shading.skinning.skinning_matrices``):
    one ``foreach_get`` of the evaluated pose and one of the rest matrices (re-inverted when they changed)."""
    arm = skin.armature.evaluated_get(depsgraph)
    _check_rest(skin, arm)
    nb = skin.pose_rest.size
    pose = np.empty(nb * 16, np.float32)
    arm.pose.bones.foreach_get("matrix", pose)
    pose = pose.reshape(nb, 4, 4).transpose(0, 2, 1)          # foreach_get gives column-major matrices
    return sk.skinning_matrices(pose, skin.rest_inv, matrix_to_numpy(arm.matrix_world),
                                matrix_to_numpy(obj_eval.matrix_world))


def bones_ubo(skin, obj_eval, depsgraph):
    """The ``ShdBones`` block of this frame (see :func:`bone_matrices`): the receiver's one block, updated in
    place frame after frame (made on first use)."""
    data = sk.bones_block(bone_matrices(skin, obj_eval, depsgraph))
    if skin.ubo is None:
        skin.ubo = gpu.types.GPUUniformBuf(data)
    else:
        skin.ubo.update(data)
    return skin.ubo


def upload_bones(skins, object_worlds, depsgraph, rest_checked=None):
    """This frame's ``ShdBones`` of every skinned receiver at once, into each ``skin.ubo`` (updated in place;
    made on first use): one ``foreach_get`` of the pose per armature (receivers deformed by the same armature
    share it), the skinning matrices of all of them in one numpy pass (``skinning.frame_bones_blocks``).
    ``object_worlds (R, 4, 4)``: the receivers' evaluated world matrices. ``rest_checked``: a set of receiver
    ``session_uid``s whose rest matrices were compared since the last edit (``frame_cache``; the rest pose only
    changes through an armature edit, which empties it), or None: compared now."""
    if not skins:
        return
    counts = np.array([s.pose_rest.size for s in skins], np.int64)
    pose = np.empty(int(counts.sum()) * 16, np.float32)
    read = {}
    at = 0
    for skin in skins:
        n = skin.pose_rest.size
        uid = skin.armature.session_uid
        hit = read.get(uid)
        check = rest_checked is None or skin.key[0] not in rest_checked
        if hit is None or check:
            arm = skin.armature.evaluated_get(depsgraph)
        if check:
            _check_rest(skin, arm)
            if rest_checked is not None:
                rest_checked.add(skin.key[0])
        if hit is None:
            arm.pose.bones.foreach_get("matrix", pose[16 * at:16 * (at + n)])
            hit = read[uid] = (at, arm.matrix_world)
        else:
            pose[16 * at:16 * (at + n)] = pose[16 * hit[0]:16 * (hit[0] + n)]
        at += n
    arm_worlds = np.array([read[s.armature.session_uid][1] for s in skins], np.float64)
    rest = np.concatenate([s.rest_inv for s in skins])
    blocks = sk.frame_bones_blocks(pose.reshape(-1, 4, 4).transpose(0, 2, 1), rest, counts, arm_worlds,
                                   object_worlds)
    for skin, block in zip(skins, blocks):
        if skin.ubo is None:
            skin.ubo = gpu.types.GPUUniformBuf(block)
        else:
            skin.ubo.update(block)


def typedef():
    return sk.bones_typedef()


def declare(info):
    """The ``SHD_SKINNED`` variant's defines, inputs, samplers and block on a ``GPUShaderCreateInfo`` (its
    typedef comes with the draw module's: :func:`typedef`)."""
    info.define("SHD_SKINNED", "1")
    info.define("SHD_SKIN_WIDTH", str(sk.TEXTURE_WIDTH))
    info.vertex_in(VERT_ATTR, "FLOAT", "skin_vert")
    info.vertex_in(VERT_ATTR + 1, "VEC2", "skin_adj")
    info.vertex_in(VERT_ATTR + 2, "VEC4", "skin_ref")
    info.vertex_in(VERT_ATTR + 3, "VEC2", "skin_clnor")
    info.sampler(DATA_SAMPLER_SLOT, "FLOAT_2D", "shd_skin_data")
    info.sampler(ADJACENCY_SAMPLER_SLOT, "FLOAT_2D", "shd_skin_adj")
    info.uniform_buf(BONES_UBO_SLOT, "ShdBones", "shd_bones")


def vertex_source():
    return sk.glsl_source()


def prepare(depsgraph):
    """Build the caches of the scene's skinnable receivers (textures before any offscreen is bound)."""
    for inst in depsgraph.object_instances:
        ob = inst.object
        if ob.type == "MESH" and not inst.is_instance and len(ob.original.modifiers):
            skinned(ob.original, mode=depsgraph.mode)


def forget(ids):
    ids = set(ids)
    for uid in [u for u, s in _cache.items() if u in ids or s.key[1] in ids]:
        del _cache[uid]


def clear_caches():
    _cache.clear()


@bpy.app.handlers.persistent
def shl_skinning_depsgraph_update(scene, depsgraph=None):
    if _cache and depsgraph is not None:
        ids = app_handlers.geometry_updated(depsgraph)
        if ids:
            forget(ids)


@bpy.app.handlers.persistent
def shl_skinning_load_post(*_args):
    clear_caches()


_HANDLERS = (("depsgraph_update_post", shl_skinning_depsgraph_update), ("load_post", shl_skinning_load_post))


classes = ()


def register_extra():
    unregister_extra()
    app_handlers.add(_HANDLERS)


def unregister_extra():
    app_handlers.remove(_HANDLERS)
    clear_caches()
