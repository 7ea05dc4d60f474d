"""The generated GLSL library compiles with Blender's gpu module (llvmpipe) and matches numpy to 1e-4.

Harness: one pixel column per test case, one pixel row per 4 outputs. Inputs go in an RGBA32F texture
(texelFetch, case = column, 4 inputs per row); the fragment shader unpacks them, calls the library
function and writes output floats 4*row .. 4*row+3 of its case.
"""
from math import ceil, pi

import numpy as np
import pytest

from helpers import fragment_pass_info, require_gpu, run_fragment_pass
from shlight_addon.sh import basis, glsl, logexp, products, tables, zonal

ORDERS_FULL = (4,)
ORDERS_COMPILE = (2, 3, 5, 6)


def _run(order, n_in, n_out, body, inputs, with_table=False, table_opacities=(1.0,), extra=""):
    """Run ``body`` (GLSL using ``float inp[n_in]`` and filling ``float outv[n_out]``) for each row of inputs;
    ``extra``: GLSL placed after the library (functions the body calls)."""
    import gpu
    n_cases = inputs.shape[0]
    in_rows = int(ceil(n_in / 4.0))
    out_rows = int(ceil(n_out / 4.0))
    packed = np.zeros((n_cases, in_rows * 4), np.float32)
    packed[:, :n_in] = inputs
    tex_data = np.ascontiguousarray(packed.reshape(n_cases, in_rows, 4).transpose(1, 0, 2))  # (rows, cases, 4)
    info = fragment_pass_info()
    info.sampler(0, "FLOAT_2D", "inTex")
    if with_table:
        info.sampler(1, "FLOAT_2D", "shlTable")
    src = glsl.glsl_library(order) + extra + """
void main() {
  int cs = int(gl_FragCoord.x);
  int row = int(gl_FragCoord.y);
  float inp[%(nin4)d];
  for (int r = 0; r < %(in_rows)d; r++) {
    vec4 t = texelFetch(inTex, ivec2(cs, r), 0);
    inp[4 * r] = t.x; inp[4 * r + 1] = t.y; inp[4 * r + 2] = t.z; inp[4 * r + 3] = t.w;
  }
  float outv[%(nout4)d];
  for (int i = 0; i < %(nout4)d; i++) { outv[i] = 0.0; }
  %(body)s
  fragColor = vec4(outv[4 * row], outv[4 * row + 1], outv[4 * row + 2], outv[4 * row + 3]);
}
""" % dict(nin4=in_rows * 4, in_rows=in_rows, nout4=out_rows * 4, body=body)
    info.fragment_source(src)
    shader = gpu.shader.create_from_info(info)
    in_tex = gpu.types.GPUTexture((n_cases, in_rows), format="RGBA32F",
                                  data=gpu.types.Buffer("FLOAT", tex_data.size, tex_data.ravel()))
    table_tex = None
    if with_table:
        td = glsl.blocker_table_texture(order, table_opacities)
        table_tex = gpu.types.GPUTexture((td.shape[1], td.shape[0]), format="RGBA32F",
                                         data=gpu.types.Buffer("FLOAT", td.size, td.ravel()))

    def bind(sh):
        sh.uniform_sampler("inTex", in_tex)
        if with_table:
            sh.uniform_sampler("shlTable", table_tex)

    px = run_fragment_pass(shader, n_cases, out_rows, bind)
    px = px.reshape(out_rows, n_cases, 4).transpose(1, 0, 2).reshape(n_cases, out_rows * 4)
    return px[:, :n_out]


def _copy(name, start, count):
    return "float %s[%d]; for (int i = 0; i < %d; i++) { %s[i] = inp[%d + i]; }" % (name, count, count, name, start)


def _store(name, count):
    return "for (int i = 0; i < %d; i++) { outv[i] = %s[i]; }" % (count, name)


def _close(gpu_out, ref, rel=1e-4):
    """Match within ``rel`` relative to each case's largest reference magnitude (float32 GPU arithmetic)."""
    scale = np.maximum(np.abs(ref).max(axis=1, keepdims=True), 1e-6)
    err = np.abs(gpu_out - ref) / scale
    assert err.max() <= rel, "max relative error %.3g" % err.max()


def _unit(rng, n):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _log_sets(order, rng, n_cases, max_blockers=16):
    """Realistic log vectors: sums of 1..max_blockers table blockers above +z."""
    tab = tables.blocker_log_table(order)
    out = np.zeros((n_cases, order * order))
    for c in range(n_cases):
        nb = rng.integers(1, max_blockers + 1)
        d = _unit(rng, nb)
        d[:, 2] = np.abs(d[:, 2]) + 0.2
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        out[c] = zonal.rotate_zonal(tab.lookup(np.radians(rng.uniform(3, 35, nb)), rng.uniform(0.3, 1, nb)),
                                    d).sum(axis=0)
    return out


@pytest.fixture(scope="module")
def gpu_ready():
    require_gpu()


@pytest.mark.parametrize("order", ORDERS_FULL + ORDERS_COMPILE)
def test_basis_and_triple_on_gpu(gpu_ready, order):
    rng = np.random.default_rng(order)
    k = order * order
    d = _unit(rng, 24)
    got = _run(order, 3, k, "float y[SHL_K]; shl_basis(vec3(inp[0], inp[1], inp[2]), y); " + _store("y", k), d)
    _close(got, basis.eval_basis(d, order))
    a, b = rng.normal(size=(24, k)), rng.normal(size=(24, k))
    body = _copy("a", 0, k) + _copy("b", k, k) + "float c[SHL_K]; shl_triple(a, b, c); " + _store("c", k)
    got = _run(order, 2 * k, k, body, np.concatenate([a, b], axis=1))
    _close(got, products.triple_product(a, b))


@pytest.mark.parametrize("order", ORDERS_FULL)
def test_zonal_square_dot_on_gpu(gpu_ready, order):
    rng = np.random.default_rng(10 + order)
    k = order * order
    n = 24
    z, d, f = rng.normal(size=(n, order)), _unit(rng, n), rng.normal(size=(n, k))
    body = (_copy("z", 0, order) + _copy("f", order + 3, k)
            + "shl_add_rotated_zonal(z, vec3(inp[%d], inp[%d], inp[%d]), f); " % (order, order + 1, order + 2)
            + _store("f", k))
    got = _run(order, order + 3 + k, k, body, np.concatenate([z, d, f], axis=1))
    _close(got, f + zonal.rotate_zonal(z, d))
    a = rng.normal(size=(n, k))
    got = _run(order, k, k, _copy("a", 0, k) + "float c[SHL_K]; shl_square(a, c); " + _store("c", k), a)
    _close(got, products.square(a))
    b = rng.normal(size=(n, k))
    got = _run(order, 2 * k, 1, _copy("a", 0, k) + _copy("b", k, k) + "outv[0] = shl_dot(a, b);",
               np.concatenate([a, b], axis=1))
    _close(got, products.double_product(a, b)[:, None])


@pytest.mark.parametrize("order", ORDERS_FULL)
def test_exp_ol_and_hde_on_gpu(gpu_ready, order):
    rng = np.random.default_rng(20 + order)
    k = order * order
    f = _log_sets(order, rng, 32)
    got = _run(order, k, k, _copy("f", 0, k) + "float g[SHL_K]; shl_exp_ol(f, g); " + _store("g", k), f)
    _close(got, logexp.exp_ol(f))
    got = _run(order, k, k, _copy("f", 0, k) + "float g[SHL_K]; shl_exp_hde(f, g); " + _store("g", k), f)
    # squarings amplify float32 rounding: compare with the unoccluded DC as the scale
    ref = logexp.exp_hde(f)
    assert np.abs(got - ref).max() <= 1e-4 * logexp.SQRT_4PI
    norms = np.sqrt(np.sum(f[:, 1:] ** 2, axis=1))
    assert logexp.hde_squarings(norms).max() >= 2  # the loop really ran


@pytest.mark.parametrize("order", ORDERS_FULL + (6,))
def test_blocker_table_lookup_on_gpu(gpu_ready, order):
    rng = np.random.default_rng(30 + order)
    n = 40
    alpha = rng.uniform(0.0, pi / 2, n)
    opacity = rng.uniform(0.0, 1.0, n)
    opacity[:4] = (0.0, 1.0, 1.0, 0.5)                  # the ends, a repeat and a grid value
    # the GPU reads the table interpolated in opacity on the CPU (one row set per case, row = case index)
    # and interpolates in alpha; the reference is the CPU's own bilinear lookup in both
    body = "float z[SHL_N]; shl_blocker_zonal_row(shlTable, inp[0], inp[1], z); " + _store("z", order)
    got = _run(order, 2, order, body, np.stack([alpha, np.arange(n, dtype=float)], axis=1), with_table=True,
               table_opacities=opacity)
    ref = tables.blocker_log_table(order).lookup(alpha, opacity)
    assert np.abs(got - ref).max() <= 1e-4 * max(1.0, np.abs(ref).max())


def test_cap_overlap_on_gpu_matches_the_reference(gpu_ready):
    """``shader_source.cap_overlap_source()`` (the vector form without trigonometry the shader's light loops
    use) against ``reference.cap_overlap`` (float64, L'Huilier; itself held to quadrature in
    test_shading_lighting) over lights of 0.26 (Blender's default sun) to 60 degrees and sphere caps of 0.1 to
    89 degrees, apart, crossing, nearly tangent and contained: within 1e-4 of the smaller cap's solid angle at
    99% of the cases and 3e-3 at all (the worst: a 0.1 degree cap a 5000th of its width from being inside a
    60 degree light, where the rim crossing's height is a square root of a float32 difference; the angle form
    it replaced was off by up to 9x the small cap there)."""
    from shlight_addon.shading import shader_source
    from shlight_addon.shading.reference import cap_overlap
    rng = np.random.default_rng(11)
    rows = []
    for a1 in np.radians([0.26, 2.0, 20.0, 60.0]):
        for a2 in np.radians([0.1, 1.0, 10.0, 45.0, 89.0]):
            lo, hi = abs(a1 - a2), a1 + a2
            ds = np.concatenate([np.linspace(0.0, min(hi * 1.2, pi), 24), lo + (hi - lo) * np.array([1e-3, 0.5, 0.999]),
                                 rng.uniform(lo, min(hi, pi), 8)])
            for d in ds:
                rows.append((a1, a2, d))
    a1, a2, d = np.array(rows).T
    axis = _unit(rng, len(d))
    side = np.cross(axis, _unit(rng, len(d)))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    light = axis.astype(np.float32)
    u = (np.cos(d)[:, None] * axis + np.sin(d)[:, None] * side)
    u = (u / np.linalg.norm(u, axis=1, keepdims=True)).astype(np.float32)
    l64, u64 = light.astype(np.float64), u.astype(np.float64)
    l64 /= np.linalg.norm(l64, axis=1, keepdims=True)
    u64 /= np.linalg.norm(u64, axis=1, keepdims=True)
    d_in = 2.0 * np.arcsin(np.clip(np.linalg.norm(l64 - u64, axis=1) / 2.0, 0.0, 1.0))   # what the GPU is given
    ref = cap_overlap(d_in, a1, a2)
    inputs = np.c_[light, np.sin(a1), 2.0 * np.sin(0.5 * a1) ** 2, u, np.sin(a2)]
    extra = "#define SHD_PI %r\n" % pi + shader_source.cap_overlap_source()
    body = ("outv[0] = shd_cap_overlap(vec3(inp[0], inp[1], inp[2]), inp[3], inp[4], "
            "vec3(inp[5], inp[6], inp[7]), inp[8]);")
    got = _run(4, 9, 1, body, inputs, extra=extra)[:, 0]
    small = 2.0 * pi * (1.0 - np.cos(np.minimum(a1, a2)))
    err = np.abs(got - ref) / small
    print("cap overlap on the GPU: %d cases, max error %.2e of the smaller cap (partial cases %d)"
          % (len(d), err.max(), int(np.count_nonzero((ref > 0) & (ref < small * 0.999)))))
    assert np.count_nonzero((ref > 0) & (ref < 0.999 * small)) > 200     # the crossing cases are there
    assert np.percentile(err, 99) < 1e-4 and err.max() < 3e-3
