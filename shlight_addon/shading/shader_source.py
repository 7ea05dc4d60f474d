"""GLSL sources of the unified SH shader (pure strings; the Blender layer builds the create-info).

The fragment shader mirrors :mod:`shading.reference` step by step:
V_s (PRT varyings, rotated to world per vertex, and/or the volume) -> V_b (spheres: clip, table log,
zonal rotation, sum, exp) -> ``vis = V_s * V_b`` -> ``colour = albedo/pi <vis * H(n), L>`` where
``<vis * H, L> = <vis, H * L>`` (the Gaunt tensor is symmetric), L = world + suns (uniform) + point/area
light caps evaluated per pixel.

Generated code (straight-line, from the Python definitions so conventions cannot drift):
``shd_basis`` (:func:`sh.basis.eval_basis`'s recurrence), ``shd_triple`` (sparse :func:`sh.products.gaunt_tensor`),
``shd_cap_zonal`` (closed form of :func:`sh.zonal.cap_zonal`), the clamped cosine, and the log/exp part
(``shd_blocker_zonal`` on ``sh.tables.blocker_log_table(order).texture_data()``, ``shd_exp_ol`` /
``shd_exp_hde`` on ``sh.tables.ol_table(order)``, same thresholds as ``sh.logexp``).

Resources (declared by ``blender/draw.py``, names fixed here):
push constants ``MAT4 shd_view_projection, MAT4 shd_model``; UBOs ``ShdScene shd_scene`` (slot 0),
``ShdSpheres shd_spheres`` (slot 1), ``ShdObject shd_object`` (slot 2); samplers ``shd_albedo_tex``
(2D), ``shd_blocker_table`` and ``shd_ol_table`` (2D RGBA32F, when blockers are compiled in).
"""
from math import pi, sqrt

import numpy as np

from ..errors import ShlightError
from ..sh.basis import _k_lm, check_order, sh_index
from ..sh.products import gaunt_tensor
from ..sh.zonal import clamped_cosine_zonal

MAX_SPHERES = 256      # ShdSpheres: 2 vec4 per sphere -> 8 KiB (Vulkan guarantees 16 KiB UBOs)
MAX_POINT_LIGHTS = 16
MAX_AREA_LIGHTS = 8
VERTEX_VIS_SLOTS = 4   # vec4 PRT attributes shd_vis0..3 (16 coefficients, order 4)


class ShaderBuildError(ShlightError):
    """The shader could not be generated or compiled (message says why)."""


def _f(x):
    return repr(float(x)) if np.isfinite(x) else "0.0"


def glsl_basis(order):
    """``void shd_basis(vec3 d, out float y[SHD_K])``: real SH (CS phase) at unit d, flat index l*l+l+m."""
    lines = ["void shd_basis(vec3 d, out float y[SHD_K]) {",
             "  float x = d.x, yy = d.y, z = d.z;", "  float c0 = 1.0, s0 = 0.0;"]
    for m in range(1, order):
        lines.append("  float c%d = c%d * x - s%d * yy; float s%d = c%d * yy + s%d * x;"
                     % (m, m - 1, m - 1, m, m - 1, m - 1))
    q_mm = 1.0
    for m in range(order):
        if m > 0:
            q_mm = -q_mm * (2 * m - 1)
        for l in range(m, order):
            if l == m:
                expr = _f(q_mm)
            elif l == m + 1:
                expr = "z * %s" % _f((2 * m + 1) * q_mm)
            else:
                expr = "(%s * z * q%d_%d - %s * q%d_%d)" % (_f((2 * l - 1) / (l - m)), l - 1, m,
                                                            _f((l + m - 1) / (l - m)), l - 2, m)
            lines.append("  float q%d_%d = %s;" % (l, m, expr))
            k = _k_lm(l, m)
            if m == 0:
                lines.append("  y[%d] = %s * q%d_0;" % (sh_index(l, 0), _f(k), l))
            else:
                lines.append("  y[%d] = %s * q%d_%d * c%d;" % (sh_index(l, m), _f(sqrt(2) * k), l, m, m))
                lines.append("  y[%d] = %s * q%d_%d * s%d;" % (sh_index(l, -m), _f(sqrt(2) * k), l, m, m))
    lines.append("}")
    return "\n".join(lines)


def glsl_triple(order):
    """``void shd_triple(float a[SHD_K], float b[SHD_K], out float o[SHD_K])``: projected product
    ``o_i = sum_jk Gamma_ijk a_j b_k`` (entries grouped by the symmetric pair j <= k)."""
    t = gaunt_tensor(order)
    lines = ["void shd_triple(float a[SHD_K], float b[SHD_K], out float o[SHD_K]) {"]
    for i in range(t.K):
        sel = (t.sq_i == i)
        terms = []
        for j, k, v in zip(t.sq_j[sel], t.sq_k[sel], t.sq_value[sel]):
            if j == k:
                terms.append("%s * a[%d] * b[%d]" % (_f(v), j, k))
            else:  # fold of (j,k) and (k,j): (v/2) (a_j b_k + a_k b_j)
                terms.append("%s * (a[%d] * b[%d] + a[%d] * b[%d])" % (_f(v / 2), j, k, k, j))
        lines.append("  o[%d] = %s;" % (i, " + ".join(terms) if terms else "0.0"))
    lines.append("}")
    return "\n".join(lines)


def glsl_zonal(order):
    """Cap zonal (closed form), clamped cosine constants, zonal rotation and dot product."""
    cc = clamped_cosine_zonal(order)
    band = [l for l in range(order) for _ in range(2 * l + 1)]
    scale = ", ".join(_f(sqrt(4 * pi / (2 * l + 1))) for l in band)
    lines = [
        "const float SHD_ZSCALE[SHD_K] = float[SHD_K](%s);" % scale,
        "const int SHD_BAND[SHD_K] = int[SHD_K](%s);" % ", ".join(str(l) for l in band),
        "const float SHD_COS_ZONAL[SHD_N] = float[SHD_N](%s);" % ", ".join(_f(v) for v in cc),
        "void shd_cap_zonal(float alpha, out float zc[SHD_N]) {",
        "  float c = cos(alpha);",
        "  float p[SHD_N + 1];",
        "  p[0] = 1.0; p[1] = c;",
        "  for (int l = 1; l < SHD_N; l++) { p[l + 1] = (float(2 * l + 1) * c * p[l] - float(l) * p[l - 1]) / float(l + 1); }",
        "  zc[0] = %s * (1.0 - c);" % _f(sqrt(pi)),
        "  for (int l = 1; l < SHD_N; l++) { zc[l] = sqrt(%s / float(2 * l + 1)) * (p[l - 1] - p[l + 1]); }" % _f(pi),
        "}",
        "/* f += w * rotate(zonal z to axis d); y = shd_basis(d) precomputed */",
        "void shd_add_rotated(inout float f[SHD_K], float zc[SHD_N], float y[SHD_K], float w) {",
        "  for (int i = 0; i < SHD_K; i++) { f[i] += w * SHD_ZSCALE[i] * zc[SHD_BAND[i]] * y[i]; }",
        "}",
        "float shd_dot(float a[SHD_K], float b[SHD_K]) {",
        "  float s = 0.0;",
        "  for (int i = 0; i < SHD_K; i++) { s += a[i] * b[i]; }",
        "  return s;",
        "}",
    ]
    return "\n".join(lines)


VERTEX_MAIN = """
void main() {
  vec4 wp = shd_model * vec4(pos, 1.0);
  shd_world_pos = wp.xyz;
  mat3 nm = transpose(inverse(mat3(shd_model)));
  shd_world_nor = nm * nor;
  shd_uv = uv;
  float v[16];
  vec4 a0 = vis0, a1 = vis1, a2 = vis2, a3 = vis3;
  v[0] = a0.x; v[1] = a0.y; v[2] = a0.z; v[3] = a0.w; v[4] = a1.x; v[5] = a1.y; v[6] = a1.z; v[7] = a1.w;
  v[8] = a2.x; v[9] = a2.y; v[10] = a2.z; v[11] = a2.w; v[12] = a3.x; v[13] = a3.y; v[14] = a3.z; v[15] = a3.w;
  if (shd_object.flags.w > 0.5) {
    /* object-space PRT to world: block-diagonal SH rotation, band l is a (2l+1)^2 block in rot[] */
    float r[16];
    r[0] = v[0];
    int base = 0;
    for (int l = 1; l < 4; l++) {
      int n = 2 * l + 1, o = l * l;
      for (int i = 0; i < n; i++) {
        float s = 0.0;
        for (int j = 0; j < n; j++) {
          int e = base + i * n + j;
          s += shd_object.rot[e / 4][e % 4] * v[o + j];
        }
        r[o + i] = s;
      }
      base += n * n;
    }
    for (int i = 0; i < 16; i++) { v[i] = r[i]; }
  }
  shd_vis0 = vec4(v[0], v[1], v[2], v[3]); shd_vis1 = vec4(v[4], v[5], v[6], v[7]);
  shd_vis2 = vec4(v[8], v[9], v[10], v[11]); shd_vis3 = vec4(v[12], v[13], v[14], v[15]);
  gl_Position = shd_view_projection * wp;
}
"""

FRAGMENT_MAIN = """
#ifdef SHD_BLOCKERS
void shd_sphere_logs(vec3 p, vec3 n, inout float f[SHD_K], out bool any_used) {
  any_used = false;
  int count = int(shd_scene.counts.x);
  float receiver = shd_object.flags.z;
  for (int s = 0; s < count; s++) {
    vec4 sph = shd_spheres.sphere[s];
    vec4 info = shd_spheres.info[s];
    if (info.y == receiver && receiver >= 0.0) { continue; }  /* the receiver's own spheres */
    vec3 c = sph.xyz; float r = sph.w;
    vec3 v = c - p;
    float h = dot(v, n);
    float dist = length(v);
    if (h + r <= 0.0 || dist <= r) { continue; }
    vec3 c2 = c; float r2 = r;
    if (abs(h) < r) {
      vec3 foot = c - h * n;
      c2 = 0.5 * ((c + r * n) + foot);
      r2 = 0.5 * (r + h);
      if (h <= 0.0) {
        float d = sqrt(max(r * r - h * h, 0.0));
        r2 *= clamp((length(p - foot) - d) / max(d, 1e-12), 0.0, 1.0);
      }
    }
    if (r2 <= 0.0) { continue; }
    vec3 v2 = c2 - p;
    float d2 = length(v2);
    float alpha = asin(clamp(r2 / max(d2, 1e-12), 0.0, 1.0));
    float zc[SHD_N];
    shd_blocker_zonal(shd_blocker_table, alpha, info.x, zc);
    float y[SHD_K];
    shd_basis(v2 / max(d2, 1e-12), y);
    shd_add_rotated(f, zc, y, 1.0);
    any_used = true;
  }
}
#endif

void shd_local_lights(vec3 p, inout float lr[SHD_K], inout float lg[SHD_K], inout float lb[SHD_K]) {
  int np = int(shd_scene.counts.y);
  for (int i = 0; i < np; i++) {
    vec4 pl = shd_scene.point_pos[i];
    vec3 pw = shd_scene.point_power[i].rgb;
    vec3 v = pl.xyz - p;
    float d = max(length(v), 1e-6);
    float r = max(pl.w, 1e-4);
    float alpha = max(asin(min(1.0, r / d)), SHD_MIN_CAP);
    vec3 irr = pw / (4.0 * SHD_PI * max(d, r) * max(d, r));
    vec3 rad = irr / (SHD_PI * sin(alpha) * sin(alpha));
    float zc[SHD_N]; shd_cap_zonal(alpha, zc);
    float y[SHD_K]; shd_basis(v / d, y);
    shd_add_rotated(lr, zc, y, rad.r); shd_add_rotated(lg, zc, y, rad.g); shd_add_rotated(lb, zc, y, rad.b);
  }
  int na = int(shd_scene.counts.z);
  for (int i = 0; i < na; i++) {
    vec4 ap = shd_scene.area_pos[i];
    vec4 an = shd_scene.area_nor[i];
    vec3 pw = shd_scene.area_power[i].rgb;
    vec3 v = ap.xyz - p;
    float d = max(length(v), 1e-6);
    vec3 w = v / d;
    float cos_l = max(0.0, -dot(w, an.xyz));
    float solid = min(2.0 * SHD_PI, ap.w * cos_l / (d * d));
    float alpha = acos(clamp(1.0 - solid / (2.0 * SHD_PI), -1.0, 1.0));
    vec3 rad = pw / (4.0 * SHD_PI * max(ap.w, 1e-8));
    float zc[SHD_N]; shd_cap_zonal(alpha, zc);
    float y[SHD_K]; shd_basis(w, y);
    shd_add_rotated(lr, zc, y, rad.r); shd_add_rotated(lg, zc, y, rad.g); shd_add_rotated(lb, zc, y, rad.b);
  }
}

void main() {
  vec3 p = shd_world_pos;
  vec3 n = normalize(shd_world_nor);
  if (!gl_FrontFacing) { n = -n; }
  float vs[SHD_K];
  float vall[16] = float[16](shd_vis0.x, shd_vis0.y, shd_vis0.z, shd_vis0.w, shd_vis1.x, shd_vis1.y,
                             shd_vis1.z, shd_vis1.w, shd_vis2.x, shd_vis2.y, shd_vis2.z, shd_vis2.w,
                             shd_vis3.x, shd_vis3.y, shd_vis3.z, shd_vis3.w);
  for (int i = 0; i < SHD_K; i++) { vs[i] = (shd_object.flags.x > 0.5) ? vall[i] : 0.0; }
  if (shd_object.flags.x <= 0.5) { vs[0] = SHD_SQRT_4PI; }
#ifdef SHD_VOLUME
  if (shd_object.flags.y > 0.5) {
    float vv[SHD_K];
    shl_volume_sample(p, vv);
    if (shd_object.flags.x > 0.5) { float t[SHD_K]; shd_triple(vs, vv, t); vs = t; } else { vs = vv; }
  }
#endif
  float vis[SHD_K];
  vis = vs;
#ifdef SHD_BLOCKERS
  float f[SHD_K];
  for (int i = 0; i < SHD_K; i++) { f[i] = 0.0; }
  bool any_used;
  shd_sphere_logs(p, n, f, any_used);
  if (any_used) {
    float vb[SHD_K];
    SHD_EXP(f, vb);
    shd_triple(vs, vb, vis);
  }
#endif
  float yn[SHD_K]; shd_basis(n, yn);
  float hz[SHD_K];
  for (int i = 0; i < SHD_K; i++) { hz[i] = SHD_ZSCALE[i] * SHD_COS_ZONAL[SHD_BAND[i]] * yn[i]; }
  float vh[SHD_K];
  shd_triple(vis, hz, vh);
#ifdef SHD_DISPLAY_VISIBILITY
  float ao = shd_dot(vis, hz) / SHD_PI;
  frag_color = vec4(ao, ao, ao, 1.0);
#else
  float lr[SHD_K], lg[SHD_K], lb[SHD_K];
  for (int i = 0; i < SHD_K; i++) {
    lr[i] = shd_scene.light[i].r; lg[i] = shd_scene.light[i].g; lb[i] = shd_scene.light[i].b;
  }
  shd_local_lights(p, lr, lg, lb);
  vec3 albedo = shd_object.albedo.rgb;
  if (shd_object.albedo.w > 0.5) { albedo *= texture(shd_albedo_tex, shd_uv).rgb; }
  vec3 irr = vec3(shd_dot(vh, lr), shd_dot(vh, lg), shd_dot(vh, lb));
  frag_color = vec4(albedo / SHD_PI * irr, 1.0);
#endif
}
"""

DEPTH_FRAGMENT = "void main() { frag_color = vec4(0.0); }\n"


def typedefs(order):
    """UBO struct declarations (std140; vec4 members only)."""
    return (
        "struct ShdScene {\n"
        "  vec4 light[SHD_K];\n"                      # rgb radiance SH of world + suns
        "  vec4 point_pos[%d];\n  vec4 point_power[%d];\n"
        "  vec4 area_pos[%d];\n  vec4 area_nor[%d];\n  vec4 area_power[%d];\n"
        "  vec4 counts;\n"                            # x spheres, y point lights, z area lights
        "  vec4 params;\n"                            # x OL table norm_max
        "};\n"
        "struct ShdSpheres {\n  vec4 sphere[%d];\n  vec4 info[%d];\n};\n"   # xyz r ; opacity, source id
        "struct ShdObject {\n"
        "  vec4 albedo;\n"                            # rgb, w = use texture
        "  vec4 flags;\n"                             # x PRT, y volume, z receiver id, w rotate PRT
        "  vec4 rot[21];\n"                           # SH rotation blocks l=1..3 (9+25+49 floats)
        "};\n" % (MAX_POINT_LIGHTS, MAX_POINT_LIGHTS, MAX_AREA_LIGHTS, MAX_AREA_LIGHTS, MAX_AREA_LIGHTS,
                  MAX_SPHERES, MAX_SPHERES))


def defines(order, exp_method="HDE", display_mode="SHADED", blockers=True, volume=False):
    """``{name: value}`` preprocessor defines of one shader variant."""
    order = check_order(order, 2, 4)
    d = {"SHD_N": str(order), "SHD_K": str(order * order), "SHD_PI": _f(pi), "SHD_SQRT_4PI": _f(sqrt(4 * pi)),
         "SHD_MIN_CAP": _f(np.radians(0.5))}
    if display_mode == "VISIBILITY":
        d["SHD_DISPLAY_VISIBILITY"] = "1"
    elif display_mode != "SHADED":
        raise ShaderBuildError("unknown display mode %r" % (display_mode,))
    if blockers:
        if exp_method not in ("HDE", "OL"):
            raise ShaderBuildError("unknown exponentiation method %r" % (exp_method,))
        d["SHD_BLOCKERS"] = "1"
        d["SHD_EXP"] = "shd_exp_hde" if exp_method == "HDE" else "shd_exp_ol"
    if volume:
        d["SHD_VOLUME"] = "1"
    return d


def glsl_logexp(order):
    """Blocker log-table lookup and OL/HDE exponentiation, mirroring ``sh.tables`` / ``sh.logexp`` exactly.

    ``shd_blocker_zonal(sampler2D t, float alpha, float opacity, out float zc[SHD_N])``: bilinear in
    (alpha, opacity) by texelFetch on ``BlockerLogTable.texture_data()`` (x = alpha index, y = opacity index *
    ceil(order/4) + q). ``shd_exp_ol`` / ``shd_exp_hde(float f[SHD_K], out float g[SHD_K])`` use the OL
    table texture ``shd_ol_table`` (row 0, x = norm index, r = a, g = b) up to ``SHD_OL_NORM_MAX``.
    """
    from ..sh.logexp import HDE_MAX_SQUARINGS, HDE_TAU
    from ..sh.tables import ALPHA_MAX, N_ALPHA, N_OPACITY
    rows = (order + 3) // 4
    return "\n".join([
        "#define SHD_TBL_NA %d" % N_ALPHA,
        "#define SHD_TBL_NO %d" % N_OPACITY,
        "#define SHD_TBL_ROWS %d" % rows,
        "#define SHD_HDE_TAU %s" % _f(HDE_TAU),
        "#define SHD_HDE_MAX %d" % HDE_MAX_SQUARINGS,
        "void shd_lerp_index(float x, float xmax, int n, out int i0, out float t) {",
        "  float fx = clamp(x / xmax, 0.0, 1.0) * float(n - 1);",
        "  i0 = min(int(floor(fx)), n - 2); t = fx - float(i0);",
        "}",
        "void shd_blocker_zonal(sampler2D tbl, float alpha, float opacity, out float zc[SHD_N]) {",
        "  int ia, io; float ta, to;",
        "  shd_lerp_index(alpha, %s, SHD_TBL_NA, ia, ta);" % _f(ALPHA_MAX),
        "  shd_lerp_index(opacity, 1.0, SHD_TBL_NO, io, to);",
        "  for (int q = 0; q < SHD_TBL_ROWS; q++) {",
        "    vec4 a00 = texelFetch(tbl, ivec2(ia, io * SHD_TBL_ROWS + q), 0);",
        "    vec4 a10 = texelFetch(tbl, ivec2(ia + 1, io * SHD_TBL_ROWS + q), 0);",
        "    vec4 a01 = texelFetch(tbl, ivec2(ia, (io + 1) * SHD_TBL_ROWS + q), 0);",
        "    vec4 a11 = texelFetch(tbl, ivec2(ia + 1, (io + 1) * SHD_TBL_ROWS + q), 0);",
        "    vec4 v = mix(mix(a00, a10, ta), mix(a01, a11, ta), to);",
        "    for (int c = 0; c < 4; c++) { int l = 4 * q + c; if (l < SHD_N) { zc[l] = v[c]; } }",
        "  }",
        "}",
        "void shd_ol_hat(inout float g[SHD_K], float norm) {",
        "  int n = textureSize(shd_ol_table, 0).x;",
        "  int i0; float t;",
        "  shd_lerp_index(norm, shd_scene.params.x, n, i0, t);",
        "  vec2 ab = mix(texelFetch(shd_ol_table, ivec2(i0, 0), 0).rg, texelFetch(shd_ol_table, ivec2(i0 + 1, 0), 0).rg, t);",
        "  for (int i = 1; i < SHD_K; i++) { g[i] *= ab.y; }",
        "  g[0] = ab.x * SHD_SQRT_4PI;",
        "}",
        "float shd_norm_hat(float f[SHD_K]) { float s = 0.0; for (int i = 1; i < SHD_K; i++) { s += f[i] * f[i]; } return sqrt(s); }",
        "void shd_exp_ol(float f[SHD_K], out float g[SHD_K]) {",
        "  float scale = exp(f[0] / SHD_SQRT_4PI);",
        "  g = f; g[0] = 0.0;",
        "  shd_ol_hat(g, shd_norm_hat(g));",
        "  for (int i = 0; i < SHD_K; i++) { g[i] *= scale; }",
        "}",
        "void shd_exp_hde(float f[SHD_K], out float g[SHD_K]) {",
        "  float scale = exp(f[0] / SHD_SQRT_4PI);",
        "  g = f; g[0] = 0.0;",
        "  float norm = shd_norm_hat(g);",
        "  int k = (norm > SHD_HDE_TAU) ? clamp(int(ceil(log2(norm / SHD_HDE_TAU))), 0, SHD_HDE_MAX) : 0;",
        "  float s = exp2(-float(k));",
        "  for (int i = 1; i < SHD_K; i++) { g[i] *= s; }",
        "  shd_ol_hat(g, norm * s);",
        "  for (int it = 0; it < k; it++) { float h[SHD_K]; shd_triple(g, g, h); g = h; }",
        "  for (int i = 0; i < SHD_K; i++) { g[i] *= scale; }",
        "}",
    ])


def volume_library():
    try:
        from .volume_glsl import shl_volume_glsl_source as src  # provided by the volume module
    except ImportError:
        return None
    return src()


def fragment_source(order, blockers=True, volume_src=None):
    parts = [glsl_basis(order), glsl_triple(order), glsl_zonal(order)]
    if blockers:
        parts.append(glsl_logexp(order))
    if volume_src:
        parts.append(volume_src)
    parts.append(FRAGMENT_MAIN)
    return "\n".join(parts)


def vertex_source():
    return VERTEX_MAIN
