/* The unified SH shading of a receiver pixel (shader_source.fragment_source): static visibility,
   sphere blockers (log-SH sum, exponentiated), cap lights and the distant light, shadow strength. */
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

/* f += the log-SH of sphere s seen from p (normal n), clipped; false if skipped */
bool shd_add_sphere_log(vec3 p, vec3 n, int s, inout float f[SHL_K]) {
  vec3 dir; float sin_alpha;
  if (!shd_clip_sphere(p, n, s, dir, sin_alpha)) { return false; }
  float alpha = asin(sin_alpha);
  float zc[SHL_N];
#ifdef SHD_TABLE_UBO
  shd_table_zonal(alpha, zc);                    /* the frame's spheres share one opacity */
#else
  shl_blocker_zonal_row(shd_blocker_table, alpha, shd_spheres.info[s].z, zc);  /* z: opacity row */
#endif
  shl_add_rotated_zonal(zc, dir, f);
  return true;
}

void shd_sphere_logs(vec3 p, vec3 n, inout float f[SHL_K], out bool any_used) {
  any_used = false;
  int count = shd_sphere_count();
  for (int i = 0; i < count; i++) {
    any_used = shd_add_sphere_log(p, n, shd_sphere_at(i), f) || any_used;
  }
  /* the tile's sphere groups (tile_lists.glsl; none without SHD_TILES): a group wholly above the pixel's tangent
     plane adds its fold, one wholly below is skipped (as its spheres would be), one the plane cuts is shaded
     sphere by sphere */
  int ng = shd_group_count();
  for (int g = 0; g < ng; g++) {
    vec4 cone = shd_group_cone(g);
    float c = dot(n, cone.xyz);
    if (c <= -cone.w) { continue; }
    if (c > cone.w) { shd_group_log(g, p, f); any_used = true; continue; }
    ivec2 members = shd_group_members(g);
    for (int k = 0; k < members.y; k++) {
      any_used = shd_add_sphere_log(p, n, shd_group_sphere(members, k), f) || any_used;
    }
  }
}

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
   first ``count`` spheres are tested (all of them for local lights; for the cap suns the tile list's sun
   count: the tile cull puts the spheres that may overlap a sun's cap from the tile first);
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
  vec3 p = shd_world_pos;
  vec3 n = shd_surface_normal();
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
  /* the tile's folded far spheres (SHD_TILES: their log-SH seen from the tile, tile_lists.glsl; none
     otherwise) start the pixel's log sum */
  bool far_used = shd_far_log(p, f);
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
    /* the unshadowed light: ``open_light``, no sphere on any light and no far log */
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
  vec3 albedo = shd_surface_albedo();
  frag_color = vec4(albedo / SHD_PI * irr, 1.0);
#endif
}
