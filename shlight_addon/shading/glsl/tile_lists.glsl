/* The shading's view of the frame's sphere lists. SHD_TILES (shading/tile_cull.py): the lists the tile cull
   wrote for the pixel's SHD_TILE x SHD_TILE tile and receiver layer (shd_tile_list, header texel (count, sun
   count, layer 0's receiver id)) and the layer's
   folded log at the pixel (shd_tile_fold: F(q) + (p - q) . dF, the fold's first-order parallax); otherwise every
   sphere of the spheres block (counts.x; counts.w for the cap suns) and no folded log. */
#ifdef SHD_TILES
ivec2 shd_tile_at = ivec2(0);
int shd_list_n = 0;
int shd_list_suns = 0;
int shd_list_groups = 0;
void shd_tile_begin() {
  /* the tile's layer of this pixel: row 2 ty for the receiver in the header's z (the tile's lowest id), 2 ty + 1
     for the others */
  ivec2 t = ivec2(gl_FragCoord.xy) / SHD_TILE;
  shd_tile_at = ivec2(t.x, 2 * t.y);
  vec4 h = texelFetch(shd_tile_list, ivec2(shd_tile_at.x * SHD_LIST_STRIDE, shd_tile_at.y), 0);
  if (abs(shd_object.flags.z - h.z) >= 0.5) {
    shd_tile_at.y += 1;
    h = texelFetch(shd_tile_list, ivec2(shd_tile_at.x * SHD_LIST_STRIDE, shd_tile_at.y), 0);
  }
  shd_list_n = int(h.x + 0.5);
  shd_list_suns = int(h.y + 0.5);
  shd_list_groups = int(h.w + 0.5);
}
int shd_sphere_at(int i) {
  vec4 t = texelFetch(shd_tile_list, ivec2(shd_tile_at.x * SHD_LIST_STRIDE + 1 + i / 4, shd_tile_at.y), 0);
  return int(t[i % 4] + 0.5);
}
int shd_sphere_count() { return shd_list_n; }
int shd_sun_sphere_count() { return shd_list_suns; }
/* f (+)= fold record j of the pixel's tile layer at p: F(q) + (p - q) . dF */
void shd_fold_record(int j, vec3 p, bool add, inout float f[SHL_K]) {
  int base = shd_tile_at.x * SHD_FOLD_STRIDE;
  int y = shd_tile_at.y * SHD_FOLD_ROWS;
  vec3 dp = p - texelFetch(shd_tile_fold, ivec2(base, y), 0).xyz;
  y += j;
  for (int q = 0; q < SHD_FOLD_VEC; q++) {
    vec4 t = texelFetch(shd_tile_fold, ivec2(base + 2 + q, y), 0)
           + dp.x * texelFetch(shd_tile_fold, ivec2(base + 2 + SHD_FOLD_VEC + q, y), 0)
           + dp.y * texelFetch(shd_tile_fold, ivec2(base + 2 + 2 * SHD_FOLD_VEC + q, y), 0)
           + dp.z * texelFetch(shd_tile_fold, ivec2(base + 2 + 3 * SHD_FOLD_VEC + q, y), 0);
    for (int c = 0; c < 4; c++) {
      int i = 4 * q + c;
      if (i < SHL_K) { f[i] = add ? f[i] + t[c] : t[c]; }
    }
  }
}
bool shd_far_log(vec3 p, out float f[SHL_K]) {
  for (int i = 0; i < SHL_K; i++) { f[i] = 0.0; }
  shd_fold_record(0, p, false, f);
  bool any = false;
  for (int i = 0; i < SHL_K; i++) { any = any || f[i] != 0.0; }
  return any;
}
/* the layer's sphere groups (curved layers): group g's cone from the tile (axis, sine of its half-angle), its
   member count and member k's sphere, its fold added at p */
int shd_group_count() { return shd_list_groups; }
vec4 shd_group_cone(int g) {
  return texelFetch(shd_tile_fold, ivec2(shd_tile_at.x * SHD_FOLD_STRIDE, shd_tile_at.y * SHD_FOLD_ROWS + 1 + g), 0);
}
ivec2 shd_group_members(int g) {
  vec4 t = texelFetch(shd_tile_fold, ivec2(shd_tile_at.x * SHD_FOLD_STRIDE + 1, shd_tile_at.y * SHD_FOLD_ROWS + 1 + g), 0);
  return ivec2(int(t.x + 0.5), int(t.y + 0.5));
}
int shd_group_sphere(ivec2 members, int k) { return shd_sphere_at(SHD_MAX_SPHERES - 1 - (members.x + k)); }
void shd_group_log(int g, vec3 p, inout float f[SHL_K]) { shd_fold_record(1 + g, p, true, f); }
#else
void shd_tile_begin() {}
int shd_sphere_at(int i) { return i; }
int shd_sphere_count() { return int(shd_scene.counts.x); }
int shd_sun_sphere_count() { return int(shd_scene.counts.w); }
bool shd_far_log(vec3 p, out float f[SHL_K]) {
  for (int i = 0; i < SHL_K; i++) { f[i] = 0.0; }
  return false;
}
int shd_group_count() { return 0; }
vec4 shd_group_cone(int g) { return vec4(0.0); }
ivec2 shd_group_members(int g) { return ivec2(0); }
int shd_group_sphere(ivec2 members, int k) { return 0; }
void shd_group_log(int g, vec3 p, inout float f[SHL_K]) {}
#endif
