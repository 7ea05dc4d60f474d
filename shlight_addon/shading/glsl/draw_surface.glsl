/* The pixel's surface from the mesh passes' varyings: the shading normal (two-sided: a back face is
   shaded with the flipped normal) and the albedo (times the texture). */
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
