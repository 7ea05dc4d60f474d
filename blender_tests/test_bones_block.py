"""The ``ShdBones`` block (``shading.skinning.BONES``, a ``ubo_layout.Block``) and the frame's bones of every skinned
receiver at once (``skinning.frame_bones_blocks``, ``small_linalg.affine_inverses``).

* on the GPU: a shader declares the generated struct and transforms a point by each bone's rows as
  ``glsl/skinning.glsl`` does (``dot(shd_bones.rows[3 b + r], p)``); the points read back equal numpy's ``S_b p``
  for the matrices given, and bones past the packed ones read zero;
* the blocks of several receivers packed together equal Blender's formula worked out with ``numpy.linalg.inv``
  (``inv(premat) P_b inv(R_b) premat``, ``premat = inv(A_world) O_world``) per receiver, bone by bone;
* the closed-form affine inverses against ``numpy.linalg.inv``, a singular matrix giving the identity.
"""
import numpy as np

from helpers import fragment_pass_info, require_gpu, run_fragment_pass
from shlight_addon.shading import skinning as sk
from shlight_addon.small_linalg import affine_inverses


def _affine(rng, n):
    m = np.zeros((n, 4, 4))
    m[:, :3, :] = rng.normal(size=(n, 3, 4))
    m[:, 3, 3] = 1.0
    return m


def test_struct_is_generated_from_the_block():
    assert sk.bones_typedef() == "struct ShdBones {\n  vec4 rows[%d];\n};\n" % (3 * sk.BLOCK_BONES)
    assert sk.BONES.size == 3 * sk.BLOCK_BONES * 16


def test_gpu_skins_a_point_by_each_packed_bone():
    require_gpu()
    import gpu
    rng = np.random.default_rng(30)
    mats = _affine(rng, 7)
    p = np.array([0.3, -1.2, 2.0, 1.0])
    width = 9                                            # two pixels past the packed bones: zero rows
    info = fragment_pass_info()
    info.typedef_source(sk.bones_typedef())
    info.uniform_buf(0, "ShdBones", "shd_bones")
    info.fragment_source("""
void main() {
  int b = 3 * int(gl_FragCoord.x);
  vec4 p = vec4(0.3, -1.2, 2.0, 1.0);
  fragColor = vec4(dot(shd_bones.rows[b], p), dot(shd_bones.rows[b + 1], p), dot(shd_bones.rows[b + 2], p), 1.0);
}
""")
    shader = gpu.shader.create_from_info(info)
    ubo = gpu.types.GPUUniformBuf(sk.bones_block(mats))
    got = run_fragment_pass(shader, width, 1, lambda sh: sh.uniform_block("shd_bones", ubo))[0]
    np.testing.assert_allclose(got[:7, :3], (mats @ p)[:, :3], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(got[7:, :3], 0.0)


def test_frame_blocks_of_several_receivers_follow_blenders_formula():
    rng = np.random.default_rng(31)
    counts = [3, 5, 1]
    pose = _affine(rng, sum(counts))
    rest = _affine(rng, sum(counts))
    arm, obj = _affine(rng, 3), _affine(rng, 3)
    rest_inv = np.linalg.inv(rest)
    blocks = sk.frame_bones_blocks(pose, rest_inv, counts, arm, obj)
    assert blocks.shape == (3, sk.BONES.size // 4) and blocks.dtype == np.float32
    at = 0
    for r, n in enumerate(counts):
        premat = np.linalg.inv(arm[r]) @ obj[r]
        expect = np.linalg.inv(premat) @ pose[at:at + n] @ rest_inv[at:at + n] @ premat
        rows = blocks[r].reshape(sk.BLOCK_BONES, 3, 4)
        np.testing.assert_allclose(rows[:n], expect[:, :3, :], rtol=1e-4, atol=1e-4)
        np.testing.assert_array_equal(rows[n:], 0.0)
        at += n


def test_affine_inverses_match_numpy_and_a_singular_matrix_gives_the_identity():
    rng = np.random.default_rng(32)
    m = _affine(rng, 6)
    m[5, :3, :3] = 0.0
    got = affine_inverses(m)
    np.testing.assert_allclose(got[:5], np.linalg.inv(m[:5]), rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(got[5], np.eye(4))
