"""The draw's shader variants: ``GPUShader``s made from ``shading.shader_source`` and cached per variant.

A variant is (order, exp method, display mode, blockers, volume, depth only, caps, rotate, table block,
unit V_s, tile lists); compile failures raise :class:`shading.shader_source.ShaderBuildError` with the GLSL
log pointer.
"""
import gpu

from ..shading import shader_source as src
from . import gpu_cull, gpu_skinning, shader_interface, volume_gpu

_shaders = {}


def _declare_common(info, defs, order, volume=False, caps=False, table_ubo=False, vis=True, skinned=False):
    """Resources shared by the shader variants (defines, uniform blocks, the receiver's vertex attributes;
    ``skinned``: ``gpu_skinning``'s)."""
    for name, value in defs.items():
        info.define(name, value)
    info.typedef_source(src.typedefs(order, volume, caps) + (src.table_typedef() if table_ubo else "")
                        + (gpu_skinning.typedef() if skinned else ""))
    if skinned:                                       # SHD_SKINNED: gpu_skinning's resources
        gpu_skinning.declare(info)
    if caps:
        info.uniform_buf(src.CAPS_UBO_SLOT, "ShdCaps", "shd_caps")
    if table_ubo:
        info.uniform_buf(src.TABLE_UBO_SLOT, "ShdTable", "shd_table")
    shader_interface.declare_receiver(info)
    info.uniform_buf(0, "ShdScene", "shd_scene")
    info.uniform_buf(1, "ShdSpheres", "shd_spheres")
    for a in range(src.VERTEX_VIS_SLOTS if vis else 0):
        info.vertex_in(3 + a, "VEC4", "vis%d" % a)
    info.fragment_out(0, "VEC4", "frag_color")


def get_shader(order, exp_method, display_mode, blockers, volume=False, depth_only=False, caps=False,
               rotate=False, table_ubo=False, unit_vs=False, tiles=False, skinned=False):
    """Compiled shader of one variant (cached). Raises ShaderBuildError with a plain message.

    ``caps``: the cap model of the distant light (``ShdCaps`` block, SHADED display only); ``rotate``: the
    vertex shader rotates self-baked (object-space) PRT to world (only receivers that need it use it).
    ``depth_only``: the pre-pass (the same vertex shader as the shading variant with this ``rotate``, so
    that the EQUAL depth test holds; empty fragment). ``table_ubo``: the blocker table's one opacity row
    comes from the ``ShdTable`` block instead of the row-set texture (``DrawSettings.table_ubo``).
    ``unit_vs``: receivers without a PRT bake that sample no volume (V_s = 1; ``shader_source.defines``);
    its depth twin shares its vertex shader. ``tiles``: the spheres come from the GPU tile cull's lists.
    ``skinned``: the vertex shader skins the receiver (``SHD_SKINNED``, ``gpu_skinning``)."""
    if display_mode == "PLAIN" or depth_only:
        blockers = volume = False
    caps = bool(caps) and display_mode == "SHADED" and not depth_only
    unit_vs = bool(unit_vs) and display_mode != "PLAIN"
    rotate = bool(rotate) and not unit_vs
    table_ubo = bool(table_ubo) and blockers and display_mode != "PLAIN"
    tiles = bool(tiles) and blockers and not depth_only
    skinned = bool(skinned)
    key = (order, exp_method, display_mode, blockers, volume, depth_only, caps, rotate, table_ubo, unit_vs, tiles,
           skinned)
    if key in _shaders:
        return _shaders[key]
    defs = src.defines(order, exp_method, display_mode, blockers, volume, caps, rotate, table_ubo, unit_vs,
                       tiles=tiles)
    info = gpu.types.GPUShaderCreateInfo()
    _declare_common(info, defs, order, volume and not depth_only, caps, table_ubo, vis=not unit_vs, skinned=skinned)
    info.vertex_out(shader_interface.receiver_interface("shd_iface_%d" % len(_shaders), vis=not unit_vs))
    info.vertex_source((gpu_skinning.vertex_source() if skinned else "") + src.vertex_source())
    if depth_only:
        info.fragment_source(src.depth_fragment_source())
    else:
        info.sampler(0, "FLOAT_2D", "shd_albedo_tex")
        if blockers and display_mode != "PLAIN" and not table_ubo:
            info.sampler(1, "FLOAT_2D", "shd_blocker_table")
        if tiles:
            gpu_cull.declare_lists(info)
        if volume and display_mode != "PLAIN":
            volume_gpu.add_to_create_info(info, src.VOLUME_SAMPLER_SLOT, src.VOLUME_UBO_SLOT, with_typedef=False)
        info.fragment_source(src.fragment_source(order, blockers, volume, display_mode))
    try:
        shader = gpu.shader.create_from_info(info)
    except Exception as exc:  # Blender raises a bare Exception; the GLSL log goes to stderr
        raise src.ShaderBuildError("SH shader (order %d, %s%s) failed to compile: %s (GLSL log on the console)"
                                   % (order, exp_method, ", depth" if depth_only else "", exc)) from exc
    _shaders[key] = shader
    return shader


def clear_caches():
    """Drop every compiled variant (file load, add-on reload)."""
    _shaders.clear()
