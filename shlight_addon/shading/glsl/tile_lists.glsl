/* The shading's view of the frame's sphere lists. SHD_TILES (shading/tile_cull.py): the lists the tile cull
   wrote for the pixel's SHD_TILE x SHD_TILE tile and receiver layer (shd_tile_list, header texel (count, sun
   count, layer 0's receiver id)) and the layer's
   folded log at the pixel (shd_tile_fold: F(q) + (p - q) . dF, the fold's first-order parallax); otherwise every
   sphere of the spheres block (counts.x; counts.w for the cap suns) and no folded log. */
#ifdef SHD_TILES
ivec2 shd_tile_at = ivec2(0);
int shd_list_n = 0;
int shd_list_suns = 0;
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
}
int shd_sphere_at(int i) {
  vec4 t = texelFetch(shd_tile_list, ivec2(shd_tile_at.x * SHD_LIST_STRIDE + 1 + i / 4, shd_tile_at.y), 0);
  return int(t[i % 4] + 0.5);
}
int shd_sphere_count() { return shd_list_n; }
int shd_sun_sphere_count() { return shd_list_suns; }
bool shd_far_log(vec3 p, out float f[SHL_K]) {
  bool any = false;
  int base = shd_tile_at.x * SHD_FOLD_STRIDE;
  vec3 dp = p - texelFetch(shd_tile_fold, ivec2(base, shd_tile_at.y), 0).xyz;
  for (int q = 0; q < SHD_FOLD_VEC; q++) {
    vec4 t = texelFetch(shd_tile_fold, ivec2(base + 1 + q, shd_tile_at.y), 0);
    any = any || t != vec4(0.0);
    t += dp.x * texelFetch(shd_tile_fold, ivec2(base + 1 + SHD_FOLD_VEC + q, shd_tile_at.y), 0)
       + dp.y * texelFetch(shd_tile_fold, ivec2(base + 1 + 2 * SHD_FOLD_VEC + q, shd_tile_at.y), 0)
       + dp.z * texelFetch(shd_tile_fold, ivec2(base + 1 + 3 * SHD_FOLD_VEC + q, shd_tile_at.y), 0);
    for (int c = 0; c < 4; c++) {
      int i = 4 * q + c;
      if (i < SHL_K) { f[i] = t[c]; }
    }
  }
  return any;
}
#else
void shd_tile_begin() {}
int shd_sphere_at(int i) { return i; }
int shd_sphere_count() { return int(shd_scene.counts.x); }
int shd_sun_sphere_count() { return int(shd_scene.counts.w); }
bool shd_far_log(vec3 p, out float f[SHL_K]) {
  for (int i = 0; i < SHL_K; i++) { f[i] = 0.0; }
  return false;
}
#endif
