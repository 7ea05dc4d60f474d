"""Linear-blend skinning as Blender's Armature modifier does it (vertex groups, no envelopes), numpy only.

The Blender layer (``blender/gpu_skinning.py``) reads the vertex groups once and the pose matrices every
frame; this module turns them into what the GPU variant ``SHD_SKINNED`` (``shading/glsl/skinning.glsl``)
needs and is the CPU twin of that shader (tests compare both with Blender's evaluated mesh).

Blender's formula (``armature_deform.cc``, vertex groups, linear blend), per vertex with rest position
``p`` (object space of the deformed mesh):

* ``premat = inv(A_world) @ O_world`` (armature and mesh object world matrices), ``q = premat p``;
* each vertex group named after a deforming bone ``b`` with weight ``w > 0`` adds ``w (C_b q - q)`` and
  ``w`` to the contribution sum ``c``, ``C_b = P_b @ inv(R_b)`` (``pose.bones[b].matrix`` times the inverse
  of ``bones[b].matrix_local``, both armature space);
* ``c > 1e-4``: ``q += sum / c`` (the weights normalised by their sum), else the vertex stays at rest;
* ``p' = inv(premat) q``.

So ``p' = S p`` with the object-space skinning matrix ``S = sum_b (w_b / c) inv(premat) C_b premat`` for
deformed vertices (``S = I`` otherwise): :func:`skinning_matrices` forms ``inv(premat) C_b premat`` per bone,
:class:`SkinWeights` holds the normalised weights (a vertex that stays at rest has all four weights 0; the
shader adds ``1 - sum w`` of the identity).
"""
from dataclasses import dataclass

import numpy as np

from ..small_linalg import affine_inverses, inv4
from .ubo_layout import Block, Field

#: bone influences per vertex the shader blends (one ``vec4`` of weights, one ``ivec4`` of bone indices)
MAX_INFLUENCES = 4
#: Blender's contribution threshold: a vertex whose deforming weights sum to no more than this stays at rest
MIN_CONTRIBUTION = 1e-4


@dataclass
class SkinWeights:
    """Per-vertex bone influences: ``index (V, 4) int32`` bone numbers (into the deforming bones),
    ``weight (V, 4) float32`` normalised by their sum (0 for unused slots and for vertices that stay at rest),
    ``influences (V,) int32`` how many deforming groups of non-zero weight each vertex has (may exceed
    ``MAX_INFLUENCES``: then :meth:`fits` is False and the receiver takes the read path)."""

    index: np.ndarray
    weight: np.ndarray
    influences: np.ndarray

    @property
    def max_influences(self):
        return int(self.influences.max()) if self.influences.size else 0

    def fits(self):
        return self.max_influences <= MAX_INFLUENCES

    def histogram(self):
        """``[vertices with 0, 1, 2, ... influences]``."""
        return np.bincount(self.influences, minlength=MAX_INFLUENCES + 1).tolist()


def skin_weights(vertex_count, vertex_of, group_of, weight_of, group_bone):
    """:class:`SkinWeights` from the flat list of a mesh's vertex-group memberships.

    ``vertex_of, group_of, weight_of (N,)``: vertex, vertex-group index and weight of each membership;
    ``group_bone (G,) int``: the deforming bone of each vertex group (-1: no bone of that name, or a bone
    that does not deform: Blender ignores such groups, their weights are not in the sum). Memberships of
    weight 0 are skipped as Blender does. Vertices with more than ``MAX_INFLUENCES`` keep their first four
    (``fits()`` is then False)."""
    v = np.asarray(vertex_of, np.int64).reshape(-1)
    g = np.asarray(group_of, np.int64).reshape(-1)
    w = np.asarray(weight_of, np.float64).reshape(-1)
    gb = np.asarray(group_bone, np.int64).reshape(-1)
    bone = np.where((g >= 0) & (g < gb.size), gb[np.clip(g, 0, max(gb.size - 1, 0))] if gb.size else -1, -1)
    keep = (bone >= 0) & (w != 0.0)
    v, bone, w = v[keep], bone[keep], w[keep]
    order = np.argsort(v, kind="stable")
    v, bone, w = v[order], bone[order], w[order]
    counts = np.bincount(v, minlength=vertex_count).astype(np.int32)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(v.size) - start[v]
    total = np.bincount(v, weights=w, minlength=vertex_count)
    index = np.zeros((vertex_count, MAX_INFLUENCES), np.int32)
    weight = np.zeros((vertex_count, MAX_INFLUENCES), np.float64)
    first = slot < MAX_INFLUENCES
    index[v[first], slot[first]] = bone[first]
    weight[v[first], slot[first]] = w[first]
    moved = total > MIN_CONTRIBUTION
    weight = np.where(moved[:, None], weight / np.where(moved, total, 1.0)[:, None], 0.0)
    return SkinWeights(index, weight.astype(np.float32), counts)


def skinning_matrices(pose_matrices, rest_inverses, armature_world, object_world):
    """``(B, 4, 4)`` float64 object-space skinning matrix of each deforming bone:
    ``inv(premat) @ P_b @ inv(R_b) @ premat`` with ``premat = inv(armature_world) @ object_world``.

    ``pose_matrices (B, 4, 4)``: ``pose.bones[b].matrix`` (armature space, row-major), ``rest_inverses
    (B, 4, 4)``: the inverses of ``bones[b].matrix_local``."""
    pre = inv4(np.asarray(armature_world, np.float64)) @ np.asarray(object_world, np.float64)
    post = inv4(pre)
    # einsum, not matmul: no BLAS call (its thread pool stalls next to llvmpipe, see small_linalg)
    chan = np.einsum("bij,bjk->bik", np.asarray(pose_matrices, np.float64), np.asarray(rest_inverses, np.float64))
    return np.einsum("ij,bjk,kl->bil", post, chan, pre)


def blended_matrices(weights, matrices):
    """``(V, 4, 4)`` per-vertex ``sum_k w_k S_{i_k} + (1 - sum_k w_k) I`` (what the shader forms)."""
    m = np.asarray(matrices, np.float64)
    w = weights.weight.astype(np.float64)
    out = np.einsum("vk,vkij->vij", w, m[weights.index])
    out += (1.0 - w.sum(axis=1))[:, None, None] * np.eye(4)
    return out


def skin_points(points, weights, matrices):
    """``(V, 3)`` float64 skinned positions of the rest positions ``points (V, 3)`` (the CPU twin of the shader)."""
    s = blended_matrices(weights, matrices)
    p = np.asarray(points, np.float64)
    return np.einsum("vij,vj->vi", s[:, :3, :3], p) + s[:, :3, 3]


def bone_rows(matrices):
    """``(B, 3, 4)`` float32 top three rows of each skinning matrix: the uniform block's layout (``skinning.glsl``
    reads ``mat3x4`` rows, the last row of an affine matrix is ``0 0 0 1``)."""
    m = np.asarray(matrices, np.float64)
    return np.ascontiguousarray(m[:, :3, :4], np.float32)


# ------------------------------------------------------------------------------- the GPU variant's data

#: texels per row of the skinning textures (``SHD_SKIN_WIDTH``)
TEXTURE_WIDTH = 2048
#: bones in the ``ShdBones`` block the shader declares (3 ``vec4`` rows each: 12 KiB)
BLOCK_BONES = 256
#: faces with more corners than this take the read path (the shader's face normal knows triangles and quads)
MAX_FACE_CORNERS = 4


def corner_adjacency(face_start, face_size, corner_vert, vertex_count, group=None, group_count=None):
    """Per face corner grouped by vertex (or by ``group (C,)``, ids below ``group_count``: the corner fans of
    :func:`corner_fans`): ``(entries (C, 4) float32, first (G,) int, count (G,) int)``, each entry the
    corner's next, previous and (quads; -1 for triangles) opposite vertex in its face, then -1.
    Raises ``ValueError`` for faces of more than ``MAX_FACE_CORNERS`` corners."""
    start = np.asarray(face_start, np.int64).reshape(-1)
    size = np.asarray(face_size, np.int64).reshape(-1)
    cv = np.asarray(corner_vert, np.int64).reshape(-1)
    if size.size and (size.max() > MAX_FACE_CORNERS or size.min() < 3):
        raise ValueError("faces of %d corners (the skinning shader takes 3 or 4)" % int(size.max()))
    face = np.repeat(np.arange(size.size), size)
    pos = np.arange(cv.size) - start[face]
    k = size[face]
    nxt = cv[start[face] + (pos + 1) % k]
    prv = cv[start[face] + (pos - 1) % k]
    opp = np.where(k == 4, cv[start[face] + (pos + 2) % k], -1)
    key = cv if group is None else np.asarray(group, np.int64).reshape(-1)
    order = np.argsort(key, kind="stable")
    entries = np.full((cv.size, 4), -1.0, np.float32)
    entries[:, 0], entries[:, 1], entries[:, 2] = nxt[order], prv[order], opp[order]
    entries[:, 3] = cv[order]                  # the corner's own vertex (the shader's is skin_vert)
    count = np.bincount(key, minlength=vertex_count if group is None else group_count)
    first = np.concatenate([[0], np.cumsum(count)[:-1]])
    return entries, first, count


def corner_fans(face_start, face_size, corner_vert, corner_edge, edge_count, sharp_edge=None, sharp_face=None):
    """``(fan (C,) int, fans)``: the smooth fan of every face corner, as Blender groups corners for their
    normals (``mesh::normals_calc_corners`` without custom normals): corners of one vertex are joined across
    an edge used by exactly two faces, wound consistently, neither face flat (``sharp_face``) and the edge not
    marked sharp (``sharp_edge``). A fan's normal is the corner-angle weighted sum of its faces' normals (a
    flat face's corners are fans of one: the face normal)."""
    start = np.asarray(face_start, np.int64).reshape(-1)
    size = np.asarray(face_size, np.int64).reshape(-1)
    cv = np.asarray(corner_vert, np.int64).reshape(-1)
    ce = np.asarray(corner_edge, np.int64).reshape(-1)
    n = cv.size
    face = np.repeat(np.arange(size.size), size)
    nxt = start[face] + (np.arange(n) - start[face] + 1) % size[face]
    uses = np.bincount(ce, minlength=edge_count)
    smooth = uses == 2
    if sharp_edge is not None:
        smooth &= ~np.asarray(sharp_edge, bool).reshape(-1)
    flat = np.zeros(size.size, bool) if sharp_face is None else np.asarray(sharp_face, bool).reshape(-1)
    order = np.argsort(ce, kind="stable")
    # the two corners of each two-face edge: consecutive after sorting by edge
    e_sorted = ce[order]
    first = np.flatnonzero(np.r_[True, e_sorted[1:] != e_sorted[:-1]])
    two = first[uses[e_sorted[first]] == 2]
    a, b = order[two], order[two + 1]
    e = ce[a]
    ok = smooth[e] & (cv[a] != cv[b]) & ~flat[face[a]] & ~flat[face[b]]
    a, b = a[ok], b[ok]
    # a -> b along the edge in a's face; b's face runs it the other way: a's corner meets next(b), b's next(a)
    left = np.concatenate([a, b])
    right = np.concatenate([nxt[b], nxt[a]])
    label = np.arange(n)
    while True:
        m = np.minimum(label[left], label[right])
        new = label.copy()
        np.minimum.at(new, left, m)
        np.minimum.at(new, right, m)
        new = new[new]
        if np.array_equal(new, label):
            break
        label = new
    _, fan = np.unique(label, return_inverse=True)
    return fan.reshape(-1), int(fan.max()) + 1 if n else 0


def vertex_normals(points, entries, first, count):
    """``(G, 3)`` float64 unit normals of the groups (vertices, or fans) of :func:`corner_adjacency` for the
    vertex positions ``points``, the way Blender makes them (``mesh::normals_calc_verts`` / the fans of
    ``normals_calc_corners``): face normals (triangle: cross of two edges, quad: cross of the diagonals;
    (0, 0, 1) when degenerate) weighted by the face's corner angle; the CPU twin of ``shd_skin``."""
    p = np.asarray(points, np.float64)
    grp = np.repeat(np.arange(len(count)), count)
    e = np.asarray(entries, np.float64).astype(np.int64)
    pv, pn, pp = p[e[:, 3]], p[e[:, 0]], p[e[:, 1]]
    quad = e[:, 2] >= 0
    fn = np.cross(pn - pv, pp - pv)
    fn[quad] = np.cross(pv[quad] - p[e[quad, 2]], pn[quad] - pp[quad])
    fn = _unit(fn, fallback=(0.0, 0.0, 1.0))
    c = np.einsum("ij,ij->i", _unit(pp - pv), _unit(pn - pv))
    acc = np.zeros((len(count), 3))
    np.add.at(acc, grp, fn * np.arccos(np.clip(c, -1.0, 1.0))[:, None])
    return _unit(acc, fallback=(0.0, 0.0, 1.0))


def _unit(v, fallback=(0.0, 0.0, 0.0)):
    length = np.linalg.norm(v, axis=1, keepdims=True)
    out = np.divide(v, length, out=np.zeros_like(v), where=length > 0)
    out[length[:, 0] == 0] = fallback
    return out


def texture_rows(texels, width=TEXTURE_WIDTH):
    """``(H, width, 4)`` float32 image of ``texels (N, 4)`` row by row (texel i at ``(i % width, i // width)``),
    zero padded; at least one row."""
    t = np.asarray(texels, np.float32).reshape(-1, 4)
    h = max(1, -(-len(t) // width))
    out = np.zeros((h * width, 4), np.float32)
    out[:len(t)] = t
    return out.reshape(h, width, 4)


def skin_data_texels(points, weights):
    """``(3V, 4)`` texels of ``shd_skin_data``: per vertex its rest position, bone indices, weights."""
    p = np.asarray(points, np.float32).reshape(-1, 3)
    out = np.zeros((len(p), 3, 4), np.float32)
    out[:, 0, :3] = p
    out[:, 1] = weights.index
    out[:, 2] = weights.weight
    return out.reshape(-1, 4)


#: the ``ShdBones`` block (slot ``gpu_skinning.BONES_UBO_SLOT``): ``rows[3 b + r]`` = row r of bone b's
#: object-space skinning matrix (:func:`bone_rows`), ``BLOCK_BONES`` bones
BONES = Block("ShdBones", [Field("rows", "vec4", 3 * BLOCK_BONES)])


def bones_block(matrices):
    """``bytes`` of the ``ShdBones`` block: ``BLOCK_BONES`` x 3 rows (:func:`bone_rows`), zero padded."""
    rows = bone_rows(matrices)
    if len(rows) > BLOCK_BONES:
        raise ValueError("%d bones (the skinning block holds %d)" % (len(rows), BLOCK_BONES))
    buf = BONES.zeros()
    BONES.field(buf, "rows")[:3 * len(rows)] = rows.reshape(-1, 4)
    return buf.tobytes()


def bones_typedef():
    """GLSL struct of the ``ShdBones`` block (the layout :func:`bones_block` packs)."""
    return BONES.glsl()


def frame_bones_blocks(pose_matrices, rest_inverses, counts, armature_worlds, object_worlds):
    """``(R, BONES.size / 4) float32``: the ``ShdBones`` blocks of ``R`` skinned receivers at once.

    ``pose_matrices (sum B, 4, 4)`` and ``rest_inverses (sum B, 4, 4)``: the receivers' bones one receiver after
    another (``counts (R,)`` bones each, at most ``BLOCK_BONES``); ``armature_worlds``, ``object_worlds (R, 4, 4)``.
    Row for row what :func:`bones_block` of :func:`skinning_matrices` gives each receiver."""
    counts = np.asarray(counts, np.int64)
    if counts.size and counts.max() > BLOCK_BONES:
        raise ValueError("%d bones (the skinning block holds %d)" % (counts.max(), BLOCK_BONES))
    pre = np.einsum("nij,njk->nik", affine_inverses(armature_worlds), np.asarray(object_worlds, np.float64))
    post = affine_inverses(pre)
    owner = np.repeat(np.arange(counts.size), counts)
    chan = np.einsum("bij,bjk->bik", np.asarray(pose_matrices, np.float64), np.asarray(rest_inverses, np.float64))
    skin = np.einsum("bij,bjk,bkl->bil", post[owner], chan, pre[owner])
    out = np.zeros((counts.size, BLOCK_BONES * 3, 4), np.float32)
    slot = np.arange(owner.size) - np.repeat(np.cumsum(counts) - counts, counts)
    out.reshape(counts.size, BLOCK_BONES, 3, 4)[owner, slot] = skin[:, :3, :4]
    return out.reshape(counts.size, -1)


def glsl_source():
    """The skinning functions (``shd_skin``) of ``glsl/skinning.glsl``."""
    from pathlib import Path
    return (Path(__file__).with_name("glsl") / "skinning.glsl").read_text()


# ------------------------------------------------------------------------------- custom normals

#: ``LNOR_SPACE_TRIGO_THRESHOLD`` of Blender's corner normal spaces
TRIGO_THRESHOLD = 1.0 - 1e-6


def fan_edges(fan, corner_vert, nxt, prv, vertex_count):
    """Per fan its edges (the other vertices of the edges its corners touch) as ``(edge_fan, edge_vert)``, and per
    corner whether its next / previous vertex is an edge of another corner of its fan too."""
    kn = fan.astype(np.int64) * vertex_count + nxt
    kp = fan.astype(np.int64) * vertex_count + prv
    keys = np.unique(np.concatenate([kn, kp]))
    return keys // vertex_count, keys % vertex_count, np.isin(kn, kp), np.isin(kp, kn)


def fan_normals(p, fan, fans, corner_vert, nxt, prv, opp):
    """``(F, 3)`` unit fan normals: corner-angle weighted face normals (a quad's, ``opp >= 0``, from its
    diagonals), as :func:`vertex_normals`."""
    pv, pn, pp = p[corner_vert], p[nxt], p[prv]
    fn = np.cross(pn - pv, pp - pv)
    quad = opp >= 0
    fn[quad] = np.cross(pv[quad] - p[opp[quad]], pn[quad] - pp[quad])
    fn = _unit(fn, fallback=(0.0, 0.0, 1.0))
    c = np.einsum("ij,ij->i", _unit(pp - pv), _unit(pn - pv))
    acc = np.zeros((fans, 3))
    np.add.at(acc, fan, fn * np.arccos(np.clip(c, -1.0, 1.0))[:, None])
    return _unit(acc, fallback=(0.0, 0.0, 1.0))


def decode_custom_normals(p, centre, lnor, ref, other, edge_fan, edge_vert, clnor):
    """``(F, 3)`` Blender's custom normals (``lnor_space_define`` + ``lnor_space_custom_data_to_normal``) of fans
    with centre vertices ``centre (F,)``, auto normals ``lnor (F, 3)``, reference / other edge vertices
    ``ref, other (F,)``, edges ``(edge_fan, edge_vert)`` and custom data ``clnor (F, 2)`` (short units)."""
    p = np.asarray(p, np.float64)
    pi2 = 2.0 * np.pi
    vr = _unit(p[ref] - p[centre])
    vo = _unit(p[other] - p[centre])
    d_ref, d_other = np.einsum("ij,ij->i", vr, lnor), np.einsum("ij,ij->i", vo, lnor)
    valid = (np.abs(d_ref) < TRIGO_THRESHOLD) & (np.abs(d_other) < TRIGO_THRESHOLD)
    ev = _unit(p[edge_vert] - p[centre[edge_fan]])
    ang = np.arccos(np.clip(np.einsum("ij,ij->i", ev, lnor[edge_fan]), -1.0, 1.0))
    ref_alpha = np.bincount(edge_fan, weights=ang, minlength=len(centre)) / np.maximum(
        np.bincount(edge_fan, minlength=len(centre)), 1)
    vr = _unit(vr - lnor * d_ref[:, None])
    vortho = _unit(np.cross(lnor, vr))
    vo = _unit(vo - lnor * d_other[:, None])
    d = np.einsum("ij,ij->i", vr, vo)
    beta = np.arccos(np.clip(d, -1.0, 1.0))
    ref_beta = np.where(d < TRIGO_THRESHOLD,
                        np.where(np.einsum("ij,ij->i", vortho, vo) < 0.0, pi2 - beta, beta), pi2)
    af = np.asarray(clnor, np.float64)[:, 0] / 32767.0
    bf = np.asarray(clnor, np.float64)[:, 1] / 32767.0
    alpha = np.where(af > 0.0, ref_alpha, pi2 - ref_alpha) * af
    b = np.where(bf > 0.0, ref_beta, pi2 - ref_beta) * bf
    side = np.where((bf == 0.0)[:, None], vr, vr * np.cos(b)[:, None] + vortho * np.sin(b)[:, None])
    n = lnor * np.cos(alpha)[:, None] + side * np.sin(alpha)[:, None]
    keep = ~valid | (af == 0.0) | (ref_alpha == 0.0) | (ref_beta == 0.0)
    return np.where(keep[:, None], lnor, n)


def custom_normal_frames(points, face_start, face_size, corner_vert, fan, fans, clnor, normals):
    """Blender's reference edges of each fan's custom-normal frame, found from the rest pose.

    Blender builds the frame from the fan's first and last edges in its own traversal order, which it does not
    expose. Every candidate (each edge of a closed fan; either boundary edge of an open one) is decoded at
    the rest positions ``points`` with the corner's custom data ``clnor (L, 2)`` (a fan's mean when its corners
    differ, truncated, as Blender evens them), and the one closest to Blender's rest corner normal
    ``normals (L, 3)`` is kept. Returns ``(centre, ref, other, extra, clnor_fan, error)`` per fan: ``extra`` the
    open fan's edge that is no corner's next edge (-1 when closed: the shader sums the angle of every corner's
    next edge, and of ``extra``), ``error`` the chosen candidate's distance to Blender's normal."""
    start = np.asarray(face_start, np.int64).reshape(-1)
    size = np.asarray(face_size, np.int64).reshape(-1)
    cv = np.asarray(corner_vert, np.int64).reshape(-1)
    fan = np.asarray(fan, np.int64).reshape(-1)
    p = np.asarray(points, np.float64)
    face = np.repeat(np.arange(size.size), size)
    pos = np.arange(cv.size) - start[face]
    nxt = cv[start[face] + (pos + 1) % size[face]]
    prv = cv[start[face] + (pos - 1) % size[face]]
    opp = np.where(size[face] == 4, cv[start[face] + (pos + 2) % size[face]], -1)
    nv = len(p)
    edge_fan, edge_vert, next_shared, prev_shared = fan_edges(fan, cv, nxt, prv, nv)
    centre = np.zeros(fans, np.int64)
    centre[fan] = cv
    lnor = fan_normals(p, fan, fans, cv, nxt, prv, opp)
    cl = np.asarray(clnor, np.float64).reshape(-1, 2)
    count = np.bincount(fan, minlength=fans)
    clnor_fan = np.trunc(np.stack([np.bincount(fan, weights=cl[:, k], minlength=fans) for k in (0, 1)], axis=1)
                         / np.maximum(count, 1)[:, None])
    closed = np.bincount(fan, weights=~next_shared, minlength=fans) == 0
    # the open fans' boundaries: the corner whose previous edge no other corner has as next (b1), and whose
    # next edge no other corner has as previous (b2)
    b1 = np.full(fans, -1, np.int64)
    b2 = np.full(fans, -1, np.int64)
    b1[fan[~prev_shared]] = prv[~prev_shared]
    b2[fan[~next_shared]] = nxt[~next_shared]
    # candidates: closed fans every corner's next edge (ref = other), open ones (b1, b2) and (b2, b1)
    c_fan = np.concatenate([fan[closed[fan]], np.flatnonzero(~closed), np.flatnonzero(~closed)])
    c_ref = np.concatenate([nxt[closed[fan]], b1[~closed], b2[~closed]])
    c_other = np.concatenate([nxt[closed[fan]], b2[~closed], b1[~closed]])
    ok = (c_ref >= 0) & (c_other >= 0)
    c_fan, c_ref, c_other = c_fan[ok], c_ref[ok], c_other[ok]
    # decode each candidate as a fan of its own (its fan's edges re-indexed to the candidate)
    order = np.argsort(c_fan, kind="stable")
    c_fan, c_ref, c_other = c_fan[order], c_ref[order], c_other[order]
    per = np.bincount(c_fan, minlength=fans)
    # every candidate repeats its fan's edges
    e_count = np.bincount(edge_fan, minlength=fans)
    e_start = np.concatenate([[0], np.cumsum(e_count)[:-1]])
    reps = e_count[c_fan]
    cand_index = np.repeat(np.arange(c_fan.size), reps)
    within = np.arange(reps.sum()) - np.repeat(np.cumsum(reps) - reps, reps)
    cand_edge_vert = edge_vert[e_start[c_fan][cand_index] + within]
    n = decode_custom_normals(p, centre[c_fan], lnor[c_fan], c_ref, c_other, cand_index, cand_edge_vert,
                              clnor_fan[c_fan])
    first_corner = np.full(fans, -1, np.int64)
    first_corner[fan[::-1]] = np.arange(cv.size)[::-1]
    target = np.asarray(normals, np.float64)[first_corner[c_fan]]
    err = np.linalg.norm(_unit(n) - _unit(target), axis=1)
    # the best candidate of each fan
    best_order = np.lexsort((err, c_fan))
    first_of = np.concatenate([[0], np.cumsum(per)[:-1]])
    best = best_order[first_of[per > 0]]
    ref = np.full(fans, -1, np.int64)
    other = np.full(fans, -1, np.int64)
    error = np.full(fans, np.inf)
    ref[c_fan[best]], other[c_fan[best]], error[c_fan[best]] = c_ref[best], c_other[best], err[best]
    extra = np.where(closed, -1, b1)
    return centre, ref, other, extra, clnor_fan, error


def face_neighbours(face_start, face_size, corner_vert):
    """``(next, previous, opposite)`` vertex of every face corner (opposite -1 outside quads)."""
    start = np.asarray(face_start, np.int64).reshape(-1)
    size = np.asarray(face_size, np.int64).reshape(-1)
    cv = np.asarray(corner_vert, np.int64).reshape(-1)
    face = np.repeat(np.arange(size.size), size)
    pos = np.arange(cv.size) - start[face]
    return (cv[start[face] + (pos + 1) % size[face]], cv[start[face] + (pos - 1) % size[face]],
            np.where(size[face] == 4, cv[start[face] + (pos + 2) % size[face]], -1))
