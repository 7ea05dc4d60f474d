"""GPU volume sampling (texelFetch + manual trilinear) against numpy ``sample_volumes``; probe overlay render."""
import bpy
import numpy as np

from helpers import require_gpu
from shlight_addon.bake.probe_volume import ProbeGrid, probe_positions, sample_volumes
from shlight_addon.sh.basis import SQRT_4PI


def box_matrix(centre, half, angle=0.0):
    c, s = np.cos(angle), np.sin(angle)
    m = np.eye(4)
    m[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag(half)
    m[:3, 3] = centre
    return m


def random_grid(matrix, res, order, rng, invalid_fraction=0.2, dead_corner=False):
    k = order * order
    coeffs = rng.normal(size=tuple(res) + (k,))
    valid = rng.random(res) >= invalid_fraction
    if dead_corner:  # a block of invalid probes so some cells have no valid corner (nearest-probe fallback)
        valid[:3, :3, :3] = False
    valid[-1, -1, -1] = True
    return ProbeGrid(matrix, res, order, coeffs, valid)


def read_pixels(fb, w, h):
    """``(h, w, 4)`` float pixels. A multi-dimensional ``gpu.types.Buffer`` exports reversed strides to numpy
    in bpy 5.0.1 (``np.asarray`` scrambles it), so flatten its dimensions first."""
    buf = fb.read_color(0, 0, w, h, 4, 0, "FLOAT")
    buf.dimensions = w * h * 4
    return np.array(buf, dtype=np.float32).reshape(h, w, 4)


def gpu_sample(grids, points, order):
    import gpu
    from gpu_extras.batch import batch_for_shader
    from shlight_addon.blender.volume_gpu import VolumeTextures, add_to_create_info
    from shlight_addon.shading import volume_glsl
    k = order * order
    n = len(points)
    w = 32
    h = (n + w - 1) // w
    pts = np.zeros((h * w, 4), np.float32)
    pts[:n, :3] = points
    info = gpu.types.GPUShaderCreateInfo()
    add_to_create_info(info, first_sampler_slot=1, ubo_slot=0)
    info.sampler(0, "FLOAT_2D", "points")
    info.push_constant("INT", "chunk")
    info.vertex_in(0, "VEC2", "pos")
    info.fragment_out(0, "VEC4", "fragColor")
    info.vertex_source("void main() { gl_Position = vec4(pos, 0.0, 1.0); }")
    info.fragment_source(volume_glsl.library_source(order) + """
void main() {
  vec3 p = texelFetch(points, ivec2(gl_FragCoord.xy), 0).xyz;
  float v[SHL_VOL_K];
  shl_volume_sample(p, v);
  vec4 o = vec4(0.0);
  for (int c = 0; c < 4; c++) { int i = 4 * chunk + c; if (i < SHL_VOL_K) { o[c] = v[i]; } }
  fragColor = o;
}
""")
    shader = gpu.shader.create_from_info(info)
    tex = gpu.types.GPUTexture((w, h), format="RGBA32F", data=gpu.types.Buffer("FLOAT", pts.size, pts.ravel()))
    volumes = VolumeTextures(grids, order)
    batch = batch_for_shader(shader, "TRIS", {"pos": [(-1, -1), (3, -1), (-1, 3)]})
    off = gpu.types.GPUOffScreen(w, h, format="RGBA32F")
    out = np.zeros((h * w, 4 * ((k + 3) // 4)), np.float32)
    try:
        with off.bind():
            fb = gpu.state.active_framebuffer_get()
            for chunk in range((k + 3) // 4):
                fb.clear(color=(0, 0, 0, 0))
                shader.bind()
                volumes.bind(shader)
                shader.uniform_sampler("points", tex)
                shader.uniform_int("chunk", chunk)
                batch.draw(shader)
                px = read_pixels(fb, w, h).reshape(h * w, 4)
                out[:, 4 * chunk:4 * chunk + 4] = px
    finally:
        off.free()
    return out[:n, :k]


def test_gpu_sampling_matches_numpy():
    require_gpu()
    rng = np.random.default_rng(7)
    order = 4
    big = random_grid(box_matrix((0.0, 0.0, 0.0), (3.0, 2.0, 1.5)), (6, 5, 4), order, rng, dead_corner=True)
    small = random_grid(box_matrix((1.0, 0.5, 0.2), (0.8, 0.6, 0.5), angle=0.6), (3, 4, 2), order, rng)
    apart = random_grid(box_matrix((6.0, 0.0, 0.0), (1.0, 1.0, 1.0), angle=-0.3), (2, 2, 3), order, rng)
    grids = [big, small, apart]
    pts = rng.uniform((-4.0, -3.0, -2.0), (8.0, 3.0, 2.0), (2000, 3))
    pts = np.vstack([pts, small.positions().reshape(-1, 3) * 0.999 + 0.001 * small.matrix[:3, 3],
                     rng.uniform(-3, -1.2, (200, 3)) * (1.0, 0.66, 0.5)])  # the dead-corner region
    # drop points within 1e-3 of a box face: float32 inside tests may differ there
    keep = np.ones(len(pts), bool)
    for g in grids:
        inv = np.linalg.inv(g.matrix)
        local = pts @ inv[:3, :3].T + inv[:3, 3]
        keep &= np.abs(np.abs(local).max(axis=1) - 1.0) > 1e-3
    pts = pts[keep]
    ref, inside = sample_volumes(grids, pts, order=order)
    assert inside.sum() > 500 and (~inside).sum() > 100
    # some points must take the nearest-valid fallback (cells of the big grid with no valid corner)
    local = (pts - big.matrix[:3, 3]) / np.diag(big.matrix)[:3]
    u = (local + 1) * 0.5 * (big.resolution - 1)
    i0 = np.clip(np.floor(u).astype(int), 0, big.resolution - 2)
    corners = [big.valid[tuple((i0 + (a, b, c)).T)] for a in (0, 1) for b in (0, 1) for c in (0, 1)]
    in_big_only = (np.abs(local).max(axis=1) < 1) & (np.linalg.norm(pts - small.matrix[:3, 3], axis=1) > 1.2)
    assert (in_big_only & ~np.any(corners, axis=0)).sum() > 20
    got = gpu_sample(grids, pts, order)
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=0)
    # a second order (K = 9, padded/truncated records)
    ref3, _ = sample_volumes(grids, pts[:300], order=3)
    np.testing.assert_allclose(gpu_sample(grids, pts[:300], 3), ref3, atol=1e-4, rtol=0)


def test_gpu_sampling_with_no_volume_is_unshadowed():
    require_gpu()
    pts = np.random.default_rng(0).normal(size=(40, 3))
    got = gpu_sample([], pts, 2)
    np.testing.assert_allclose(got[:, 0], SQRT_4PI, rtol=1e-6)
    np.testing.assert_allclose(got[:, 1:], 0.0)


def test_probe_overlay_draws_dark_probes_darker(blank):
    require_gpu()
    import gpu
    from mathutils import Matrix
    from shlight_addon.blender import ops_volume
    from shlight_addon.blender.volume_storage import write_grid
    empty = bpy.data.objects.new("SH Volume", None)
    bpy.context.scene.collection.objects.link(empty)
    empty.shlight.kind = "VOLUME"
    empty.empty_display_type = "CUBE"
    empty.scale = (1.0, 0.25, 0.25)
    bpy.context.view_layer.update()
    m = np.array(empty.matrix_world)
    res = (2, 2, 2)
    coeffs = np.zeros(res + (4,))
    coeffs[0, ..., 0] = 0.1 * SQRT_4PI   # x = -1: dark probes
    coeffs[1, ..., 0] = 0.9 * SQRT_4PI   # x = +1: bright probes
    write_grid(empty, ProbeGrid(m, res, 2, coeffs, np.ones(res, bool)), baked_at="t")
    # camera looking down -z from above, orthographic-ish perspective
    view = np.array(Matrix.Translation((0.0, 0.0, -6.0)))
    f, near, far = 2.0, 0.1, 20.0
    proj = np.array([[f, 0, 0, 0], [0, f, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]])
    vp = proj @ view
    w = h = 96
    off = gpu.types.GPUOffScreen(w, h, format="RGBA32F")
    try:
        with off.bind():
            fb = gpu.state.active_framebuffer_get()
            fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
            ops_volume.draw_probes(vp, bpy.context.scene)
            px = read_pixels(fb, w, h)
    finally:
        off.free()

    def pixel(p):
        clip = vp @ np.r_[p, 1.0]
        ndc = clip[:2] / clip[3]
        x, y = ((ndc + 1) * 0.5 * (w, h)).astype(int)
        return px[y, x]

    pos = probe_positions(m, res)
    dark = pixel(pos[0, 0, 1])
    bright = pixel(pos[1, 0, 1])
    assert dark[3] == 1.0 and bright[3] == 1.0    # both drawn
    assert bright[0] > 0.6 and dark[0] < 0.2 and bright[0] > 4 * dark[0]
    # between the probes nothing is drawn
    assert pixel((pos[0, 0, 1] + pos[1, 0, 1]) / 2)[3] == 0.0
