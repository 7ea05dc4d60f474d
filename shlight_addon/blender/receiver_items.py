"""The frame's draw items: one :class:`Item` per drawn receiver, made with one numpy pass over all of them.

Per frame, for the receivers (evaluated objects, ``draw.receivers``):

* their world matrices read together, and (culling 'EXACT' / 'TILES') their bounding boxes (one
  ``foreach_get`` each into one array): :func:`outside_view_all` tests every box against the view at once;
* the GPU-skinned ones' bones: ``gpu_skinning.upload_bones`` (one pose read per armature, one block update each);
* the ``ShdObject`` blocks of all receivers packed together (``draw_blocks.pack_objects``) into each receiver's
  own uniform block, updated in place.

What a receiver's item needs beyond that (role, skinning verdict, albedo, back-face culling, its block) is its
:class:`Slot`: the viewport keeps the slots in its ``frame_cache.SceneCache`` (dropped on every edit that is not
a pure transform), renders make them each frame. Static and read-path receivers still go through
``receiver_cache.mesh_entry`` every frame (their kept batches and stale checks are its own).
"""
import gpu
import numpy as np

from ..shading import draw_blocks
from ..small_linalg import det3, dets3
from . import frame_cache, gpu_resources, gpu_skinning, lighting_arrays, receiver_cache
from .roles import resolved_role
from .scene_arrays import culls_back_faces

#: roles whose receivers sample the probe volumes at the pixel (Static receivers use their PRT bake)
VOLUME_ROLES = ("STATIC_MOVING", "DYNAMIC")


class Item:
    """One draw of a frame: ``batch``, ``matrix`` (the model matrix as ``mathutils.Matrix``), ``ubo`` (its
    ``ShdObject`` block), ``tex`` (albedo texture or None), ``kind`` ((rotate, unit V_s[, skinned]): the
    shader variant), ``mirrored``, ``cull`` (back faces), ``skin`` (``gpu_skinning`` entry or None)."""

    __slots__ = ("batch", "matrix", "ubo", "tex", "kind", "mirrored", "cull", "skin")

    def __init__(self, batch, matrix, ubo, tex, kind, mirrored, cull, skin=None):
        self.batch, self.matrix, self.ubo, self.tex, self.kind = batch, matrix, ubo, tex, kind
        self.mirrored, self.cull, self.skin = mirrored, cull, skin

    def draw(self, shader):
        """Set this receiver's uniforms on the bound ``shader`` (and its bones and skinning textures) and draw."""
        shader.uniform_float("shd_model", self.matrix)
        shader.uniform_block("shd_object", self.ubo)
        skin = self.skin
        if skin is not None:
            shader.uniform_sampler("shd_skin_data", skin.data_tex)
            shader.uniform_sampler("shd_skin_adj", skin.adj_tex)
            shader.uniform_block("shd_bones", skin.ubo)
        self.batch.draw(shader)


class Slot:
    """What a receiver's item keeps between frames: ``key`` (the frame settings it was made under), ``use_volume``,
    ``skin`` (or None: read path), ``cull``, ``albedo`` (``lighting_arrays.Albedo``; None when its material is
    animated: read per frame), ``ubo`` (its ``ShdObject`` block)."""

    __slots__ = ("key", "use_volume", "skin", "cull", "albedo", "ubo")


def outside_view_all(boxes, models, vp):
    """``(N,) bool``: whether each bounding box ``boxes (N, 8, 3)`` (object space) under ``models (N, 4, 4)`` lies
    outside the view-projection ``vp``'s clip volume: all eight corners beyond one clip plane (a plane in clip
    space is one in object space: exact, conservative)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 8, 3)
    m = np.einsum("ij,njk->nik", np.asarray(vp, np.float64), np.asarray(models, np.float64).reshape(-1, 4, 4))
    clip = np.einsum("nij,nkj->nki", m[:, :, :3], boxes) + m[:, None, :, 3]
    w = clip[..., 3:4]
    return (np.all(clip[..., :3] > w, axis=1) | np.all(clip[..., :3] < -w, axis=1)).any(axis=1)


def _slot(ob, key, skin_on_gpu, mode, cache, use_volumes):
    orig = ob.original
    slot = Slot()
    slot.key = key
    slot.use_volume = use_volumes and resolved_role(orig) in VOLUME_ROLES
    verdicts = cache.skin_verdicts if cache is not None else None
    slot.skin = gpu_skinning.skinned(orig, mode=mode, verdicts=verdicts)[0] if skin_on_gpu else None
    slot.cull = culls_back_faces(orig)
    mat = orig.active_material
    slot.albedo = None if frame_cache.material_animated(mat) else _material_albedo(mat, cache)
    slot.ubo = None
    return slot


def _material_albedo(mat, cache):
    return cache.albedo(mat) if cache is not None else lighting_arrays.material_albedo(mat)


def albedo_texture(alb, name, report):
    """The GPU texture of an ``Albedo``'s image (None without one, or when unusable: reported)."""
    if alb.image is None:
        return None
    try:
        return gpu.texture.from_image(alb.image)
    except Exception as exc:  # missing file, unsupported format
        report.warnings.append("%s: albedo image %s unusable (%s)" % (name, alb.image.name, exc))
        return None


def frame_items(objects, vp, tiled, order, report, volumes, settings, depsgraph, cache=None):
    """The draw items of the evaluated receivers ``objects`` (receiver id = position in ``objects``): those
    outside the view left out when ``tiled`` (``report.off_screen``), those that cannot be drawn reported.
    ``settings``: ``draw.DrawSettings``; ``cache``: the viewport's ``frame_cache.SceneCache`` (slots kept), or
    None (made now)."""
    n = len(objects)
    if n == 0:
        return []
    slots = cache.slots if cache is not None else {}
    mats = [ob.matrix_world for ob in objects]
    models = np.array(mats, np.float64)
    visible = np.ones(n, bool)
    if tiled:
        boxes = np.empty((n, 24), np.float32)
        for i, ob in enumerate(objects):
            ob.bound_box.foreach_get(boxes[i])
        visible = ~outside_view_all(boxes, models, vp)
        report.off_screen += int(n - np.count_nonzero(visible))
    key = (volumes is not None, bool(settings.skin_on_gpu), depsgraph.mode)
    unit_vs_variant = settings.unit_vs_variant
    drawn, rotations, skins, skinned_at = [], {}, [], []
    for i in np.flatnonzero(visible).tolist():
        ob = objects[i]
        orig = ob.original
        uid = orig.session_uid
        slot = slots.get(uid)
        if slot is None or slot.key != key:
            slot = slots[uid] = _slot(ob, key, settings.skin_on_gpu, depsgraph.mode, cache, volumes is not None)
        skin, has_prt, self_bake = slot.skin, False, False
        if skin is not None:
            batch = skin.batch
            skins.append(skin)
            skinned_at.append(i)
        else:
            if frame_cache.take_edited(orig):          # a geometry edit: the kept batch is stale
                receiver_cache.forget([uid])
            trusted = cache is not None and cache.static_unchanged(orig)
            entry, batch = receiver_cache.mesh_entry(ob, orig, order, report, unit_vs=not slot.use_volume,
                                                     unit_vs_variant=unit_vs_variant, trusted=trusted)
            if entry is None:
                continue
            if cache is not None and entry.batch is not None:
                cache.note_static(orig)
            has_prt, self_bake = entry.has_prt, entry.has_prt and entry.prt_mode == "SELF"
        if self_bake:                                  # object-space bake: rotate it to world
            rotation = self_rotation(models[i])
            if rotation is None:
                has_prt = False
                report.warnings.append("%s: shear or mirror in its matrix; its self PRT bake cannot be rotated "
                                       "(ignored)" % orig.name)
            else:
                rotations[len(drawn)] = rotation
        alb = slot.albedo if slot.albedo is not None else _material_albedo(orig.active_material, cache)
        tex = albedo_texture(alb, orig.name, report)
        kind = (self_bake and has_prt, unit_vs_variant and not has_prt and not slot.use_volume)
        if skin is not None:
            kind = kind + (True,)                      # (rotate, unit V_s, skinned): SHD_SKINNED
        drawn.append((i, slot, batch, tex, kind, has_prt, alb.color))
    if skins:
        gpu_skinning.upload_bones(skins, models[skinned_at], depsgraph,
                                  cache.rest_checked if cache is not None else None)
    if not drawn:
        return []
    at = np.array([d[0] for d in drawn], np.int64)
    blocks = draw_blocks.pack_objects(np.array([d[6] for d in drawn], np.float64),
                                      np.array([d[3] is not None for d in drawn], np.float32),
                                      np.array([d[5] for d in drawn], np.float32), at.astype(np.float32),
                                      models[at], np.array([d[1].use_volume for d in drawn], np.float32), rotations)
    mirrored = (dets3(models[at, :3, :3]) < 0.0).tolist()
    items = []
    for (i, slot, batch, tex, kind, _prt, _color), block, mirror in zip(drawn, blocks, mirrored):
        if slot.ubo is None:
            slot.ubo = gpu.types.GPUUniformBuf(block)
        else:
            slot.ubo.update(block)
        items.append(Item(batch, mats[i], slot.ubo, tex, kind, mirror, slot.cull,
                          slot.skin if len(kind) > 2 else None))
    return items


def self_rotation(model):
    """The 3x3 rotation of ``model (4, 4)`` a self-baked receiver's PRT is turned by, or None when its matrix has
    shear or a mirror (the bake cannot be rotated)."""
    r3 = model[:3, :3] / np.maximum(np.linalg.norm(model[:3, :3], axis=0), 1e-30)[None]
    if det3(r3) > 0 and np.allclose(r3 @ r3.T, np.eye(3), atol=1e-4):
        return r3
    return None


def draw_pass(items, variants, bind, white=None):
    """One pass over ``items`` (sorted by kind): each kind's shader ``variants[kind]`` bound once (``bind(shader)``
    sets what the frame shares), the face state set where it changes (``gpu_resources.set_facing``), then each
    item drawn; ``white``: the shading pass's white texture (each receiver's ``shd_albedo_tex``)."""
    current, facing = None, None
    for it in items:
        if (it.mirrored, it.cull) != facing:
            facing = (it.mirrored, it.cull)
            gpu_resources.set_facing(*facing)
        shader = variants[it.kind]
        if shader is not current:
            current = shader
            bind(shader)
        if white is not None:
            shader.uniform_sampler("shd_albedo_tex", it.tex if it.tex is not None else white)
        it.draw(shader)
