/* shd_cap_overlap: the solid angle of the intersection of two caps (reference.cap_overlap), in a
   vector form without trigonometry but three atan; see shader_source.cap_overlap_source. */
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
