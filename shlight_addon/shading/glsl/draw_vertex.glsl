/* The receivers' vertex shader (shader_source.vertex_source): world position and normal, UV, and the
   two-sided PRT slots (SHD_ROTATE_PRT: a self bake rotated from object space to world). */
void main() {
#ifdef SHD_SKINNED
  /* GPU skinning (glsl/skinning.glsl): this frame's position and vertex normal */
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
