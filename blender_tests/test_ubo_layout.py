"""shading/ubo_layout: one block description -> GLSL struct + std140 bytes.

* offsets against the std140 rules worked out by hand for a mixed block (OpenGL 4.6 spec, 7.6.2.2);
* on the GPU: a shader declares the generated struct, reads every component of every field (scalars, vec2,
  vec3 followed by a scalar, int / ivec4, arrays of scalars and vec3, mat4 and a mat4 array) and writes them
  to a float offscreen; the values read back equal the packed ones, and ``M * v`` in GLSL equals numpy's
  ``M @ v`` for the (row, column) matrix given to ``pack``.
"""
import numpy as np
import pytest

from helpers import fragment_pass_info, require_gpu, run_fragment_pass
from shlight_addon.shading.ubo_layout import Block, Field

MIXED = Block("ShlTestBlock", [
    Field("a", "float"),            # 0
    Field("uv", "vec2"),            # 8
    Field("p", "vec3"),             # 16 (+ explicit pad to 32)
    Field("s", "float"),            # 32
    Field("n", "int"),              # 36
    Field("w", "float", 3),         # 48, stride 16 -> 96
    Field("q", "vec4"),             # 96
    Field("m", "mat4"),             # 112
    Field("iv", "ivec4"),           # 176
    Field("dirs", "vec3", 2),       # 192, stride 16 -> 224
    Field("ms", "mat4", 2),         # 224 -> 352
    Field("tail", "float"),         # 352 -> size 368
])


def test_offsets_follow_std140_by_hand():
    assert MIXED.offsets == {"a": 0, "uv": 8, "p": 16, "s": 32, "n": 36, "w": 48, "q": 96, "m": 112, "iv": 176,
                             "dirs": 192, "ms": 224, "tail": 352}
    assert MIXED.size == 368
    assert "  vec3 p;\n  float _pad_p;\n" in MIXED.glsl() and "  float w[3];\n" in MIXED.glsl()


def test_pack_places_values_and_rejects_bad_input():
    m = np.arange(16.0).reshape(4, 4)
    raw = np.frombuffer(MIXED.pack({"w": [1.0, 2.0, 3.0], "m": m, "n": -7}), dtype=np.float32)
    ints = np.frombuffer(MIXED.pack({"n": -7}), dtype=np.int32)
    assert ints[36 // 4] == -7
    np.testing.assert_array_equal(raw[48 // 4:96 // 4], [1, 0, 0, 0, 2, 0, 0, 0, 3, 0, 0, 0])
    np.testing.assert_array_equal(raw[112 // 4:176 // 4], m.T.ravel())    # columns contiguous
    with pytest.raises(ValueError, match="no field"):
        MIXED.pack({"nope": 1.0})
    with pytest.raises(ValueError, match="component"):
        MIXED.pack({"p": [1.0, 2.0]})
    with pytest.raises(ValueError, match="not one of"):
        Field("x", "dvec3")


def _reads(values):
    """``[(GLSL expression, expected float)]`` for every component of every field of MIXED."""
    out = [("blk.a", values["a"]), ("blk.s", values["s"]), ("float(blk.n)", values["n"]),
           ("blk.tail", values["tail"])]
    out += [("blk.uv[%d]" % i, values["uv"][i]) for i in range(2)]
    out += [("blk.p[%d]" % i, values["p"][i]) for i in range(3)]
    out += [("blk.q[%d]" % i, values["q"][i]) for i in range(4)]
    out += [("float(blk.iv[%d])" % i, values["iv"][i]) for i in range(4)]
    out += [("blk.w[%d]" % i, values["w"][i]) for i in range(3)]
    out += [("blk.dirs[%d][%d]" % (j, i), values["dirs"][j][i]) for j in range(2) for i in range(3)]
    out += [("blk.m[%d][%d]" % (c, r), values["m"][r, c]) for r in range(4) for c in range(4)]
    out += [("blk.ms[%d][%d][%d]" % (k, c, r), values["ms"][k][r, c])
            for k in range(2) for r in range(4) for c in range(4)]
    v = np.array([0.5, -1.25, 2.0, 1.0])
    mv = values["m"] @ v
    out += [("(blk.m * vec4(0.5, -1.25, 2.0, 1.0))[%d]" % i, mv[i]) for i in range(4)]
    return out


def test_gpu_reads_every_packed_field():
    require_gpu()
    import gpu
    rng = np.random.default_rng(140)
    values = {"a": 1.5, "uv": [2.25, -3.5], "p": [4.0, 5.5, -6.75], "s": 7.125, "n": -42,
              "w": [8.5, 9.25, -10.0], "q": [11.0, 12.5, 13.0, -14.5], "m": rng.normal(size=(4, 4)).round(3),
              "iv": [3, -5, 70000, 1 << 20], "dirs": [[0.25, 0.5, 0.75], [-1.0, -2.0, -3.0]],
              "ms": rng.normal(size=(2, 4, 4)).round(3), "tail": 99.5}
    reads = _reads(values)
    n = len(reads)
    width = (n + 3) // 4
    body = "\n".join("  vals[%d] = %s;" % (i, expr) for i, (expr, _v) in enumerate(reads))
    info = fragment_pass_info()
    info.typedef_source(MIXED.glsl())
    info.uniform_buf(0, MIXED.name, "blk")
    info.fragment_source("""
void main() {
  float vals[%d];
  for (int i = 0; i < %d; i++) { vals[i] = 0.0; }
%s
  int px = int(gl_FragCoord.x);
  fragColor = vec4(vals[4 * px], vals[4 * px + 1], vals[4 * px + 2], vals[4 * px + 3]);
}
""" % (4 * width, 4 * width, body))
    shader = gpu.shader.create_from_info(info)
    ubo = gpu.types.GPUUniformBuf(MIXED.pack(values))
    got = run_fragment_pass(shader, width, 1, lambda sh: sh.uniform_block("blk", ubo)).reshape(-1)[:n]
    expect = np.array([v for _e, v in reads], dtype=np.float64)
    bad = [(reads[i][0], got[i], expect[i]) for i in np.nonzero(~np.isclose(got, expect, rtol=1e-6, atol=1e-5))[0]]
    assert not bad, bad
