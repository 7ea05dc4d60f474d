/* Benchmark baseline ("plain diffuse pass"): albedo x (ambient + E max(0, n.l)), no SH at all;
   ambient = mean world radiance (light[0] / sqrt(4 pi)), l / E = params.yzw / params.x (draw.py). */
void main() {
  vec3 n = shd_surface_normal();
  vec3 albedo = shd_surface_albedo();
  vec3 ambient = shd_scene.light[0].rgb / SHL_SQRT_4PI;
  float ndl = max(0.0, dot(n, shd_scene.params.yzw));
  frag_color = vec4(albedo * (ambient + shd_scene.params.x / SHD_PI * ndl), 1.0);
}
