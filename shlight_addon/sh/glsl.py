"""GLSL code generation for one SH order, from the same Python definitions as the numpy code.

:func:`glsl_library` returns GLSL (no ``#version``, no resources: paste into a create-info source) with
arrays of ``SHL_K = order*order`` floats (index l*l + l + m, :mod:`basis` conventions):

* ``void shl_basis(vec3 d, out float y[SHL_K])``: basis at a unit direction (the recurrence of
  :func:`basis.eval_basis`, unrolled, constants from ``basis._k_lm``).
* ``void shl_add_rotated_zonal(float z[SHL_N], vec3 d, inout float f[SHL_K])``:
  ``f += sqrt(4 pi/(2l+1)) z_l y_lm(d)`` (``SHL_N = order`` zonal coefficients).
* ``void shl_triple(float a[SHL_K], float b[SHL_K], out float c[SHL_K])``: sparse unrolled triple
  product over the unordered Gaunt entries; ``void shl_square(float a[SHL_K], out float c[SHL_K])``:
  the symmetric fold. Arguments are copied in, so ``shl_square(g, g)`` is fine.
* ``void shl_ol_ab(float norm, out float a, out float b)``: the OL table of :func:`tables.ol_table`
  baked as constants (uniform in |f^| on [0, SHL_OL_NORM_MAX], linear interpolation, clamped).
* ``void shl_exp_ol(float f[SHL_K], out float g[SHL_K])``, ``void shl_exp_hde(float f[SHL_K], out float
  g[SHL_K])`` (at most ``SHL_HDE_MAX`` squarings, threshold ``SHL_HDE_TAU``), as :mod:`logexp`.
* ``float shl_dot(float a[SHL_K], float b[SHL_K])``: the integral of a product (lighting integral
  ``dot(L H, V)``).
* ``void shl_blocker_zonal_row(sampler2D rows, float alpha, float row, out float z[SHL_N])``: the blocker
  log table at angular radius alpha for the opacity of row set ``row``: a texture of
  :meth:`tables.BlockerLogTable.texture_data` with ``opacities`` (the table already interpolated in
  opacity on the CPU, one row set per distinct opacity of the frame; width n_alpha, height
  R * ceil(order/4), RGBA32F), linear in alpha with two texelFetch per four coefficients (no sampler
  state needed; the full bilinear lookup took four, the largest part of a sphere's cost on llvmpipe).
One order per shader: the names carry no order suffix.
"""
from math import ceil, pi, sqrt

import numpy as np

from .basis import _k_lm, check_order, sh_index
from .logexp import HDE_MAX_SQUARINGS, HDE_TAU, SQRT_4PI
from .products import gaunt_tensor
from .tables import ALPHA_MAX, blocker_log_table, ol_table


def _lit(x):
    """A GLSL float literal (round-trip repr, always with a decimal point or exponent)."""
    s = repr(float(x))
    if "e" not in s and "." not in s and "inf" not in s and "nan" not in s:
        s += ".0"
    return s if float(x) >= 0.0 else "(" + s + ")"


def _basis_source(order):
    lines = ["void shl_basis(vec3 d, out float y[SHL_K]) {",
             "  float x = d.x; float yv = d.y; float z = d.z;",
             "  float c0 = 1.0; float s0 = 0.0;"]
    for m in range(1, order):  # (x + i y)^m
        lines.append("  float c%d = c%d * x - s%d * yv; float s%d = c%d * yv + s%d * x;" % (m, m - 1, m - 1, m, m - 1, m - 1))
    q_mm = 1.0
    for m in range(order):
        if m > 0:
            q_mm = -q_mm * (2 * m - 1)
        for l in range(m, order):
            name = "q%d_%d" % (l, m)
            if l == m:
                lines.append("  float %s = %s;" % (name, _lit(q_mm)))
            elif l == m + 1:
                lines.append("  float %s = %s * z;" % (name, _lit((2 * m + 1) * q_mm)))
            else:
                a = (2 * l - 1) / (l - m)
                b = (l + m - 1) / (l - m)
                lines.append("  float %s = %s * z * q%d_%d - %s * q%d_%d;" % (name, _lit(a), l - 1, m, _lit(b), l - 2, m))
            k = _k_lm(l, m)
            if m == 0:
                lines.append("  y[%d] = %s * %s;" % (sh_index(l, 0), _lit(k), name))
            else:
                k2 = sqrt(2.0) * k
                lines.append("  y[%d] = %s * %s * c%d;" % (sh_index(l, m), _lit(k2), name, m))
                lines.append("  y[%d] = %s * %s * s%d;" % (sh_index(l, -m), _lit(k2), name, m))
    lines.append("}")
    return "\n".join(lines)


def _zonal_source(order):
    lines = ["void shl_add_rotated_zonal(float z[SHL_N], vec3 d, inout float f[SHL_K]) {",
             "  float y[SHL_K];", "  shl_basis(d, y);"]
    for l in range(order):
        lines.append("  float zl%d = %s * z[%d];" % (l, _lit(sqrt(4.0 * pi / (2 * l + 1))), l))
        for m in range(-l, l + 1):
            i = sh_index(l, m)
            lines.append("  f[%d] += zl%d * y[%d];" % (i, l, i))
    lines.append("}")
    return "\n".join(lines)


def _triple_source(order):
    t = gaunt_tensor(order)
    keep = t.j <= t.k
    terms = {}
    for i, j, k, v in zip(t.i[keep], t.j[keep], t.k[keep], t.value[keep]):
        if j == k:
            terms.setdefault(int(i), []).append("%s * a[%d] * b[%d]" % (_lit(v), j, k))
        else:
            terms.setdefault(int(i), []).append("%s * (a[%d] * b[%d] + a[%d] * b[%d])" % (_lit(v), j, k, k, j))
    lines = ["void shl_triple(float a[SHL_K], float b[SHL_K], out float c[SHL_K]) {"]
    for i in range(t.K):
        lines.append("  c[%d] = %s;" % (i, " + ".join(terms.get(i, ["0.0"]))))
    lines.append("}")
    sq = {}
    for i, j, k, w in zip(t.sq_i, t.sq_j, t.sq_k, t.sq_value):
        sq.setdefault(int(i), []).append("%s * a[%d] * a[%d]" % (_lit(w), j, k))
    lines.append("void shl_square(float a[SHL_K], out float c[SHL_K]) {")
    for i in range(t.K):
        lines.append("  c[%d] = %s;" % (i, " + ".join(sq.get(i, ["0.0"]))))
    lines.append("}")
    return "\n".join(lines)


def _ol_source(order):
    tab = ol_table(order)
    n = tab.norms.size
    a = ", ".join(_lit(v) for v in np.float32(tab.a))
    b = ", ".join(_lit(v) for v in np.float32(tab.b))
    return "\n".join([
        "#define SHL_OL_N %d" % n,
        "#define SHL_OL_NORM_MAX %s" % _lit(tab.norm_max),
        "const float SHL_OL_A[SHL_OL_N] = float[SHL_OL_N](%s);" % a,
        "const float SHL_OL_B[SHL_OL_N] = float[SHL_OL_N](%s);" % b,
        "void shl_ol_ab(float norm, out float a, out float b) {",
        "  float fx = clamp(norm / SHL_OL_NORM_MAX, 0.0, 1.0) * float(SHL_OL_N - 1);",
        "  int i0 = min(int(floor(fx)), SHL_OL_N - 2);",
        "  float t = fx - float(i0);",
        "  a = mix(SHL_OL_A[i0], SHL_OL_A[i0 + 1], t);",
        "  b = mix(SHL_OL_B[i0], SHL_OL_B[i0 + 1], t);",
        "}",
        "void shl_exp_ol(float f[SHL_K], out float g[SHL_K]) {",
        "  float n2 = 0.0;",
        "  for (int i = 1; i < SHL_K; i++) { n2 += f[i] * f[i]; }",
        "  float a; float b;",
        "  shl_ol_ab(sqrt(n2), a, b);",
        "  float dc = exp(f[0] * SHL_INV_SQRT_4PI);",
        "  g[0] = dc * a * SHL_SQRT_4PI;",
        "  for (int i = 1; i < SHL_K; i++) { g[i] = dc * b * f[i]; }",
        "}",
        "void shl_exp_hde(float f[SHL_K], out float g[SHL_K]) {",
        "  float n2 = 0.0;",
        "  for (int i = 1; i < SHL_K; i++) { n2 += f[i] * f[i]; }",
        "  float norm = sqrt(n2);",
        "  int k = 0;",
        "  if (norm > SHL_HDE_TAU) { k = min(int(ceil(log2(norm / SHL_HDE_TAU))), SHL_HDE_MAX); }",
        "  float s = exp2(-float(k));",
        "  float a; float b;",
        "  shl_ol_ab(norm * s, a, b);",
        "  g[0] = a * SHL_SQRT_4PI;",
        "  for (int i = 1; i < SHL_K; i++) { g[i] = b * s * f[i]; }",
        "  for (int it = 0; it < SHL_HDE_MAX; it++) {",
        "    if (it >= k) { break; }",
        "    shl_square(g, g);",
        "  }",
        "  float dc = exp(f[0] * SHL_INV_SQRT_4PI);",
        "  for (int i = 0; i < SHL_K; i++) { g[i] *= dc; }",
        "}",
    ])


def _blocker_source(order):
    tab = blocker_log_table(order)
    rows = tab.rows_per_opacity
    lines = [
        "#define SHL_TABLE_N_ALPHA %d" % tab.alpha.size,
        "#define SHL_TABLE_ROWS %d" % rows,
        "void shl_blocker_zonal_row(sampler2D rows, float alpha, float row, out float z[SHL_N]) {",
        "  float fx = clamp(alpha / %s, 0.0, 1.0) * float(SHL_TABLE_N_ALPHA - 1);" % _lit(ALPHA_MAX),
        "  int ia = min(int(floor(fx)), SHL_TABLE_N_ALPHA - 2);",
        "  float ta = fx - float(ia);",
        "  int y = int(row + 0.5) * SHL_TABLE_ROWS;",
    ]
    for q in range(rows):
        lines += [
            "  {",
            "    vec4 v = mix(texelFetch(rows, ivec2(ia, y + %d), 0), texelFetch(rows, ivec2(ia + 1, y + %d), 0), ta);"
            % (q, q),
        ]
        for c in range(4):
            if 4 * q + c < order:
                lines.append("    z[%d] = v[%d];" % (4 * q + c, c))
        lines.append("  }")
    lines.append("}")
    return "\n".join(lines)


def glsl_library(order, tau=HDE_TAU):
    """GLSL source of the SH library for ``order`` (2..6); see the module docstring for the functions."""
    order = check_order(order, lo=2)
    head = "\n".join([
        "#define SHL_ORDER %d" % order,
        "#define SHL_K %d" % (order * order),
        "#define SHL_N %d" % order,
        "#define SHL_SQRT_4PI %s" % _lit(SQRT_4PI),
        "#define SHL_INV_SQRT_4PI %s" % _lit(1.0 / SQRT_4PI),
        "#define SHL_HDE_TAU %s" % _lit(tau),
        "#define SHL_HDE_MAX %d" % HDE_MAX_SQUARINGS,
        "float shl_dot(float a[SHL_K], float b[SHL_K]) {",
        "  float s = 0.0;",
        "  for (int i = 0; i < SHL_K; i++) { s += a[i] * b[i]; }",
        "  return s;",
        "}",
    ])
    return "\n".join([head, _basis_source(order), _zonal_source(order), _triple_source(order),
                      _ol_source(order), _blocker_source(order)]) + "\n"


def blocker_table_texture(order, opacities):
    """``(height, width, 4) float32`` texture data read by ``shl_blocker_zonal_row``: one row set per
    opacity of ``opacities (R,)`` (row index r = the position in ``opacities``)."""
    return blocker_log_table(order).texture_data(opacities)


def table_rows(order):
    """Texture rows per opacity sample of the blocker table (``ceil(order/4)``)."""
    return int(ceil(order / 4.0))
