"""The world behind the receivers, as Blender draws it: one full-screen pass at the far plane.

Each pixel looks along its camera ray; the background is the world's Background node: a constant colour
times its strength, or an equirectangular Environment Texture (Blender's mapping,
``sh.projection.equirect_angles``: ``u = 0.5 - atan2(y, x) / 2 pi``, ``v = 0.5 + asin(z) / pi``, bilinear, wrapping in u)
times the strength. The world is read by ``lighting_arrays._world_source`` (the same reader as the SH lighting),
so what the receivers are lit by is what is drawn behind them. The pass is drawn after the receivers
with the depth test LESS_EQUAL at depth 1.0, so it fills only the pixels no receiver covered.
"""
import gpu
import numpy as np

from ..shading.ubo_layout import Block, Field
from . import compat, gpu_resources, lighting_arrays

#: the pass's uniform block (instance ``shd_world``): inverse view-projection, colour x strength, image flag
BLOCK = Block("ShlWorldBlock", [Field("inv_vp", "mat4"), Field("color", "vec4"), Field("use_image", "int")])

_FRAGMENT = """
void main()
{
  vec4 far = shd_world.inv_vp * vec4(ndc, 1.0, 1.0);
  vec4 near = shd_world.inv_vp * vec4(ndc, -1.0, 1.0);
  vec3 d = normalize(far.xyz / far.w - near.xyz / near.w);
  vec3 c = shd_world.color.rgb;
  if (shd_world.use_image != 0) {
    float u = 0.5 - atan(d.y, d.x) / 6.283185307179586;
    float v = 0.5 + asin(clamp(d.z, -1.0, 1.0)) / 3.141592653589793;
    /* bilinear, wrapping around in u (as the Environment Texture's Linear interpolation) */
    ivec2 size = textureSize(shd_image, 0);
    vec2 p = vec2(u * float(size.x), v * float(size.y)) - 0.5;
    vec2 f = fract(p);
    ivec2 i0 = ivec2(floor(p));
    int x0 = ((i0.x % size.x) + size.x) % size.x;
    int x1 = (x0 + 1) % size.x;
    int y0 = clamp(i0.y, 0, size.y - 1);
    int y1 = clamp(i0.y + 1, 0, size.y - 1);
    vec3 bottom = mix(texelFetch(shd_image, ivec2(x0, y0), 0).rgb, texelFetch(shd_image, ivec2(x1, y0), 0).rgb, f.x);
    vec3 top = mix(texelFetch(shd_image, ivec2(x0, y1), 0).rgb, texelFetch(shd_image, ivec2(x1, y1), 0).rgb, f.x);
    c *= mix(bottom, top, f.y);
  }
  frag_color = vec4(c, 1.0);
}
"""


def _build_shader():
    """The background shader and its full-screen batch. Built per frame: a shader built inside one render's
    GPU context was seen to crash (llvmpipe, bpy 5.0.1) when drawn in the next render's context."""
    from gpu_extras.batch import batch_for_shader
    iface = gpu.types.GPUStageInterfaceInfo("shlight_world_iface")
    iface.smooth("VEC2", "ndc")
    info = gpu.types.GPUShaderCreateInfo()
    info.typedef_source(BLOCK.glsl())
    info.uniform_buf(0, BLOCK.name, "shd_world")
    info.sampler(0, "FLOAT_2D", "shd_image")
    info.vertex_in(0, "VEC2", "pos")
    info.vertex_out(iface)
    info.fragment_out(0, "VEC4", "frag_color")
    info.vertex_source("void main() { ndc = pos; gl_Position = vec4(pos, 1.0, 1.0); }")
    info.fragment_source(_FRAGMENT)
    shader = gpu.shader.create_from_info(info)
    return shader, batch_for_shader(shader, "TRI_STRIP", {"pos": ((-1, -1), (1, -1), (-1, 1), (1, 1))})


def _environment_image(world):
    """The Environment Texture's bpy Image feeding the world's Background colour, or None."""
    for node in tree.nodes if (tree := compat.shader_nodes(world)) is not None else ():
        if node.type == "OUTPUT_WORLD" and node.is_active_output and node.inputs["Surface"].links:
            bg = node.inputs["Surface"].links[0].from_node
            links = bg.inputs["Color"].links if bg.type == "BACKGROUND" else ()
            src = links[0].from_node if links else None
            return src.image if src is not None and src.type == "TEX_ENVIRONMENT" else None
    return None


class WorldBackground:
    """What to draw behind a frame's receivers: ``color`` (3,) linear RGB (x strength) and ``image`` (a bpy
    Image sampled along the camera ray, multiplied by ``color``) or None; ``warnings`` as the lighting's."""

    def __init__(self, world):
        self.warnings = []
        source = lighting_arrays._world_source(world, self.warnings)
        self._shader, self._batch = _build_shader()     # before an offscreen is bound, as the textures
        self.image = None
        # a 1 x 1 white texture unless the world is an image (created before an offscreen is bound)
        self.texture = gpu_resources.texture(("world_background_white",), np.ones((1, 1, 4), np.float32))
        if source is None:
            self.color = np.zeros(3)
        elif source[0] == "color":
            self.color = np.asarray(source[1], np.float64)
        else:
            self.image = _environment_image(world)
            self.color = np.full(3, float(source[3]))
            pix = source[2]
            if pix.shape[2] != 4:
                pix = np.concatenate([pix[..., :3], np.ones(pix.shape[:2] + (1,), pix.dtype)], -1)
            # created here, before an offscreen is bound (offscreen.prepare_resources); cached per image key
            self.texture = gpu_resources.texture(("world_background",) + tuple(source[1]), pix)

    def draw(self, view_matrix, projection_matrix):
        """Draw into the bound framebuffer (its depth buffer decides which pixels are background)."""
        shader, batch = self._shader, self._batch
        inv_vp = np.linalg.inv(np.asarray(projection_matrix, np.float64) @ np.asarray(view_matrix, np.float64))
        ubo = gpu.types.GPUUniformBuf(BLOCK.pack({"inv_vp": inv_vp, "color": list(self.color) + [1.0],
                                                  "use_image": int(self.image is not None)}))
        gpu.state.depth_test_set("LESS_EQUAL")
        gpu.state.depth_mask_set(False)
        gpu.state.blend_set("NONE")
        shader.bind()
        shader.uniform_block("shd_world", ubo)
        shader.uniform_sampler("shd_image", self.texture)
        batch.draw(shader)
        gpu.state.depth_test_set("NONE")

