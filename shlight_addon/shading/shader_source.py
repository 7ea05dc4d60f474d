"""GLSL sources of the unified SH shader (pure strings; the Blender layer builds the create-info).

All SH code comes from ONE generator, :func:`sh.glsl.glsl_library` (``shl_basis``, ``shl_add_rotated_zonal``,
``shl_triple``, ``shl_dot``, ``shl_blocker_zonal_row``, ``shl_exp_hde`` / ``shl_exp_ol``), and the volume lookup
from :func:`shading.volume_glsl.library_source` (``shl_volume_sample``). This module adds only what is
specific to the shader: the cap zonal closed form (:func:`sh.zonal.cap_zonal`) for local lights, the
clamped-cosine constants, the per-vertex PRT rotation and the ``main`` functions.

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

Resources (declared by ``blender/draw.py``, names fixed here):
push constants ``MAT4 shd_view_projection, MAT4 shd_model``; UBOs ``ShdScene shd_scene`` (slot 0),
``ShdSpheres shd_spheres`` (slot 1), ``ShdObject shd_object`` (slot 2), ``ShlVolumeBlock shl_vol`` (slot 3,
with volumes), ``ShdCaps shd_caps`` (slot 4, cap model), ``ShdTable shd_table`` (slot 5, ``SHD_TABLE_UBO``: the frame's
spheres share one opacity); samplers ``shd_albedo_tex`` (0), ``shd_blocker_table`` (1, with blockers, not with SHD_TABLE_UBO),
``shl_vol_tex0..3`` (2..5, with volumes). The screen-space resolve (below, ``SHD_RESOLVE``) adds
``ShdGroup shd_group`` (slot 6, G-buffer pass), samplers ``shd_gbuf0..2`` (6..8) and ``shd_resolved`` (9), and
the quad shaders' push constants ``VEC4 shd_rect, FLOAT shd_rect_z`` with the one attribute ``corner``.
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
#: normal faces (``gl_FrontFacing``), vis4..7 those of the other side (two-sided bakes, ``draw.corner_sides``)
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


VERTEX_MAIN = """
void main() {
#ifdef SHD_SKINNED
  /* GPU skinning (issue 20, glsl/skinning.glsl): this frame's position and vertex normal */
  vec3 shd_skin_pos, shd_skin_nor;
  shd_skin(shd_skin_pos, shd_skin_nor);
  vec4 wp = shd_model * vec4(shd_skin_pos, 1.0);
  shd_world_nor = mat3(shd_object.nmat[0].xyz, shd_object.nmat[1].xyz, shd_object.nmat[2].xyz) * shd_skin_nor;
#else
  vec4 wp = shd_model * vec4(pos, 1.0);
  shd_world_nor = mat3(shd_object.nmat[0].xyz, shd_object.nmat[1].xyz, shd_object.nmat[2].xyz) * nor;
#endif
  shd_world_pos = wp.xyz;
  shd_uv = uv;
#ifndef SHD_UNIT_VS
  vec4 a[8] = vec4[8](vis0, vis1, vis2, vis3, vis4, vis5, vis6, vis7);
  vec4 outv[8];
  for (int side = 0; side < 2; side++) {
    float v[16];
    for (int q = 0; q < 4; q++) {
      vec4 t = a[4 * side + q];
      v[4 * q] = t.x; v[4 * q + 1] = t.y; v[4 * q + 2] = t.z; v[4 * q + 3] = t.w;
    }
#ifdef SHD_ROTATE_PRT
    if (shd_object.flags.w > 0.5) {
      /* object-space (self) PRT to world: block-diagonal SH rotation r_l = D_l v_l, D_l row-major in rot[] */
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
#endif
    for (int q = 0; q < 4; q++) { outv[4 * side + q] = vec4(v[4 * q], v[4 * q + 1], v[4 * q + 2], v[4 * q + 3]); }
  }
  shd_vis0 = outv[0]; shd_vis1 = outv[1]; shd_vis2 = outv[2]; shd_vis3 = outv[3];
  shd_vis4 = outv[4]; shd_vis5 = outv[5]; shd_vis6 = outv[6]; shd_vis7 = outv[7];
#endif
  gl_Position = shd_view_projection * wp;
}
"""

#: the pixel's surface from the mesh passes' varyings: the shading normal (two-sided: a back face is shaded
#: with the flipped normal) and the albedo (times the texture); one definition for the forward, plain and
#: G-buffer passes (the resolve reads what the G-buffer pass wrote with them)
SURFACE_FUNCTIONS = """
#ifndef SHD_RESOLVE
vec3 shd_surface_normal() {
  vec3 n = normalize(shd_world_nor);
  if (!gl_FrontFacing) { n = -n; }
  return n;
}
vec3 shd_surface_albedo() {
  vec3 albedo = shd_object.albedo.rgb;
  if (shd_object.albedo.w > 0.5) { albedo *= texture(shd_albedo_tex, shd_uv).rgb; }
  return albedo;
}
#endif
"""

#: ``shd_cap_overlap``: the solid angle of the intersection of two caps, ``reference.cap_overlap`` in a vector
#: form without trigonometry but three ``atan`` (llvmpipe spends most of a shadowed pixel's sun loop on the
#: angle form's ~20 transcendentals). Cap 1 (a light): unit centre ``l``, ``sin`` and ``1 - cos`` of its
#: half-angle; cap 2 (a sphere): unit centre ``u`` and the sine of its half-angle (both at most 90 degrees).
#: The sectors ``2 t_i (1 - cos a_i)`` less twice the excess E of the triangle (l, u, a rim crossing X), with
#: every quantity from ``1 - cos`` terms (``1 - cos d = |l - u|^2 / 2``), which float32 keeps for small caps:
#: ``cos t_1 ~ cos a2 - cos d cos a1``, ``sin t_1 ~ sqrt(G)`` (both times ``sin d sin a1``), G the Gram
#: determinant of (l, u, X), ``(sin d sin a1)^2 - (cos a2 - cos d cos a1)^2``; ``tan(E / 2) = sqrt(G) / (1 +
#: cos d + cos a1 + cos a2)`` (Van Oosterom and Strackee). Apart / contained: ``1 - cos d`` against ``1 -
#: cos(a1 +- a2)``.
CAP_OVERLAP_FUNCTION = """
float shd_cap_overlap(vec3 l, float s1, float hv1, vec3 u, float s2) {
  float c2 = sqrt(max(1.0 - s2 * s2, 0.0));
  float hv2 = s2 * s2 / (1.0 + c2);            /* 1 - cos a2 */
  vec3 w = l - u;
  float hvd = 0.5 * dot(w, w);                 /* 1 - cos d */
  float base = hv1 + hv2 - hv1 * hv2;          /* 1 - cos a1 cos a2 */
  if (hvd >= base + s1 * s2) { return 0.0; }   /* d >= a1 + a2 */
  if (hvd <= base - s1 * s2) { return 2.0 * SHD_PI * min(hv1, hv2); }   /* d <= |a1 - a2|: the smaller cap */
  float g = length(cross(l, u)) * s1;          /* sin d sin a1 */
  float n1 = hvd + hv1 - hv2 - hvd * hv1;      /* cos a2 - cos d cos a1 */
  float n2 = hvd + hv2 - hv1 - hvd * hv2;      /* cos a1 - cos d cos a2 */
  float r = sqrt(max(g * g - n1 * n1, 0.0));   /* sqrt(G) */
  float e = 2.0 * atan(r, (1.0 - hvd) + (1.0 - hv1) + (1.0 - hv2) + 1.0);
  return max(2.0 * (atan(r, n1) * hv1 + atan(r, n2) * hv2 - e), 0.0);
}
"""

FRAGMENT_MAIN = """
#ifdef SHD_BLOCKERS
/* sphere s seen from p (normal n), clipped to the tangent plane: its direction and the sine of its angular
   radius (reference.clip_spheres: alpha = asin(sin_alpha)); false if skipped */
bool shd_clip_sphere(vec3 p, vec3 n, int s, out vec3 dir, out float sin_alpha) {
  vec4 sph = shd_spheres.sphere[s];
  vec4 info = shd_spheres.info[s];
  float receiver = shd_object.flags.z;
  dir = vec3(0.0, 0.0, 1.0); sin_alpha = 0.0;
  if (info.y == receiver && receiver >= 0.0) { return false; }  /* the receiver's own spheres */
  vec3 c = sph.xyz; float r = sph.w;
  vec3 v = c - p;
  float h = dot(v, n);
  float dist = length(v);
  /* below the plane, or containing p with its centre behind the plane: skipped; a sphere containing p
     with its centre above the plane is clipped like any straddling one (no pop where it enters the floor) */
  if (h + r <= 0.0 || (dist <= r && h <= 0.0)) { return false; }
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
  if (r2 <= 0.0) { return false; }
  vec3 v2 = c2 - p;
  float d2 = length(v2);
  sin_alpha = clamp(r2 / max(d2, 1e-12), 0.0, 1.0);
  dir = v2 / max(d2, 1e-12);
  return true;
}

void shd_sphere_logs(vec3 p, vec3 n, inout float f[SHL_K], out bool any_used) {
  any_used = false;
  int count = shd_sphere_count();
  for (int i = 0; i < count; i++) {
    int s = shd_sphere_at(i);
    vec3 dir; float sin_alpha;
    if (!shd_clip_sphere(p, n, s, dir, sin_alpha)) { continue; }
    float alpha = asin(sin_alpha);
    float zc[SHL_N];
#ifdef SHD_TABLE_UBO
    shd_table_zonal(alpha, zc);                    /* the frame's spheres share one opacity */
#else
    shl_blocker_zonal_row(shd_blocker_table, alpha, shd_spheres.info[s].z, zc);  /* z: opacity row */
#endif
    shl_add_rotated_zonal(zc, dir, f);
    any_used = true;
  }
}

SHD_CAP_OVERLAP_FUNCTION
#endif


/* exact irradiance of a unit-radiance cap (half-angle alpha, centre at cos c from the normal), horizon
   clipped: lighting.cap_irradiance */
float shd_cap_irradiance(float c, float alpha) {
  c = clamp(c, -1.0, 1.0);
  float s = sin(alpha);
  float s2 = clamp(s * s, 1e-12, 1.0 - 1e-6);
  if (c * c > s2) { return SHD_PI * s2 * max(c, 0.0); }
  float sin_t = sqrt(max(1.0 - c * c, 1e-12));
  float x = sqrt(1.0 / s2 - 1.0);
  float y = clamp(-x * c / sin_t, -1.0, 1.0);
  float st_y = sin_t * sqrt(max(1.0 - y * y, 0.0));
  return max((c * acos(y) - x * st_y) * s2 + atan(st_y, x), 0.0);
}

/* irradiance of one cap light, times the fraction of the cap the (clipped) spheres leave free; only the
   first ``count`` spheres are tested (all of them for local lights; for the cap suns ``counts.w``: the
   culling puts the spheres that may overlap a sun's cap from the cluster first, culling.cull_frame);
   none while ``shd_open`` (the unshadowed picture of the shadow strength) */
bool shd_open = false;
vec3 shd_light(vec3 p, vec3 n, vec3 dir, float alpha, vec3 rad, float vb[SHL_K], bool shadowed, int count) {
  if (shd_open) { count = 0; }
  float e = shd_cap_irradiance(dot(n, dir), alpha);
#ifdef SHD_BLOCKERS
  if (e > 0.0) {
    float sh = sin(0.5 * alpha);
    float hv = 2.0 * sh * sh;             /* 1 - cos alpha, without float32 cancellation */
    float area = 2.0 * SHD_PI * hv;
    float ca = cos(alpha), sa0 = sin(alpha);
    /* exact quick reject: the clipped sphere lies inside the sphere, so if the sphere's whole cap (angular
       radius b, sin b = r / |v|) misses the light's cap (angle to the centre >= alpha + b) nothing overlaps.
       A first, cheap pass finds the first and last spheres that pass it: llvmpipe runs a loop's body on every
       lane whatever its branches say, until no lane is left in the loop, so the full loop covers only that
       range (unshadowed blocks of pixels run it at most once instead of once per listed sphere) */
    int first = count, last = 0;
    for (int i = 0; i < count; i++) {
      int s = shd_sphere_at(i);
      vec4 sph = shd_spheres.sphere[s];
      vec3 v = sph.xyz - p;
      float dist = length(v);
      float sb = sph.w / max(dist, 1e-30), cb = sqrt(max(1.0 - sb * sb, 0.0));
      if (dist <= sph.w || dot(v, dir) >= dist * (ca * cb - sa0 * sb)) {   /* alpha, b <= pi/2 */
        first = min(first, i);
        last = i + 1;
      }
    }
    for (int i = first; i < last; i++) {
      int s = shd_sphere_at(i);
      vec4 sph = shd_spheres.sphere[s];
      vec3 v = sph.xyz - p;
      float dist = length(v);
      if (dist > sph.w) {
        float sb = sph.w / dist, cb = sqrt(max(1.0 - sb * sb, 0.0));
        if (dot(v, dir) < dist * (ca * cb - sa0 * sb)) { continue; }
      }
      vec3 sd; float ss;
      if (!shd_clip_sphere(p, n, s, sd, ss)) { continue; }
      float frac = shd_cap_overlap(dir, sa0, hv, sd, ss) / max(area, 1e-30);
      e *= 1.0 - shd_spheres.info[s].x * clamp(frac, 0.0, 1.0);
    }
  }
#endif
  return rad * e;
}

vec3 shd_local_lights(vec3 p, vec3 n, float vb[SHL_K], bool shadowed) {
  vec3 irr = vec3(0.0);
  int np = int(shd_scene.counts.y);
  for (int i = 0; i < np; i++) {
    vec4 pl = shd_scene.point_pos[i];
    vec3 pw = shd_scene.point_power[i].rgb;
    vec3 v = pl.xyz - p;
    float d = max(length(v), 1e-6);
    float r = max(pl.w, 1e-4);
    float alpha = max(asin(min(1.0, r / d)), SHD_MIN_CAP);
    vec3 e = pw / (4.0 * SHD_PI * max(d, r) * max(d, r));
    irr += shd_light(p, n, v / d, alpha, e / (SHD_PI * sin(alpha) * sin(alpha)), vb, shadowed, shd_sphere_count());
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
    if (solid > 0.0) { irr += shd_light(p, n, w, alpha, pw / (SHD_PI * max(ap.w, 1e-8)), vb, shadowed, shd_sphere_count()); }
  }
  return irr;
}

#ifdef SHD_CAPS
/* cap model of the distant light (reference.distant_caps_light + reference.world_cells_light) */
vec3 shd_cap_lights(vec3 p, vec3 n, float vs[SHL_K], float vis[SHL_K], float vb[SHL_K], bool shadowed) {
  vec3 irr = vec3(0.0);
  int ns = int(shd_caps.counts.x);
  for (int i = 0; i < ns; i++) {
    vec4 sd = shd_caps.sun_dir[i];
    vec4 sr = shd_caps.sun_rad[i];
#ifdef SHD_UNIT_VS
    float f = 1.0;  /* <V_s, Y(d)> = 1 and the gain is >= 1 */
#else
    float y[SHL_K];
    shl_basis(sd.xyz, y);
    float f = clamp(0.5 + sr.w * (shl_dot(vs, y) - 0.5), 0.0, 1.0);
#endif
    if (f > 0.0) { irr += f * shd_light(p, n, sd.xyz, sd.w, sr.rgb, vb, shadowed, shd_sun_sphere_count()); }
  }
  int nc = int(shd_caps.counts.y);
  vec4 vs4[SHD_CELL_VEC], vis4[SHD_CELL_VEC];  /* the coefficients packed like cell_y (zero padded) */
  for (int q = 0; q < SHD_CELL_VEC; q++) {
    vec4 u = vec4(0.0), t = vec4(0.0);
    for (int c = 0; c < 4; c++) {
      int i = 4 * q + c;
      if (i < SHL_K) { u[c] = vs[i]; t[c] = vis[i]; }
    }
    vs4[q] = u; vis4[q] = t;
  }
  vec3 col = vec3(0.0), num = vec3(0.0), den = vec3(0.0);
  float wsum = 0.0;
  for (int j = 0; j < nc; j++) {
    vec4 cd = shd_caps.cell_dir[j];
    float cw = dot(n, cd.xyz);
    if (cw <= 0.0) { continue; }
    wsum += cw * cd.w;
    vec4 cr = shd_caps.cell_rad[j];
    vec3 w = (cw * cd.w) * cr.rgb;
#ifdef SHD_UNIT_VS
    /* V_s = 1: <V_s, Y(w_j)> = 1, its sharpened fraction 1 (gain >= 1) */
    float b = 0.0;
    for (int q = 0; q < SHD_CELL_VEC; q++) { b += dot(vis4[q], shd_caps.cell_y[j * SHD_CELL_VEC + q]); }
    col += w;
    num += b * w;
    den += w;
#else
    float a = 0.0, b = 0.0;
    for (int q = 0; q < SHD_CELL_VEC; q++) {
      vec4 y = shd_caps.cell_y[j * SHD_CELL_VEC + q];
      a += dot(vs4[q], y);
      b += dot(vis4[q], y);
    }
    col += clamp(0.5 + cr.w * (a - 0.5), 0.0, 1.0) * w;
    num += b * w;
    den += a * w;
#endif
  }
  col *= SHD_PI / max(wsum, 1e-12);  /* the cells' cosine quadrature corrected to exactly pi */
  if (shadowed) {  /* blocker ratio <V_s V_b, T(n)> / <V_s, T(n)>, per channel */
    vec3 ok = step(vec3(1e-12), abs(den));
    vec3 ratio = clamp(num / mix(vec3(1.0), den, ok), 0.0, 1.0);
    col *= mix(vec3(1.0), ratio, ok);
  }
  return irr + col;
}
#endif

void main() {
  shd_tile_begin();
#ifdef SHD_RESOLVE
  /* screen-space resolve: the pixel's position, normal and albedo from the G-buffer pass (GBUFFER_FRAGMENT) */
  ivec2 shd_px = ivec2(gl_FragCoord.xy);
  vec3 p = texelFetch(shd_gbuf0, shd_px, 0).xyz;
  vec3 n = texelFetch(shd_gbuf1, shd_px, 0).xyz;
#else
  vec3 p = shd_world_pos;
  vec3 n = shd_surface_normal();
#endif
  float vs[SHL_K];
#ifdef SHD_UNIT_VS
  /* a receiver without PRT that samples no volume (no visibility attributes in this variant): V_s = 1 */
  shd_zero(vs);
  vs[0] = SHL_SQRT_4PI;
#else
  /* two-sided PRT: the set of the side the pixel is seen from (vis0..3 where the winding normal faces the
     camera, vis4..7 behind it) */
  vec4 w0 = gl_FrontFacing ? shd_vis0 : shd_vis4, w1 = gl_FrontFacing ? shd_vis1 : shd_vis5;
  vec4 w2 = gl_FrontFacing ? shd_vis2 : shd_vis6, w3 = gl_FrontFacing ? shd_vis3 : shd_vis7;
  float vall[16] = float[16](w0.x, w0.y, w0.z, w0.w, w1.x, w1.y, w1.z, w1.w,
                             w2.x, w2.y, w2.z, w2.w, w3.x, w3.y, w3.z, w3.w);
  for (int i = 0; i < SHL_K; i++) { vs[i] = (shd_object.flags.x > 0.5) ? vall[i] : 0.0; }
  if (shd_object.flags.x <= 0.5) { vs[0] = SHL_SQRT_4PI; }
#endif
#if defined(SHD_VOLUME) && !defined(SHD_UNIT_VS)
  if (shd_object.flags.y > 0.5) {
    float vv[SHL_VOL_K];
    shl_volume_sample(p, vv);
    if (shd_object.flags.x > 0.5) { float t[SHL_K]; shl_triple(vs, vv, t); vs = t; } else { vs = vv; }
  }
#endif
  float vis[SHL_K];
  vis = vs;
  bool any_used = false;
  float vb[SHL_K];
  shd_zero(vb);
#ifdef SHD_BLOCKERS
  float f[SHL_K];
  /* the draw group's far spheres, their log-SH seen from the cluster centre (culling: pixel_log, in the
     spheres block's info[i].w; zero without), start the pixel's log sum */
  bool far_used = shd_far_log(f);
  shd_sphere_logs(p, n, f, any_used);
  any_used = any_used || far_used;
  if (any_used) {
    SHD_EXP(f, vb);
#ifdef SHD_UNIT_VS
    vis = vb;  /* the product with the constant 1 */
#else
    shl_triple(vs, vb, vis);
#endif
  }
#endif
  float hz[SHL_K]; shd_zero(hz);
  shl_add_rotated_zonal(SHD_COS_ZONAL, n, hz);
  /* shadow strength (light[0].w, Scene.shlight.shadow_strength): the result mixed towards the unshadowed
     one (V_s = V_b = 1, no sphere on any light); 1 leaves it as it is */
  float shd_strength = shd_scene.light[0].w;
  float one[SHL_K];
  shd_zero(one);
  one[0] = SHL_SQRT_4PI;
#ifdef SHD_DISPLAY_VISIBILITY
  float ao = shl_dot(vis, hz) / SHD_PI;
  if (shd_strength < 1.0) { ao = mix(shl_dot(one, hz) / SHD_PI, ao, shd_strength); }
  frag_color = vec4(ao, ao, ao, 1.0);
#else
  float vh[SHL_K];
  shl_triple(vis, hz, vh);
  float lr[SHL_K], lg[SHL_K], lb[SHL_K];
  for (int i = 0; i < SHL_K; i++) {
    lr[i] = shd_scene.light[i].r; lg[i] = shd_scene.light[i].g; lb[i] = shd_scene.light[i].b;
  }
  vec3 irr = vec3(shl_dot(vh, lr), shl_dot(vh, lg), shl_dot(vh, lb));
  if (shd_scene.counts.y + shd_scene.counts.z > 0.5) {  /* local lights: exact cap irradiance x blockers */
    irr += shd_local_lights(p, n, vb, any_used);
  }
#ifdef SHD_CAPS
  irr += shd_cap_lights(p, n, vs, vis, vb, any_used);
#endif
  if (shd_strength < 1.0) {
    /* the unshadowed light: ``open_light``, not the draw group's ``light`` (the culling folds far spheres
       into that), and no far log (``info[i].w``) */
    shd_open = true;
    for (int i = 0; i < SHL_K; i++) {
      lr[i] = shd_scene.open_light[i].r; lg[i] = shd_scene.open_light[i].g; lb[i] = shd_scene.open_light[i].b;
    }
    vec3 open = vec3(shl_dot(hz, lr), shl_dot(hz, lg), shl_dot(hz, lb));
    if (shd_scene.counts.y + shd_scene.counts.z > 0.5) { open += shd_local_lights(p, n, one, false); }
#ifdef SHD_CAPS
    open += shd_cap_lights(p, n, one, one, one, false);
#endif
    irr = mix(open, irr, shd_strength);
  }
#ifdef SHD_RESOLVE
  vec3 albedo = texelFetch(shd_gbuf2, shd_px, 0).rgb;
#else
  vec3 albedo = shd_surface_albedo();
#endif
  frag_color = vec4(albedo / SHD_PI * irr, 1.0);
#endif
}
"""

#: benchmark baseline ("plain diffuse pass"): albedo x (ambient + E max(0, n.l)), no SH at all;
#: ambient = mean world radiance (light[0] / sqrt(4 pi)), l / E = params.yzw / params.x (draw.py)
PLAIN_FRAGMENT = """
void main() {
  vec3 n = shd_surface_normal();
  vec3 albedo = shd_surface_albedo();
  vec3 ambient = shd_scene.light[0].rgb / SHL_SQRT_4PI;
  float ndl = max(0.0, dot(n, shd_scene.params.yzw));
  frag_color = vec4(albedo * (ambient + shd_scene.params.x / SHD_PI * ndl), 1.0);
}
"""

DEPTH_FRAGMENT = "void main() { frag_color = vec4(0.0); }\n"

# ---- screen-space resolve (receivers of the unit-V_s variant drawn from a frame plan, blender/draw.py) ----
# llvmpipe (and, less, any GPU) runs the fragment shader on whole pixel blocks (2x2 quads on GPUs), so a
# body of ~1 px triangles shades each visible pixel many times over. The resolve shades each pixel once:
# (1) GBUFFER_FRAGMENT writes what the shading needs of the nearest surface (position, normal after the
# two-sided flip, albedo after the texture) and the pixel's draw group; (2) GROUP_DEPTH_FRAGMENT turns the
# group into a depth value, ``(g + 1) * GROUP_DEPTH_STEP`` (exact in float32); (3) each draw group draws a
# screen rectangle at its own depth with the EQUAL test, so the early depth test keeps only its pixels, and
# FRAGMENT_MAIN under SHD_RESOLVE shades them with the group's uniform blocks exactly as the forward pass
# would; (4) COMPOSITE_FRAGMENT copies the colours into the target framebuffer with the surface depth, so
# the target's depth (Blender's scene, the other receivers) hides what is behind.
GROUP_UBO_SLOT = 6                 # ShdGroup shd_group (G-buffer pass): x = the cluster's global index
GBUF_SAMPLER_SLOTS = (6, 7, 8)     # shd_gbuf0 (position, depth), shd_gbuf1 (normal, cluster), shd_gbuf2 (albedo)
RESOLVED_SAMPLER_SLOT = 9          # shd_resolved: the resolved colours (composite)
GROUP_DEPTH_STEP = 2.0 ** -16      # group g is depth (g + 1) * step: at most 2**16 - 2 groups per frame
MAX_RESOLVE_GROUPS = 2 ** 16 - 2

GBUFFER_FRAGMENT = SURFACE_FUNCTIONS + """
void main() {
  vec3 n = shd_surface_normal();
  vec3 albedo = shd_surface_albedo();
  shd_g0 = vec4(shd_world_pos, gl_FragCoord.z);
  shd_g1 = vec4(n, shd_group.id.x);
  shd_g2 = vec4(albedo, 1.0);
}
"""

#: screen rectangle ``shd_rect`` (NDC x0 y0 x1 y1) at NDC depth ``shd_rect_z``
QUAD_VERTEX = """
void main() { gl_Position = vec4(mix(shd_rect.xy, shd_rect.zw, corner), shd_rect_z, 1.0); }
"""

CLUSTER_GROUP_SAMPLER_SLOT = 10    # shd_cluster_group (group depth step): the draw group of each cluster

#: the G-buffer holds the pixel's cluster (global index; -1: no surface); its draw group comes from the
#: cull, in ``shd_cluster_group`` (R32F, cluster i at texel (i % width, i / width))
GROUP_DEPTH_FRAGMENT = """
void main() {
  float c = texelFetch(shd_gbuf1, ivec2(gl_FragCoord.xy), 0).w;
  float g = -1.0;
  if (c >= 0.0) {
    int i = int(c + 0.5);
    int w = textureSize(shd_cluster_group, 0).x;
    g = texelFetch(shd_cluster_group, ivec2(i %% w, i / w), 0).r;
  }
  gl_FragDepth = (g >= 0.0) ? (g + 1.0) * %s : 1.0;
  frag_color = vec4(0.0);
}
""" % repr(GROUP_DEPTH_STEP)

COMPOSITE_FRAGMENT = """
void main() {
  ivec2 px = ivec2(gl_FragCoord.xy);
  if (texelFetch(shd_gbuf1, px, 0).w < 0.0) { discard; }
  gl_FragDepth = texelFetch(shd_gbuf0, px, 0).w;
  frag_color = texelFetch(shd_resolved, px, 0);
}
"""


def group_rect_depth(group):
    """NDC depth of draw group ``group``'s resolve rectangle: the window depth ``(g + 1) * GROUP_DEPTH_STEP``
    that GROUP_DEPTH_FRAGMENT writes (both exact in float32, so the EQUAL test selects the group's pixels)."""
    return 2.0 * (int(group) + 1) * GROUP_DEPTH_STEP - 1.0


def typedefs(order, volume=False, caps=False):
    """UBO struct declarations (``draw_blocks``: ShdScene, ShdSpheres, ShdObject), plus the volume block's
    when ``volume`` and the cap model's (:func:`caps_typedef`) when ``caps``."""
    own = draw_blocks.scene_block(order).glsl() + draw_blocks.SPHERES.glsl() + draw_blocks.OBJECT.glsl()
    return own + (volume_glsl.typedef_source() if volume else "") + (caps_typedef(order) if caps else "")


def group_typedef():
    """``ShdGroup``: the G-buffer pass's draw group index (``id.x``)."""
    return "struct ShdGroup {\n  vec4 id;\n};\n"


def table_typedef():
    """``ShdTable`` (``draw_blocks.TABLE``): the blocker log table at the frame's one opacity."""
    return draw_blocks.TABLE.glsl()


def caps_typedef(order):
    """``ShdCaps`` of ``order`` (``draw_blocks.caps_block``)."""
    return draw_blocks.caps_block(order).glsl()


def caps_array(lighting, order, cell_subset=None):
    """``(rows, 4)`` float32 contents of the ``ShdCaps`` block (``draw_blocks.pack_caps``)."""
    return np.frombuffer(bytearray(draw_blocks.pack_caps(lighting, order, cell_subset)), np.float32).reshape(-1, 4)


def cells_facing(cell_dirs, axes, half_angles, margin=1e-6):
    """``(C, M) bool``: the world cells (unit directions ``cell_dirs (M, 3)``) some normal of each cone (axes
    ``(C, 3)``, half-angles ``(C,)``) can face (angle < 90 deg + half-angle); the others have
    ``max(0, n . d) = 0`` at every such normal and add nothing to the cell loop (exact)."""
    d = np.asarray(cell_dirs, float).reshape(-1, 3)
    a = np.asarray(axes, float).reshape(-1, 3)
    h = np.asarray(half_angles, float).reshape(-1)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    return (a @ d.T > -np.sin(np.minimum(h, pi / 2))[:, None] - margin) | (h >= pi / 2)[:, None]


def defines(order, exp_method="HDE", display_mode="SHADED", blockers=True, volume=False, caps=False,
            rotate=False, table_ubo=False, unit_vs=False, resolve=False, tiles=False):
    """``{name: value}`` preprocessor defines of one shader variant (the SHL_* ones come with the library).
    ``tiles``: the spheres come from the GPU tile cull's lists (``shading/tile_cull.py``, ``SHD_TILES``).
    ``unit_vs``: the variant for receivers with no PRT bake that sample no volume (V_s = 1: no visibility
    attributes or varyings, and the cap model's static fractions, 1, are not computed); ``resolve`` (with
    ``unit_vs`` only): its screen-space resolve, the pixel's inputs read from the G-buffer (``SHD_RESOLVE``)."""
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
            d.update({"SHD_TILE": str(TILE_SIZE), "SHD_LIST_STRIDE": str(1 + MAX_SPHERES // 4),
                      "SHD_FOLD_VEC": str(cell_vec4s(order))})
    if volume:
        d["SHD_VOLUME"] = "1"
    if unit_vs:
        d["SHD_UNIT_VS"] = "1"
        if resolve:
            d["SHD_RESOLVE"] = "1"
    elif resolve:
        raise ShaderBuildError("the screen-space resolve is for receivers without PRT or volume (unit V_s)")
    elif rotate:
        d["SHD_ROTATE_PRT"] = "1"
    if caps and display_mode == "SHADED":
        d["SHD_CAPS"] = "1"
        d["SHD_CELL_VEC"] = str(cell_vec4s(order))
    return d


def fragment_source(order, blockers=True, volume=False, display_mode="SHADED"):
    """Fragment source: the SH library, the extras, the volume lookup (when ``volume``) and the main."""
    order = check_order(order, 2, 4)
    parts = [glsl_library(order), glsl_shader_extras(order), SURFACE_FUNCTIONS]
    if display_mode == "PLAIN":
        return "\n".join(parts + [PLAIN_FRAGMENT])
    if volume:
        parts.append(volume_glsl.library_source(order))
    parts.append(glsl_files.source("tile_lists.glsl"))
    parts.append(FRAGMENT_MAIN.replace("SHD_CAP_OVERLAP_FUNCTION", CAP_OVERLAP_FUNCTION))
    return "\n".join(parts)


def vertex_source():
    """The vertex shader ``VERTEX_MAIN``; it rotates self-baked PRT only when ``SHD_ROTATE_PRT`` is defined
    (a separate variant: llvmpipe runs masked branches anyway). The depth pre-pass uses the very same
    source with the same defines: the shading pass tests depth EQUAL, and GLSL only promises identical
    gl_Position from identical code (a position-only pre-pass shader would need ``invariant``, whose
    support through Blender's Metal translation is not verified here)."""
    return VERTEX_MAIN
