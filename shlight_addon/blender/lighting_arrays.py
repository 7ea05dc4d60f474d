"""Blender world, lights and materials to plain data for the SH shading (the only reader of them).

* :func:`scene_lighting` -> ``shading.lighting.Lighting`` (world SH + suns, or under the cap model world
  cells + cap suns; point and area lights), in Blender/Cycles units; the world image's SH and cells are
  cached per image (name, file, size, pixel checksum).
* :func:`material_albedo` -> :class:`Albedo`: the Principled BSDF (or Diffuse BSDF) base colour value
  or, when an Image Texture feeds it, the image pixels (sampled through the mesh UVs by the shader).

Unsupported node set-ups fall back to a documented approximation and are listed in ``warnings``.
"""
from dataclasses import dataclass, field
from math import pi

import numpy as np

from ..errors import ShlightError
from ..shading import lighting as shl
from . import compat

_world_cache = {}  # ("sh", image key, order) -> (K, 3) SH; ("cells", image key, count) -> WorldCells (strength 1)

#: world cells of the cap model (``shading.shader_source.MAX_CELLS`` at most)
WORLD_CELLS = 64
#: lighting models (``Scene.shlight.light_model``)
LIGHT_MODELS = ("CAPS", "SH")


@dataclass
class Albedo:
    """Diffuse albedo of a material: ``color`` (3,) linear RGB; ``image`` a bpy Image or None (then the
    colour is multiplied by the image sampled through ``uv_map`` (name or '' for the active one))."""

    color: np.ndarray
    image: object = None
    uv_map: str = ""


@dataclass
class LightingReport:
    lighting: object
    warnings: list = field(default_factory=list)


def _image_key(image):
    w, h = image.size
    n = w * h * image.channels
    pix = np.empty(n, dtype=np.float32)
    image.pixels.foreach_get(pix)
    step = max(1, n // 4096)
    return (image.name, image.filepath, w, h, float(np.sum(pix[::step], dtype=np.float64))), pix


def image_pixels(image):
    """Linear float pixels ``(H, W, C)`` of a bpy Image, row 0 at the bottom."""
    w, h = image.size
    if w == 0 or h == 0:
        raise ShlightError("image %r has no pixels (missing file?)" % image.name)
    pix = np.empty(w * h * image.channels, dtype=np.float32)
    image.pixels.foreach_get(pix)
    return pix.reshape(h, w, image.channels)


def _world_source(world, warnings):
    """What the world's background emits: ``None`` (black), ``("color", rgb (3,))`` or
    ``("image", key, pixels (H, W, C), strength, rotation)`` (an equirect Environment Texture; key for caches;
    ``rotation`` None or the ``(3, 3)`` of a world Mapping node, :func:`_mapping_rotation`)."""
    if world is None:
        return None
    if compat.shader_nodes(world) is None:
        return ("color", np.array(world.color[:3], dtype=np.float64))
    out = None
    for node in world.node_tree.nodes:
        if node.type == "OUTPUT_WORLD" and node.is_active_output and node.inputs["Surface"].links:
            out = node
            break
    if out is None:
        return None
    bg = out.inputs["Surface"].links[0].from_node
    if bg.type != "BACKGROUND":
        warnings.append("world surface is a %s node, not Background: treated as black" % bg.type)
        return None
    strength = float(bg.inputs["Strength"].default_value)
    if bg.inputs["Strength"].links:
        warnings.append("world strength is driven by nodes: its default value is used")
    col_in = bg.inputs["Color"]
    if not col_in.links:
        return ("color", np.array(col_in.default_value[:3], dtype=np.float64) * strength)
    src = col_in.links[0].from_node
    if src.type == "TEX_ENVIRONMENT" and src.image is not None:
        if src.projection != "EQUIRECTANGULAR":
            warnings.append("environment projection %s is not supported: treated as equirectangular"
                            % src.projection)
        rotation = _mapping_rotation(src.inputs["Vector"], warnings)
        key, pix = _image_key(src.image)
        w, h = src.image.size
        if w == 0 or h == 0:
            raise ShlightError("world image %r has no pixels (missing file?)" % src.image.name)
        return ("image", key, pix.reshape(h, w, src.image.channels), strength, rotation)
    if src.type == "RGB":
        return ("color", np.array(src.outputs[0].default_value[:3], dtype=np.float64) * strength)
    warnings.append("world colour comes from a %s node: its input default is used" % src.type)
    return ("color", np.array(col_in.default_value[:3], dtype=np.float64) * strength)


def _euler_xyz(angles):
    """``(3, 3)`` rotation of Blender's XYZ Euler angles (``Rz @ Ry @ Rx``, as mathutils and Cycles)."""
    (cx, cy, cz), (sx, sy, sz) = np.cos(angles), np.sin(angles)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _mapping_rotation(vector_input, warnings):
    """``R (3, 3)`` with which the environment texture is looked up at ``R d`` for the view direction ``d``
    (a Mapping node between the world's generated coordinates and the texture), or None (no mapping).

    Handled: Texture Coordinate (Generated, or none) -> Mapping (Point / Vector / Normal: its rotation; Texture:
    the inverse) -> Environment Texture, with unit (or uniform) scale and, for Point / Texture, no location
    (a location does not move a direction rigidly); other set-ups are ignored with a warning."""
    if not vector_input.links:
        return None
    node = vector_input.links[0].from_node
    if node.type == "TEX_COORD" and vector_input.links[0].from_socket.name == "Generated":
        return None
    if node.type != "MAPPING":
        warnings.append("environment texture vector comes from a %s node: ignored" % node.type)
        return None
    inputs = node.inputs
    src_in = inputs["Vector"]
    if src_in.links and not (src_in.links[0].from_node.type == "TEX_COORD"
                             and src_in.links[0].from_socket.name == "Generated"):
        warnings.append("the world mapping's vector is not the generated coordinate: mapping ignored")
        return None
    if any(inputs[name].links for name in ("Location", "Rotation", "Scale") if name in inputs):
        warnings.append("the world mapping is driven by nodes: mapping ignored")
        return None
    scale = np.array(inputs["Scale"].default_value[:]) if "Scale" in inputs else np.ones(3)
    if not (np.all(scale > 0) and np.ptp(scale) <= 1e-6 * np.max(np.abs(scale))):
        warnings.append("the world mapping's scale is not uniform: its rotation alone is used")
    if node.vector_type in ("POINT", "TEXTURE") and np.any(np.array(inputs["Location"].default_value[:]) != 0.0):
        warnings.append("the world mapping's location is ignored (a direction has no position)")
    rot = _euler_xyz(np.array(inputs["Rotation"].default_value[:], dtype=np.float64))
    return rot.T if node.vector_type == "TEXTURE" else rot


def _rotated(value, kind, rotation):
    """World data of :func:`_from_source` for a texture looked up at ``rotation @ d``: the radiance seen at
    ``d`` is the unrotated one at ``R d``, so cells move to ``R^T u`` and the SH turn by ``R^T``."""
    if rotation is None:
        return value
    if kind == "cells":
        return shl.WorldCells(value.dirs @ rotation, value.solid, value.radiance)
    from ..sh.rotation import SHRotation
    order = int(round(np.sqrt(value.shape[0])))
    return SHRotation(rotation.T, order).apply_channels(value)


#: per kind of world data: (from a constant colour, from an image at strength 1, scaled by the strength)
_FROM_SOURCE = {
    "sh": (shl.constant_sh, shl.project_blender_equirect, lambda sh, strength: sh * strength),
    "cells": (shl.world_cells_constant, shl.world_cells_equirect,
              lambda c, strength: shl.WorldCells(c.dirs, c.solid, c.radiance * strength)),
}


def _from_source(source, kind, arg):
    """World data of ``kind`` 'sh' (``arg`` = order: (K, 3) SH) or 'cells' (``arg`` = count: WorldCells)
    from a :func:`_world_source`; image results are cached per image key at strength 1."""
    constant, from_image, scaled = _FROM_SOURCE[kind]
    if source is None:
        return constant(np.zeros(3), arg)
    if source[0] == "color":
        return constant(source[1], arg)
    _, key, pix, strength, rotation = source
    value = _world_cache.get((kind, key, arg))
    if value is None:
        value = _world_cache[(kind, key, arg)] = from_image(pix, arg)
    return _rotated(scaled(value, strength), kind, rotation)


def world_sh(world, order, warnings=None):
    """RGB SH ``(K, 3)`` of a world's background radiance (colour or Environment Texture) x strength."""
    warnings = [] if warnings is None else warnings
    return _from_source(_world_source(world, warnings), "sh", order)


def _light_color(light):
    return np.array(light.color[:3], dtype=np.float64) * float(light.energy)


def scene_lighting(scene, depsgraph, order, model=None):
    """Lighting of the evaluated scene (``shading.lighting.Lighting``), point/area lights as lists.

    ``model`` (default ``scene.shlight.light_model``): 'SH' = world + suns as one SH vector; 'CAPS' = the
    cap model (``lighting.cap_model_lighting``: the world as ``WORLD_CELLS`` cells, up to
    ``shader_source.MAX_SUNS`` suns as caps; further suns go into the SH part, with a warning).
    Spot lights are treated as point lights (cone ignored) and reported in ``warnings``.
    """
    warnings = []
    if model is None:
        model = scene.shlight.light_model
    if model not in LIGHT_MODELS:
        raise ShlightError("unknown light model %r (one of %s)" % (model, ", ".join(LIGHT_MODELS)))
    source = _world_source(scene.world, warnings)
    distant = _from_source(source, "sh", order)
    suns, points, areas = [], [], []
    for inst in depsgraph.object_instances:
        ob = inst.object
        if ob.type != "LIGHT":
            continue
        light = ob.data
        m = np.array(inst.matrix_world, dtype=np.float64)
        if light.type == "SUN":
            direction = m[:3, 2] / max(np.linalg.norm(m[:3, 2]), 1e-12)  # sun shines along local -Z
            suns.append(shl.SunLight(direction, float(light.angle), _light_color(light)))
        elif light.type in ("POINT", "SPOT"):
            if light.type == "SPOT":
                warnings.append("spot light %s is lit as a point light (no cone)" % ob.name)
            points.append(shl.PointLight(m[:3, 3].copy(), float(light.shadow_soft_size), _light_color(light)))
        elif light.type == "AREA":
            sx = float(light.size) * np.linalg.norm(m[:3, 0])
            sy = float(light.size_y if light.shape in ("RECTANGLE", "ELLIPSE") else light.size) * np.linalg.norm(m[:3, 1])
            area = sx * sy * (pi / 4 if light.shape in ("DISK", "ELLIPSE") else 1.0)
            normal = -m[:3, 2] / max(np.linalg.norm(m[:3, 2]), 1e-12)
            areas.append(shl.AreaLight(m[:3, 3].copy(), normal, area, _light_color(light)))
    if model == "CAPS":
        from ..shading.shader_source import MAX_SUNS
        if len(suns) > MAX_SUNS:
            warnings.append("%d suns: %d are lit as caps, the rest through SH" % (len(suns), MAX_SUNS))
        lit = shl.cap_model_lighting(order, _from_source(source, "cells", WORLD_CELLS), suns[:MAX_SUNS], points,
                                     areas, distant)
        lit.full_sh = shl.distant_lighting(order, distant, suns)
        lit.distant = shl.distant_lighting(order, None, suns[MAX_SUNS:])
        return LightingReport(lit, warnings)
    distant = shl.distant_lighting(order, distant, suns)
    return LightingReport(shl.Lighting(order, distant, points, areas), warnings)


def _principled(material):
    if compat.shader_nodes(material) is None:
        return None
    for node in material.node_tree.nodes:
        if node.type == "OUTPUT_MATERIAL" and node.is_active_output and node.inputs["Surface"].links:
            shader = node.inputs["Surface"].links[0].from_node
            if shader.type in ("BSDF_PRINCIPLED", "BSDF_DIFFUSE"):
                return shader
            return None
    return None


def material_albedo(material):
    """:class:`Albedo` of a material (Principled/Diffuse base colour, its linked Image Texture if any).

    No material or another surface shader: the viewport diffuse colour (``material.diffuse_color``) or
    0.8 grey (Blender's default).
    """
    if material is None:
        return Albedo(np.array([0.8, 0.8, 0.8]))
    shader = _principled(material)
    if shader is None:
        return Albedo(np.array(material.diffuse_color[:3], dtype=np.float64))
    sock = shader.inputs["Base Color"] if "Base Color" in shader.inputs else shader.inputs["Color"]
    if sock.links:
        src = sock.links[0].from_node
        if src.type == "TEX_IMAGE" and src.image is not None:
            uv = ""
            vec = src.inputs["Vector"]
            if vec.links and vec.links[0].from_node.type == "UVMAP":
                uv = vec.links[0].from_node.uv_map
            return Albedo(np.ones(3), src.image, uv)
        if src.type == "RGB":
            return Albedo(np.array(src.outputs[0].default_value[:3], dtype=np.float64))
    return Albedo(np.array(sock.default_value[:3], dtype=np.float64))
