/* SHD_SKINNED: linear-blend skinning of a receiver on the GPU (shading/skinning.py is its CPU twin).

   Resources (blender/gpu_skinning.py declares them):
   - shd_skin_data (FLOAT_2D, RGBA32F, SHD_SKIN_WIDTH texels a row): three texels per mesh vertex v,
     3v = rest position (object space), 3v + 1 = four bone indices, 3v + 2 = their weights, normalised by
     their sum as Blender's Armature modifier does (all 0: the vertex stays at rest);
   - shd_skin_adj (FLOAT_2D, RGBA32F): per face corner (grouped by vertex, or by smooth fan where the mesh
     has sharp edges or flat faces) the corner's next, previous and (quads) opposite vertex of its face, -1
     where the face is a triangle;
   - ShdBones shd_bones (uniform block): rows[3 b + r] = row r of bone b's object-space skinning matrix;
   - vertex inputs skin_vert (the mesh vertex of this drawn vertex), skin_adj (first corner, count) and, for
     custom normals, skin_ref / skin_clnor (shd_custom_normal).
   The normal is Blender's vertex (or fan) normal of the deformed mesh: the corner-angle weighted sum of the
   group's faces' normals (triangle: cross of its edges; quad: cross of its diagonals), normalised. */
vec4 shd_skin_texel(sampler2D tex, int i)
{
  return texelFetch(tex, ivec2(i % SHD_SKIN_WIDTH, i / SHD_SKIN_WIDTH), 0);
}

vec3 shd_skinned_position(int v)
{
  vec4 rest = vec4(shd_skin_texel(shd_skin_data, 3 * v).xyz, 1.0);
  vec4 bone = shd_skin_texel(shd_skin_data, 3 * v + 1);
  vec4 weight = shd_skin_texel(shd_skin_data, 3 * v + 2);
  vec3 p = rest.xyz * (1.0 - (weight.x + weight.y + weight.z + weight.w));
  for (int k = 0; k < 4; k++) {
    if (weight[k] != 0.0) {
      int b = 3 * int(bone[k]);
      p += weight[k] * vec3(dot(shd_bones.rows[b], rest), dot(shd_bones.rows[b + 1], rest),
                            dot(shd_bones.rows[b + 2], rest));
    }
  }
  return p;
}

/* Blender's custom normal of the fan (lnor_space_define + lnor_space_custom_data_to_normal), from the deformed
   fan: skin_ref = (reference edge's vertex, other edge's vertex, the open fan's edge that is no corner's next
   edge or -1, 1), skin_clnor = the fan's custom data (short units). */
float shd_edge_angle(int w, vec3 pv, vec3 lnor)
{
  return acos(clamp(dot(normalize(shd_skinned_position(w) - pv), lnor), -1.0, 1.0));
}

vec3 shd_custom_normal(vec3 pv, vec3 lnor, int first, int last)
{
  const float pi2 = 6.283185307179586;
  const float trigo = 1.0 - 1e-6;
  vec3 vr = normalize(shd_skinned_position(int(skin_ref.x)) - pv);
  vec3 vo = normalize(shd_skinned_position(int(skin_ref.y)) - pv);
  float dr = dot(vr, lnor), dother = dot(vo, lnor);
  if (abs(dr) >= trigo || abs(dother) >= trigo) {
    return lnor;
  }
  float sum = 0.0;
  for (int e = first; e < last; e++) {
    sum += shd_edge_angle(int(shd_skin_texel(shd_skin_adj, e).x), pv, lnor);
  }
  int k = last - first;
  if (skin_ref.z >= 0.0) {
    sum += shd_edge_angle(int(skin_ref.z), pv, lnor);
    k += 1;
  }
  float ref_alpha = sum / float(max(k, 1));
  vr = normalize(vr - lnor * dr);
  vec3 vortho = normalize(cross(lnor, vr));
  vo = normalize(vo - lnor * dother);
  float d = dot(vr, vo);
  float ref_beta = pi2;
  if (d < trigo) {
    float b = acos(clamp(d, -1.0, 1.0));
    ref_beta = (dot(vortho, vo) < 0.0) ? pi2 - b : b;
  }
  float af = skin_clnor.x / 32767.0, bf = skin_clnor.y / 32767.0;
  if (af == 0.0 || ref_alpha == 0.0 || ref_beta == 0.0) {
    return lnor;
  }
  float alpha = ((af > 0.0) ? ref_alpha : pi2 - ref_alpha) * af;
  vec3 side = vr;
  if (bf != 0.0) {
    float beta = ((bf > 0.0) ? ref_beta : pi2 - ref_beta) * bf;
    side = vr * cos(beta) + vortho * sin(beta);
  }
  return lnor * cos(alpha) + side * sin(alpha);
}

void shd_skin(out vec3 position, out vec3 normal)
{
  int v = int(skin_vert);
  vec3 pv = shd_skinned_position(v);
  vec3 n = vec3(0.0);
  int first = int(skin_adj.x);
  int last = first + int(skin_adj.y);
  for (int e = first; e < last; e++) {
    vec4 a = shd_skin_texel(shd_skin_adj, e);
    vec3 pn = shd_skinned_position(int(a.x));
    vec3 pp = shd_skinned_position(int(a.y));
    vec3 fn = (a.z < 0.0) ? cross(pn - pv, pp - pv) : cross(pv - shd_skinned_position(int(a.z)), pn - pp);
    float len = length(fn);
    fn = (len > 0.0) ? fn / len : vec3(0.0, 0.0, 1.0);
    vec3 dp = pp - pv, dn = pn - pv;
    float lp = length(dp), ln = length(dn);
    float c = (lp > 0.0 && ln > 0.0) ? dot(dp / lp, dn / ln) : 1.0;
    n += fn * acos(clamp(c, -1.0, 1.0));
  }
  float nl = length(n);
  position = pv;
  normal = (nl > 0.0) ? n / nl : vec3(0.0, 0.0, 1.0);
  if (skin_ref.w > 0.5) {
    normal = shd_custom_normal(pv, normal, first, last);
  }
}
