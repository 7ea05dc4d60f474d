/* GPU tile cull (shading/tile_cull.py): one invocation per SHD_TILE x SHD_TILE pixel tile, two receiver layers
   (layer 0: the pixels of the tile's lowest receiver id, layer 1: the others), each with its own bounds.
   Inputs: shd_gpos (world position xyz, receiver id + 2 in w; 0 where no receiver), shd_gnor (shading normal),
   the frame's ShdScene / ShdSpheres (/ ShdCaps) blocks and the blocker log table.
   Outputs, layer k of tile (tx, ty): shd_list_out row 2 ty + k, texels tx * SHD_LIST_STRIDE + ...: texel 0 =
   (count, sun count, layer 0's receiver id, groups), then the list entries, four per texel: entries 0.. the
   listed spheres, those that may overlap a cap sun first (the shader's sun loop tests only those); entries
   SHD_MAX_SPHERES - 1 downwards the groups' members. shd_fold_out row (2 ty + k) SHD_FOLD_ROWS + j, texels
   tx * SHD_FOLD_STRIDE + ...: record j = 0 the layer's fold (texel 0 = its centre q), j = 1 + g group g
   (texel 0 = cone axis and sine of its half-angle, texel 1 = first member, members); texels 2.. the folded
   log-SH seen from q, then its derivative along x, y, z (forward differences at q + h): the shading adds
   F(q) + (p - q) . dF. shd_cull.x = 1 / sin(theta_min) (influence reach), y = the largest tile radius over
   sphere distance that folds (parallax), z = 1: every sphere listed (the unculled reference), w = the cosine
   of the widest normal cone of a flat layer. A flat layer folds every sphere that passes; a curved one folds
   those above every tangent plane of its cone and groups the rest per source (SHD_GROUPS groups, cones up to
   SHD_GROUP_MAX_HALF), so the shading can test each group against the pixel's own tangent plane. */

/* some ray from a point of the ball (q, rho) in a direction within `a` of the unit `dir` meets the sphere
   (centre q + v, radius r): the rays lie in the cone {x : |x - q - s dir| <= rho + k s, s >= 0}, k = 2 sin(a/2)
   (exact minimum of |v - s dir| - k s over s >= 0) */
bool shd_cone_meets(vec3 v, float r, float rho, vec3 dir, float a) {
  if (a >= 1.0) { return true; }
  float k = 2.0 * sin(0.5 * a);
  float t = dot(v, dir);
  float h = length(v - t * dir);
  float c = sqrt(max(1.0 - k * k, 0.0));
  float R = r + rho;
  if (t + k * h / max(c, 1e-6) >= 0.0) { return h * c - k * t <= R * (1.0 + 1e-4) + 1e-6; }
  return length(v) <= R * (1.0 + 1e-4) + 1e-6;
}

/* 0: no pixel of the tile can see it (opacity 0, or below every tangent plane); 1: folded; 2: listed;
   3: listed, may overlap a cap sun */
int shd_cull_class(int s, vec3 q, float rho, vec3 axis, float cos_half, float sin_half, float idlo, float idhi) {
  vec4 sph = shd_spheres.sphere[s];
  vec4 info = shd_spheres.info[s];
  if (info.x <= 0.0) { return 0; }
  vec3 v = sph.xyz - q;
  float d = length(v);
  float r = sph.w;
  /* below every tangent plane: max over the cone's normals of v.n, plus rho, plus r, is <= 0 */
  float va = dot(v, axis);
  float vp = length(v - va * axis);
  /* max over n within the cone of dot(v, n) = d cos(max(angle(v, axis) - half, 0)) */
  float cv = va / max(d, 1e-30), sv = vp / max(d, 1e-30);
  float best = (cv >= cos_half) ? d : d * (cv * cos_half + sv * sin_half);
  if (best + rho + r <= 0.0) { return 0; }
#ifdef SHD_CAPS
  int ns = int(shd_caps.counts.x);
  for (int i = 0; i < ns; i++) {
    vec4 sd = shd_caps.sun_dir[i];
    if (shd_cone_meets(v, r, rho, sd.xyz, sd.w)) { return 3; }
  }
#endif
  if (shd_cull.z > 0.5) { return 2; }
  if (d - rho <= r * shd_cull.x) { return 2; }                    /* may subtend theta_min from the tile */
  if (rho > shd_cull.y * d) { return 2; }                         /* too close for one direction to stand for the tile */
  if (info.y >= 0.0 && info.y >= idlo - 0.5 && info.y <= idhi + 0.5) { return 2; }  /* maybe a receiver's own */
  int np = int(shd_scene.counts.y);
  for (int i = 0; i < np; i++) {
    vec4 pl = shd_scene.point_pos[i];
    vec3 w = pl.xyz - q;
    float dl = length(w);
    float rl = max(pl.w, 1e-4);
    if (dl <= rho * 1.001 + rl) { return 2; }
    float a = max(asin(min(1.0, rl / (dl - rho))), SHD_MIN_CAP) + asin(min(1.0, rho / dl));
    if (shd_cone_meets(v, r, rho, w / dl, a)) { return 2; }
  }
  int na = int(shd_scene.counts.z);
  for (int i = 0; i < na; i++) {
    vec4 ap = shd_scene.area_pos[i];
    vec3 w = ap.xyz - q;
    float dl = length(w);
    if (dl <= rho * 1.001) { return 2; }
    float solid = min(2.0 * SHD_PI, ap.w / ((dl - rho) * (dl - rho)));
    float a = acos(clamp(1.0 - solid / (2.0 * SHD_PI), -1.0, 1.0)) + asin(min(1.0, rho / dl));
    if (shd_cone_meets(v, r, rho, w / dl, a)) { return 2; }
  }
  return 1;
}

/* f += sign * the log-SH of the sphere (centre, radius) of opacity row `row` seen from p (the shading's
   per-pixel term of an unclipped sphere) */
void shd_fold_at(vec4 sph, float row, vec3 p, float sign, inout float f[SHL_K]) {
  vec3 v = sph.xyz - p;
  float d = length(v);
  float zc[SHL_N];
  shl_blocker_zonal_row(shd_blocker_table, asin(clamp(sph.w / d, 0.0, 1.0)), row, zc);
  for (int l = 0; l < SHL_N; l++) { zc[l] *= sign; }
  shl_add_rotated_zonal(zc, v / d, f);
}

/* list entry i = sphere s; four per texel, stored when a texel is full (the layer stores the last) */
void shd_put(ivec2 tile, inout int i, inout vec4 pack, int s) {
  pack[i % 4] = float(s);
  if (i % 4 == 3) { imageStore(shd_list_out, ivec2(tile.x * SHD_LIST_STRIDE + 1 + i / 4, tile.y), pack); pack = vec4(0.0); }
  i++;
}

/* f += the sphere's log-SH seen from q; g* += its forward differences at q + h along x, y, z (none where the
   tile's parallax rho / d is under SHD_GRAD_MIN: its first-order term is negligible there) */
void shd_fold_grad(vec4 sph, float row, vec3 q, float h, float rho, inout float f[SHL_K], inout float g0[SHL_K],
                   inout float g1[SHL_K], inout float g2[SHL_K]) {
  float here[SHL_K];
  for (int i = 0; i < SHL_K; i++) { here[i] = 0.0; }
  shd_fold_at(sph, row, q, 1.0, here);
  for (int i = 0; i < SHL_K; i++) { f[i] += here[i]; }
  if (rho < SHD_GRAD_MIN * length(sph.xyz - q)) { return; }
  for (int i = 0; i < SHL_K; i++) { g0[i] -= here[i]; g1[i] -= here[i]; g2[i] -= here[i]; }
  shd_fold_at(sph, row, q + vec3(h, 0.0, 0.0), 1.0, g0);
  shd_fold_at(sph, row, q + vec3(0.0, h, 0.0), 1.0, g1);
  shd_fold_at(sph, row, q + vec3(0.0, 0.0, h), 1.0, g2);
}

/* one fold record at (x, y) of the fold texture: texel 0 = a, 1 = b, then the log-SH and its gradient */
void shd_fold_store(ivec2 at, vec4 a, vec4 b, float h, float f[SHL_K], float g0[SHL_K], float g1[SHL_K],
                    float g2[SHL_K]) {
  int base = at.x * SHD_FOLD_STRIDE;
  imageStore(shd_fold_out, ivec2(base, at.y), a);
  imageStore(shd_fold_out, ivec2(base + 1, at.y), b);
  float inv = 1.0 / h;
  for (int q = 0; q < SHD_FOLD_VEC; q++) {
    vec4 t = vec4(0.0), t0 = vec4(0.0), t1 = vec4(0.0), t2 = vec4(0.0);
    for (int c = 0; c < 4; c++) {
      int i = 4 * q + c;
      if (i < SHL_K) { t[c] = f[i]; t0[c] = g0[i] * inv; t1[c] = g1[i] * inv; t2[c] = g2[i] * inv; }
    }
    imageStore(shd_fold_out, ivec2(base + 2 + q, at.y), t);
    imageStore(shd_fold_out, ivec2(base + 2 + SHD_FOLD_VEC + q, at.y), t0);
    imageStore(shd_fold_out, ivec2(base + 2 + 2 * SHD_FOLD_VEC + q, at.y), t1);
    imageStore(shd_fold_out, ivec2(base + 2 + 3 * SHD_FOLD_VEC + q, at.y), t2);
  }
}

/* group g of the layer at `row`: its cone (axis, sine of the half-angle), its members (entries first.., counted
   from the back of the list) and its fold */
void shd_group_store(ivec2 row, int g, vec3 axis, float sin_b, int first, int n, float h, float f[SHL_K],
                     float g0[SHL_K], float g1[SHL_K], float g2[SHL_K]) {
  shd_fold_store(ivec2(row.x, row.y * SHD_FOLD_ROWS + 1 + g), vec4(axis, sin_b), vec4(float(first), float(n), 0.0, 0.0),
                 h, f, g0, g1, g2);
}

/* every point of the sphere (v from q, distance d; ``rr`` = its radius + the tile's rho) is above the tangent plane
   of every normal in the cone (axis, cos_half, sin_half): the angle from the cone to v plus the sphere's angular
   radius from the ball is under 90 degrees */
bool shd_above_cone(vec3 v, float d, float rr, vec3 axis, float cos_half, float sin_half) {
  if (rr >= d) { return false; }
  float g = acos(clamp(dot(v, axis) / d, -1.0, 1.0)) + acos(clamp(cos_half, -1.0, 1.0)) + asin(rr / d);
  return g < 0.5 * SHD_PI;
}

/* group member m (0, 1, ...) = list entry SHD_MAX_SPHERES - 1 - m, stored when a texel is full */
void shd_put_back(ivec2 tile, inout int m, inout vec4 pack, int s) {
  int e = SHD_MAX_SPHERES - 1 - m;
  pack[e % 4] = float(s);
  if (e % 4 == 0) { imageStore(shd_list_out, ivec2(tile.x * SHD_LIST_STRIDE + 1 + e / 4, tile.y), pack); pack = vec4(0.0); }
  m++;
}

/* one layer of a tile: its pixels of the receiver id0 (layer 0) or of the others (layer 1), their ball, normal
   cone, list and fold in row 2 ty + layer */
void shd_cull_layer(ivec2 tile, int layer, float id0, ivec2 size) {
  ivec2 row = ivec2(tile.x, 2 * tile.y + layer);
  vec3 lo = vec3(1e30), hi = vec3(-1e30), nsum = vec3(0.0);
  float idlo = 1e30, idhi = -1e30;
  int n = 0;
  for (int y = 0; y < SHD_TILE; y++) {
    for (int x = 0; x < SHD_TILE; x++) {
      ivec2 px = tile * SHD_TILE + ivec2(x, y);
      if (px.x >= size.x || px.y >= size.y) { continue; }
      vec4 g = texelFetch(shd_gpos, px, 0);
      if (g.w < 0.5 || (abs(g.w - 2.0 - id0) < 0.5) != (layer == 0)) { continue; }
      lo = min(lo, g.xyz); hi = max(hi, g.xyz);
      idlo = min(idlo, g.w - 2.0); idhi = max(idhi, g.w - 2.0);
      nsum += texelFetch(shd_gnor, px, 0).xyz;
      n++;
    }
  }
  if (n == 0) {
    for (int q = 0; q < SHD_FOLD_STRIDE; q++) {
      imageStore(shd_fold_out, ivec2(row.x * SHD_FOLD_STRIDE + q, row.y * SHD_FOLD_ROWS), vec4(0.0));
    }
    imageStore(shd_list_out, ivec2(row.x * SHD_LIST_STRIDE, row.y), vec4(0.0, 0.0, id0, 0.0));
    return;
  }
  vec3 qc = 0.5 * (lo + hi);
  float rho = 0.5 * length(hi - lo) * (1.0 + 1e-4) + 1e-5 * (1.0 + length(qc));
  /* the normal cone: the mean normal and the widest angle from it */
  vec3 axis = length(nsum) > 1e-6 ? normalize(nsum) : vec3(0.0, 0.0, 1.0);
  float cos_half = 1.0;
  for (int y = 0; y < SHD_TILE; y++) {
    for (int x = 0; x < SHD_TILE; x++) {
      ivec2 px = tile * SHD_TILE + ivec2(x, y);
      if (px.x >= size.x || px.y >= size.y) { continue; }
      float w = texelFetch(shd_gpos, px, 0).w;
      if (w < 0.5 || (abs(w - 2.0 - id0) < 0.5) != (layer == 0)) { continue; }
      cos_half = min(cos_half, dot(normalize(texelFetch(shd_gnor, px, 0).xyz), axis));
    }
  }
  cos_half = clamp(cos_half - 1e-4, -1.0, 1.0);
  float sin_half = sqrt(max(1.0 - cos_half * cos_half, 0.0));
  int count = int(shd_scene.counts.x);
  int listed = 0;
  vec4 pack = vec4(0.0);
  int cls[SHD_MAX_SPHERES];                   /* each sphere's class, worked out once */
  for (int s = 0; s < count; s++) {           /* the spheres that may overlap a cap sun first */
    cls[s] = shd_cull_class(s, qc, rho, axis, cos_half, sin_half, idlo, idhi);
    if (cls[s] == 3) { shd_put(row, listed, pack, s); }
  }
  int suns = listed;
  bool curved = cos_half < shd_cull.w;
  float h = max(0.5 * rho, 1e-4 * (1.0 + length(qc)));
  float sin_lim = sin(SHD_GROUP_MAX_HALF);
  /* the tile's fold (all its pixels) and the open group's (pixels above its cone) at q, with their gradients */
  float f[SHL_K], g0[SHL_K], g1[SHL_K], g2[SHL_K];
  float e[SHL_K], e0[SHL_K], e1[SHL_K], e2[SHL_K];
  for (int i = 0; i < SHL_K; i++) { f[i] = 0.0; g0[i] = 0.0; g1[i] = 0.0; g2[i] = 0.0; }
  int groups = 0, members = 0, gfirst = 0;
  vec3 gaxis = vec3(0.0);
  float gsin = 0.0, gsrc = -2.0;
  vec4 bpack = vec4(0.0);
  for (int s = 0; s < count; s++) {
    int c = cls[s];
    if (c == 2) { shd_put(row, listed, pack, s); continue; }
    if (c != 1) { continue; }
    vec4 sph = shd_spheres.sphere[s];
    vec3 v = sph.xyz - qc;
    float d = length(v);
    if (curved && rho > SHD_CURVED_PARALLAX * d) { shd_put(row, listed, pack, s); continue; }
    if (!curved || shd_above_cone(v, d, sph.w + rho, axis, cos_half, sin_half)) {
      shd_fold_grad(sph, shd_spheres.info[s].z, qc, h, rho, f, g0, g1, g2);   /* every pixel sees all of it */
      continue;
    }
    /* a curved tile, some pixel's tangent plane may cut it: a group, tested against each pixel's plane */
    vec3 u = v / d;
    float sr = min(1.0, (sph.w + rho) / d);
    float src = shd_spheres.info[s].y;
    bool joins = false;
    if (members > gfirst && src == gsrc) {
      float ang = acos(clamp(dot(u, gaxis), -1.0, 1.0)) + asin(sr);
      if (ang <= SHD_GROUP_MAX_HALF) { joins = true; gsin = max(gsin, sin(ang)); }
    }
    if (!joins) {
      if (members > gfirst) {
        shd_group_store(row, groups, gaxis, gsin, gfirst, members - gfirst, h, e, e0, e1, e2);
        groups++;
        gfirst = members;
      }
      if (groups >= SHD_GROUPS || asin(sr) > SHD_GROUP_MAX_HALF) { shd_put(row, listed, pack, s); continue; }
      gaxis = u; gsin = sr; gsrc = src;
      for (int i = 0; i < SHL_K; i++) { e[i] = 0.0; e0[i] = 0.0; e1[i] = 0.0; e2[i] = 0.0; }
    }
    shd_fold_grad(sph, shd_spheres.info[s].z, qc, h, rho, e, e0, e1, e2);
    shd_put_back(row, members, bpack, s);
  }
  if (members > gfirst) {
    shd_group_store(row, groups, gaxis, gsin, gfirst, members - gfirst, h, e, e0, e1, e2);
    groups++;
  }
  /* the last texels of the front (listed) and back (group members) runs, merged where they share one */
  int tf = listed / 4, tb = (SHD_MAX_SPHERES - members) / 4;
  bool front_open = listed % 4 != 0, back_open = members > 0 && (SHD_MAX_SPHERES - members) % 4 != 0;
  if (front_open && back_open && tf == tb) {
    for (int c = (SHD_MAX_SPHERES - members) % 4; c < 4; c++) { pack[c] = bpack[c]; }
    back_open = false;
  }
  if (front_open) { imageStore(shd_list_out, ivec2(row.x * SHD_LIST_STRIDE + 1 + tf, row.y), pack); }
  if (back_open) { imageStore(shd_list_out, ivec2(row.x * SHD_LIST_STRIDE + 1 + tb, row.y), bpack); }
  imageStore(shd_list_out, ivec2(row.x * SHD_LIST_STRIDE, row.y), vec4(float(listed), float(suns), id0, float(groups)));
  shd_fold_store(ivec2(row.x, row.y * SHD_FOLD_ROWS), vec4(qc, 0.0), vec4(0.0), h, f, g0, g1, g2);
}

void main() {
  ivec2 tile = ivec2(gl_GlobalInvocationID.xy);
  int ntx = int(shd_cull_grid.x), nty = int(shd_cull_grid.y);
  if (tile.x >= ntx || tile.y >= nty) { return; }
  ivec2 size = textureSize(shd_gpos, 0);
  float id0 = 1e30;                   /* layer 0: the lowest receiver id of the tile's pixels */
  for (int y = 0; y < SHD_TILE; y++) {
    for (int x = 0; x < SHD_TILE; x++) {
      ivec2 px = tile * SHD_TILE + ivec2(x, y);
      if (px.x >= size.x || px.y >= size.y) { continue; }
      float w = texelFetch(shd_gpos, px, 0).w;
      if (w >= 0.5) { id0 = min(id0, w - 2.0); }
    }
  }
  shd_cull_layer(tile, 0, id0, size);
  shd_cull_layer(tile, 1, id0, size);
}
