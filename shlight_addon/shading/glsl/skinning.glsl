/* SHD_SKINNED: linear-blend skinning of a receiver on the GPU (shading/skinning.py is its CPU twin).

   Resources (blender/gpu_skinning.py declares them):
   - shd_skin_data (FLOAT_2D, RGBA32F, SHD_SKIN_WIDTH texels a row): three texels per mesh vertex v,
     3v = rest position (object space), 3v + 1 = four bone indices, 3v + 2 = their weights, normalised by
     their sum as Blender's Armature modifier does (all 0: the vertex stays at rest);
   - shd_skin_adj (FLOAT_2D, RGBA32F): per face corner (grouped by vertex, or by smooth fan where the mesh
     has sharp edges or flat faces) the corner's next, previous and (quads) opposite vertex of its face, -1
     where the face is a triangle;
   - ShdBones shd_bones (uniform block): rows[3 b + r] = row r of bone b's object-space skinning matrix;
   - vertex inputs skin_vert (the mesh vertex of this drawn vertex) and skin_adj (first corner, count).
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
}
