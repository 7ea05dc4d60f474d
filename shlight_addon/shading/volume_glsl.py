"""GLSL sampling of SH probe volumes, and the texture layout it reads (numpy only, no ``gpu`` import).

GPU form of :func:`..bake.probe_volume.sample_volumes`, same arithmetic: smallest containing box wins
(the upload sorts volumes by world volume), trilinear over valid corners with renormalised weights, a cell
without valid corners interpolates the corners' nearest valid probes, outside every box the unshadowed
vector ``(sqrt(4 pi), 0, ...)``. Fetches use ``texelFetch`` (no hardware filtering), so results match numpy
to float32 rounding.

Limits: at most :data:`MAX_VOLUMES` volumes per shader (the smallest ones are kept); one order per shader
(grids of other orders are zero-padded or truncated at upload).

Layout of one volume (:func:`volume_texture_data`): a 3D ``RGBA32F`` texture of size
``(nx * T, ny, nz)`` with ``T = ceil((K + 1) / 4)`` texels per probe. Probe ``[i, j, k]`` occupies texels
``x = i*T .. i*T + T-1`` at ``(y, z) = (j, k)``; its float record is ``[c_0 .. c_{K-1}, valid, 0 ...]``
(``valid`` 1 or 0), the coefficients being the *filled* ones (an invalid probe carries its nearest valid
probe's vector, used only by cells with no valid corner). numpy shape ``(nz, ny, nx*T, 4)``, x fastest.

Uniform block :data:`BLOCK` (:mod:`.ubo_layout`, std140), GLSL type ``ShlVolumeBlock``, instance ``shl_vol``:
``mat4 world_to_box[MAX_VOLUMES]`` (world -> box ``[-1, 1]^3``), ``vec4 resolution[MAX_VOLUMES]`` (xyz probes
per axis), ``vec4 info`` (x = number of volumes in use).

Samplers ``shl_vol_tex0 .. shl_vol_tex{MAX_VOLUMES-1}`` (``FLOAT_3D``); unused ones get a dummy texture.
"""
from math import ceil

import numpy as np

from ..bake.probe_volume import INSIDE_EPS
from ..sh.basis import SQRT_4PI, check_order, sh_count
from ..small_linalg import inv4
from .ubo_layout import Block, Field

MAX_VOLUMES = 4
UBO_TYPE = "ShlVolumeBlock"
UBO_NAME = "shl_vol"
SAMPLER_PREFIX = "shl_vol_tex"
BLOCK = Block(UBO_TYPE, [Field("world_to_box", "mat4", MAX_VOLUMES), Field("resolution", "vec4", MAX_VOLUMES),
                         Field("info", "vec4")])


def texels_per_probe(order):
    """``T = ceil((K + 1) / 4)``: RGBA texels holding one probe record (K coefficients and the valid flag)."""
    return int(ceil((sh_count(order) + 1) / 4.0))


def sampler_names():
    return ["%s%d" % (SAMPLER_PREFIX, i) for i in range(MAX_VOLUMES)]


def volume_texture_data(grid, order=None):
    """Texture data of one :class:`ProbeGrid`: ``(nz, ny, nx*T, 4) float32`` in the layout above.

    ``order`` (default the grid's): coefficients beyond the grid's order are 0, beyond ``order`` dropped.
    """
    order = check_order(order or grid.order)
    k = sh_count(order)
    t = texels_per_probe(order)
    nx, ny, nz = (int(n) for n in grid.resolution)
    filled = grid.filled_coeffs()
    record = np.zeros((nx, ny, nz, 4 * t), dtype=np.float32)
    kk = min(k, filled.shape[-1])
    record[..., :kk] = filled[..., :kk]
    record[..., k] = grid.valid.astype(np.float32)
    # (nx, ny, nz, T, 4) -> (nz, ny, nx, T, 4) -> (nz, ny, nx*T, 4)
    return np.ascontiguousarray(record.reshape(nx, ny, nz, t, 4).transpose(2, 1, 0, 3, 4)).reshape(nz, ny, nx * t, 4)


def texture_size(grid, order=None):
    """``(width, height, depth)`` of the 3D texture of a grid."""
    order = check_order(order or grid.order)
    nx, ny, nz = (int(n) for n in grid.resolution)
    return nx * texels_per_probe(order), ny, nz


def ordered_grids(grids):
    """The grids the shader sees, in lookup order: usable ones (some valid probe), smallest box first, at most
    :data:`MAX_VOLUMES`."""
    usable = [g for g in grids if g.valid.any()]
    return sorted(usable, key=lambda g: g.box_volume)[:MAX_VOLUMES]


def uniform_block_data(grids):
    """Bytes of :data:`BLOCK` for ``grids`` already in lookup order (:func:`ordered_grids`)."""
    grids = list(grids)[:MAX_VOLUMES]
    mats = np.zeros((MAX_VOLUMES, 4, 4))
    res = np.zeros((MAX_VOLUMES, 4))
    for i, g in enumerate(grids):
        mats[i] = inv4(g.matrix)
        res[i, :3] = g.resolution
    return BLOCK.pack({"world_to_box": mats, "resolution": res, "info": [len(grids), 0, 0, 0]})


def typedef_source():
    """GLSL struct of the uniform block (pass to ``GPUShaderCreateInfo.typedef_source``)."""
    return BLOCK.glsl()


def library_source(order):
    """GLSL functions: ``void shl_volume_sample(vec3 world_pos, out float v[K])`` for SH ``order``.

    Needs the uniform block ``shl_vol`` and the samplers of :func:`sampler_names` declared in the
    create-info (see ``blender/volume_gpu.py``). Defines ``SHL_VOL_K`` (= K).
    """
    order = check_order(order)
    k = sh_count(order)
    t = texels_per_probe(order)
    lines = [
        "#define SHL_VOL_K %d" % k,
        "#define SHL_VOL_T %d" % t,
        "bool shl_volume_try(sampler3D tex, mat4 w2b, vec3 res, vec3 world_pos, inout float v[SHL_VOL_K])",
        "{",
        "  vec3 local = (w2b * vec4(world_pos, 1.0)).xyz;",
        "  if (any(greaterThan(abs(local), vec3(%.9g)))) { return false; }" % (1.0 + INSIDE_EPS),
        "  vec3 u = (clamp(local, -1.0, 1.0) + 1.0) * 0.5 * (res - 1.0);",
        "  ivec3 i0 = clamp(ivec3(floor(u)), ivec3(0), ivec3(res + 0.5) - 2);",
        "  vec3 f = u - vec3(i0);",
        "  float acc[SHL_VOL_K];",
        "  float acc_fill[SHL_VOL_K];",
        "  for (int c = 0; c < SHL_VOL_K; c++) { acc[c] = 0.0; acc_fill[c] = 0.0; }",
        "  float wsum = 0.0;",
        "  for (int corner = 0; corner < 8; corner++) {",
        "    ivec3 b = ivec3((corner >> 2) & 1, (corner >> 1) & 1, corner & 1);",
        "    vec3 wv = mix(1.0 - f, f, vec3(b));",
        "    float w = wv.x * wv.y * wv.z;",
        "    ivec3 p = i0 + b;",
        "    int x0 = p.x * SHL_VOL_T;",
    ]
    for ti in range(t):
        lines.append("    vec4 t%d = texelFetch(tex, ivec3(x0 + %d, p.y, p.z), 0);" % (ti, ti))
    lines.append("    float wv_valid = w * t%d[%d];" % (k // 4, k % 4))
    for c in range(k):
        src = "t%d[%d]" % (c // 4, c % 4)
        lines.append("    acc[%d] += wv_valid * %s; acc_fill[%d] += w * %s;" % (c, src, c, src))
    lines += [
        "    wsum += wv_valid;",
        "  }",
        "  if (wsum > 1e-6) {",
        "    for (int c = 0; c < SHL_VOL_K; c++) { v[c] = acc[c] / wsum; }",
        "  } else {",
        "    for (int c = 0; c < SHL_VOL_K; c++) { v[c] = acc_fill[c]; }",
        "  }",
        "  return true;",
        "}",
        "",
        "void shl_volume_sample(vec3 world_pos, out float v[SHL_VOL_K])",
        "{",
        "  for (int c = 0; c < SHL_VOL_K; c++) { v[c] = 0.0; }",
        "  v[0] = %.9g;" % SQRT_4PI,
        "  int n = int(%s.info.x + 0.5);" % UBO_NAME,
    ]
    for i in range(MAX_VOLUMES):
        lines.append("  if (n > %d && shl_volume_try(%s%d, %s.world_to_box[%d], %s.resolution[%d].xyz, world_pos, v)) "
                     "{ return; }" % (i, SAMPLER_PREFIX, i, UBO_NAME, i, UBO_NAME, i))
    lines.append("}")
    return "\n".join(lines) + "\n"
