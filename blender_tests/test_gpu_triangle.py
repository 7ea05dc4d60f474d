"""The headless GPU works: a GPUShaderCreateInfo shader draws a triangle into a float offscreen."""
import numpy as np

from helpers import require_gpu, run_fragment_pass


def test_triangle_offscreen_float_readback():
    require_gpu()
    import gpu
    info = gpu.types.GPUShaderCreateInfo()
    info.push_constant("VEC4", "tint")
    iface = gpu.types.GPUStageInterfaceInfo("shl_test_tri")
    iface.smooth("VEC2", "uv")
    info.vertex_in(0, "VEC2", "pos")
    info.vertex_out(iface)
    info.fragment_out(0, "VEC4", "fragColor")
    info.vertex_source("void main() { uv = pos * 0.5 + 0.5; gl_Position = vec4(pos, 0.0, 1.0); }")
    info.fragment_source("void main() { fragColor = vec4(uv, 0.0, 1.0) * tint; }")
    shader = gpu.shader.create_from_info(info)
    w = h = 16
    px = run_fragment_pass(shader, w, h, lambda sh: sh.uniform_float("tint", (2.0, 1.0, 1.0, 0.5)))
    # pixel centres: uv = (i + 0.5) / w, interpolated exactly; tint doubles red; alpha 0.5
    u = (np.arange(w) + 0.5) / w
    np.testing.assert_allclose(px[0, :, 0], 2.0 * u, atol=1e-5)
    np.testing.assert_allclose(px[:, 0, 1], (np.arange(h) + 0.5) / h, atol=1e-5)
    np.testing.assert_allclose(px[..., 3], 0.5, atol=1e-6)
