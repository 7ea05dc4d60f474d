"""GLSL sources of the unified SH shader (pure strings; the Blender layer builds the create-info).

All SH code comes from ONE generator, :func:`sh.glsl.glsl_library` (``shl_basis``, ``shl_add_rotated_zonal``,
``shl_triple``, ``shl_dot``, ``shl_blocker_zonal_row``, ``shl_exp_hde`` / ``shl_exp_ol``), and the volume lookup
from :func:`shading.volume_glsl.library_source` (``shl_volume_sample``). This module adds only what is
specific to the shader: the cap zonal closed form (:func:`sh.zonal.cap_zonal`) for local lights, the
clamped-cosine constants and the table-block lookup (generated for an order); the vertex and fragment
``main`` functions are the files under ``shading/glsl/`` (``glsl_files``).

The fragment shader mirrors :mod:`shading.reference` step by step:
V_s (PRT varyings, object-space self bakes rotated to world per vertex; times the volume sample at the
pixel for Static-moving / Dynamic receivers) -> V_b (spheres: clip, table log, zonal rotation, sum, exp)
-> ``vis = V_s * V_b`` -> ``colour = albedo/pi (<vis * H(n), L_distant> + sum_i L_i E_i s_i [+ caps])``:
L_distant = world + suns (uniform); point/area lights are caps per pixel with the exact unshadowed cap
irradiance E_i (``shd_cap_irradiance`` = ``lighting.cap_irradiance``) times the unblocked fraction of the
light's cap by the clipped sphere caps (``shd_cap_overlap`` = ``reference.cap_overlap``), blockers only:
V_s is "the ray escapes the scene" visibility,
which would black out a lamp hanging inside a room (every ray from a wall towards it goes on to hit the
opposite wall).
Cap model (``SHD_CAPS``, ``lighting.Lighting.cap_model``; ``reference.distant_caps_light`` and
``reference.world_cells_light``): suns lit like the local lights times the sharpened static fraction
``clamp(0.5 + k (V_s(d) - 0.5), 0, 1)``, the world as up to ``MAX_CELLS`` cells lit the same way times the
blocker ratio ``<V_s V_b, T(n)> / <V_s, T(n)>`` (computed as sums over the cells of ``w_j L_j cos_j V(w_j)``,
the same quantity); the cells' basis values are precomputed in the ``ShdCaps`` block (:func:`caps_array`).

Resources (declared by ``blender/shader_variants.py``, names fixed here):
push constants ``MAT4 shd_view_projection, MAT4 shd_model``; UBOs ``ShdScene shd_scene`` (slot 0),
``ShdSpheres shd_spheres`` (slot 1), ``ShdObject shd_object`` (slot 2), ``ShlVolumeBlock shl_vol`` (slot 3,
with volumes), ``ShdCaps shd_caps`` (slot 4, cap model), ``ShdTable shd_table`` (slot 5, ``SHD_TABLE_UBO``: the frame's
spheres share one opacity); samplers ``shd_albedo_tex`` (0), ``shd_blocker_table`` (1, with blockers, not with SHD_TABLE_UBO),
``shl_vol_tex0..3`` (2..5, with volumes), the tile cull's ``shd_tile_list`` / ``shd_tile_fold`` (11, 12,
``SHD_TILES``).
"""
from math import pi, sqrt

import numpy as np

from ..errors import ShaderBuildError
from ..sh.basis import check_order
from ..sh.glsl import _lit, glsl_library
from ..sh.tables import ALPHA_MAX
from ..sh.zonal import clamped_cosine_zonal
from . import draw_blocks, glsl_files, volume_glsl
from .draw_blocks import MAX_AREA_LIGHTS, MAX_CELLS, MAX_POINT_LIGHTS, MAX_SPHERES, MAX_SUNS, cell_vec4s  # noqa: F401

#: vec4 PRT attributes vis0..7: vis0..3 the 16 coefficients (order 4) of the side the triangle's winding
#: normal faces (``gl_FrontFacing``), vis4..7 those of the other side (two-sided bakes, ``receiver_cache.corner_sides``)
VERTEX_VIS_SLOTS = 8
#: first sampler slot and UBO slot of the volume resources
VOLUME_SAMPLER_SLOT = 2
VOLUME_UBO_SLOT = 3
CAPS_UBO_SLOT = 4
#: ``ShdTable``: the blocker table's one opacity row of the frame as a uniform block (``SHD_TABLE_UBO``)
TABLE_UBO_SLOT = 5
DISPLAY_MODES = ("SHADED", "VISIBILITY", "PLAIN")
#: pixels per side of a tile of the GPU tile cull (``tile_cull.TILE``)
TILE_SIZE = 16
#: sampler slots of the tile cull's list and fold textures (``SHD_TILES``)
TILE_LIST_SAMPLER_SLOT = 11
TILE_FOLD_SAMPLER_SLOT = 12


#: sphere groups per tile layer of the tile cull (curved layers: far spheres folded per group, each group's cone
#: tested against the pixel's tangent plane)
TILE_GROUPS = 8
#: the widest cone (half-angle, radians) of a group seen from its tile layer
TILE_GROUP_MAX_HALF = 0.3
#: a curved layer (normal cone wider than tile_cull.FOLD_MAX_HALF) folds a sphere only where its radius is at
#: most this fraction of the sphere's distance (flat layers: tile_cull.PARALLAX)
TILE_CURVED_PARALLAX = 0.1
#: folded spheres get a gradient where the tile's radius is at least this fraction of their distance
TILE_GRAD_MIN = 0.02


def fold_stride(order):
    """Texels of one fold record of the tile cull's fold texture: two header texels (the tile's centre; a
    group's cone and members), the folded log-SH and its gradient along x, y, z (``ceil(K / 4)`` texels each)."""
    return 2 + 4 * cell_vec4s(order)


def tile_defines(order):
    """Defines of the tile lists shared by the compute pass and the SHD_TILES shading variant."""
    return {"SHD_TILE": str(TILE_SIZE), "SHD_LIST_STRIDE": str(1 + MAX_SPHERES // 4),
            "SHD_MAX_SPHERES": str(MAX_SPHERES), "SHD_FOLD_VEC": str(cell_vec4s(order)),
            "SHD_FOLD_STRIDE": str(fold_stride(order)), "SHD_GROUPS": str(TILE_GROUPS),
            "SHD_FOLD_ROWS": str(1 + TILE_GROUPS), "SHD_GROUP_MAX_HALF": _lit(TILE_GROUP_MAX_HALF),
            "SHD_CURVED_PARALLAX": _lit(TILE_CURVED_PARALLAX), "SHD_GRAD_MIN": _lit(TILE_GRAD_MIN)}


def glsl_shader_extras(order):
    """Cap zonal and clamped-cosine lobe on top of :func:`sh.glsl.glsl_library` (same SHL_* names).

    ``void shd_cap_zonal(float alpha, out float z[SHL_N])``: zonal SH of the cap of half-angle alpha
    (closed form of :func:`sh.zonal.cap_zonal`, Legendre recurrence); ``SHD_COS_ZONAL[SHL_N]``: zonal
    coefficients of ``max(0, cos)`` (:func:`sh.zonal.clamped_cosine_zonal`).
    """
    cc = np.asarray(clamped_cosine_zonal(order), dtype=np.float64).reshape(order)
    return "\n".join([
        "const float SHD_COS_ZONAL[SHL_N] = float[SHL_N](%s);" % ", ".join(_lit(v) for v in cc),
        "void shd_cap_zonal(float alpha, out float zc[SHL_N]) {",
        "  float c = cos(alpha);",
        "  float p[SHL_N + 1];",
        "  p[0] = 1.0; p[1] = c;",
        "  for (int l = 1; l < SHL_N; l++) { p[l + 1] = (float(2 * l + 1) * c * p[l] - float(l) * p[l - 1]) / float(l + 1); }",
        "  zc[0] = %s * (1.0 - c);" % _lit(sqrt(pi)),
        "  for (int l = 1; l < SHL_N; l++) { zc[l] = sqrt(%s / float(2 * l + 1)) * (p[l - 1] - p[l + 1]); }" % _lit(pi),
        "}",
        "void shd_zero(out float f[SHL_K]) { for (int i = 0; i < SHL_K; i++) { f[i] = 0.0; } }",
        "#ifdef SHD_TABLE_UBO",
        "/* shl_blocker_zonal_row for a frame whose spheres share one opacity: the row from a uniform block",
        "   (same arithmetic; on llvmpipe two block reads cost far less than two texelFetch) */",
        "void shd_table_zonal(float alpha, out float z[SHL_N]) {",
        "  float fx = clamp(alpha / %s, 0.0, 1.0) * float(SHL_TABLE_N_ALPHA - 1);" % _lit(ALPHA_MAX),
        "  int ia = min(int(floor(fx)), SHL_TABLE_N_ALPHA - 2);",
        "  float ta = fx - float(ia);",
        "  vec4 v = mix(shd_table.row[ia], shd_table.row[ia + 1], ta);",
        "  for (int l = 0; l < SHL_N; l++) { z[l] = v[l]; }",
        "}",
        "#endif",
    ])


def typedefs(order, volume=False, caps=False):
    """UBO struct declarations (``draw_blocks``: ShdScene, ShdSpheres, ShdObject), plus the volume block's
    when ``volume`` and the cap model's (:func:`caps_typedef`) when ``caps``."""
    own = draw_blocks.scene_block(order).glsl() + draw_blocks.SPHERES.glsl() + draw_blocks.OBJECT.glsl()
    return own + (volume_glsl.typedef_source() if volume else "") + (caps_typedef(order) if caps else "")


def table_typedef():
    """``ShdTable`` (``draw_blocks.TABLE``): the blocker log table at the frame's one opacity."""
    return draw_blocks.TABLE.glsl()


def caps_typedef(order):
    """``ShdCaps`` of ``order`` (``draw_blocks.caps_block``)."""
    return draw_blocks.caps_block(order).glsl()


def caps_array(lighting, order):
    """``(rows, 4)`` float32 contents of the ``ShdCaps`` block (``draw_blocks.pack_caps``)."""
    return np.frombuffer(bytearray(draw_blocks.pack_caps(lighting, order)), np.float32).reshape(-1, 4)


def defines(order, exp_method="HDE", display_mode="SHADED", blockers=True, volume=False, caps=False,
            rotate=False, table_ubo=False, unit_vs=False, tiles=False):
    """``{name: value}`` preprocessor defines of one shader variant (the SHL_* ones come with the library).
    ``tiles``: the spheres come from the GPU tile cull's lists (``shading/tile_cull.py``, ``SHD_TILES``).
    ``unit_vs``: the variant for receivers with no PRT bake that sample no volume (V_s = 1: no visibility
    attributes or varyings, and the cap model's static fractions, 1, are not computed)."""
    order = check_order(order, 2, 4)
    d = {"SHD_PI": _lit(pi), "SHD_MIN_CAP": _lit(np.radians(0.5))}
    if display_mode not in DISPLAY_MODES:
        raise ShaderBuildError("unknown display mode %r (one of %s)" % (display_mode, ", ".join(DISPLAY_MODES)))
    if display_mode == "VISIBILITY":
        d["SHD_DISPLAY_VISIBILITY"] = "1"
    if blockers:
        if exp_method not in ("HDE", "OL"):
            raise ShaderBuildError("unknown exponentiation method %r (HDE or OL)" % (exp_method,))
        d["SHD_BLOCKERS"] = "1"
        d["SHD_EXP"] = "shl_exp_hde" if exp_method == "HDE" else "shl_exp_ol"
        if table_ubo:
            d["SHD_TABLE_UBO"] = "1"
        if tiles:
            d["SHD_TILES"] = "1"
            d.update(tile_defines(order))
    if volume:
        d["SHD_VOLUME"] = "1"
    if unit_vs:
        d["SHD_UNIT_VS"] = "1"
    elif rotate:
        d["SHD_ROTATE_PRT"] = "1"
    if caps and display_mode == "SHADED":
        d["SHD_CAPS"] = "1"
        d["SHD_CELL_VEC"] = str(cell_vec4s(order))
    return d


def fragment_source(order, blockers=True, volume=False, display_mode="SHADED"):
    """Fragment source: the SH library, the extras, the surface functions, the volume lookup (when ``volume``),
    the sphere lists' access (``glsl/tile_lists.glsl``), the cap overlap and the main (``glsl/draw_fragment.glsl``;
    PLAIN: ``glsl/plain_fragment.glsl``)."""
    order = check_order(order, 2, 4)
    parts = [glsl_library(order), glsl_shader_extras(order), glsl_files.source("draw_surface.glsl")]
    if display_mode == "PLAIN":
        return "\n".join(parts + [glsl_files.source("plain_fragment.glsl")])
    if volume:
        parts.append(volume_glsl.library_source(order))
    parts += [glsl_files.source("tile_lists.glsl"), cap_overlap_source(), glsl_files.source("draw_fragment.glsl")]
    return "\n".join(parts)


def cap_overlap_source():
    """``shd_cap_overlap(l, s1, hv1, u, s2)`` (``glsl/cap_overlap.glsl``): the solid angle of the intersection
    of two caps, ``reference.cap_overlap`` in a vector form without trigonometry but three ``atan`` (llvmpipe
    spends most of a shadowed pixel's sun loop on the angle form's ~20 transcendentals). Cap 1 (a light): unit
    centre ``l``, ``sin`` and ``1 - cos`` of its half-angle; cap 2 (a sphere): unit centre ``u`` and the sine
    of its half-angle (both at most 90 degrees). Needs ``SHD_PI``."""
    return glsl_files.source("cap_overlap.glsl")


def vertex_source():
    """The vertex shader (``glsl/draw_vertex.glsl``); it rotates self-baked PRT only when ``SHD_ROTATE_PRT`` is
    defined (a separate variant: llvmpipe runs masked branches anyway). The depth pre-pass uses the very same
    source with the same defines: the shading pass tests depth EQUAL, and GLSL only promises identical
    gl_Position from identical code (a position-only pre-pass shader would need ``invariant``, whose
    support through Blender's Metal translation is not verified here)."""
    return glsl_files.source("draw_vertex.glsl")


def depth_fragment_source():
    """The depth pre-pass's fragment shader (``glsl/depth_fragment.glsl``)."""
    return glsl_files.source("depth_fragment.glsl")
