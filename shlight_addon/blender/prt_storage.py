"""PRT visibility storage on meshes (docs/architecture.md, "Storage / PRT").

* Coefficients ``(V, K) float32`` (``K = order**2``, SH index order of ``sh/basis.py``) live in FLOAT_COLOR
  POINT attributes ``shl_vis_0 .. shl_vis_{ceil(K/4)-1}``: coefficient ``4a + c`` in attribute ``a``,
  channel ``c`` (RGBA); unused channels are 0.
* The mesh ID property ``shl_vis_meta`` is a dict: ``order``, ``rays``, ``mode`` (SCENE|SELF),
  ``seconds``, ``vertices``, ``baked_at`` (ISO time), ``geometry_hash`` (see :func:`geometry_hash`),
  plus informative keys (``seed``, ``rays_traced``, ``placement``).
* Two-sided bakes (``sides`` = 2 in the metadata, :mod:`..bake.two_sided`): the attributes above hold the
  FRONT hemisphere (around the bake axis), ``shl_vis_back_0 ..`` the BACK one in the same layout, and the
  FLOAT_VECTOR POINT attribute ``shl_vis_axis`` the axis. A bake without ``sides`` = 2 is one-sided (older
  versions) and reads as stale (:func:`bake_status`).
* Attributes belong to the *original* mesh's POINT domain (one value per ``mesh.vertices``).
"""
import hashlib
import math

import numpy as np

from ..errors import BakeDataError

PREFIX = "shl_vis_"
BACK_PREFIX = "shl_vis_back_"
AXIS_NAME = "shl_vis_axis"
#: ``shl_vis_meta["sides"]`` of the current bake layout (front + back hemispheres)
SIDES = 2
META_KEY = "shl_vis_meta"
META_KEYS = ("order", "rays", "mode", "seconds", "vertices", "baked_at", "geometry_hash")


def attribute_names(order, side="FRONT"):
    """Attribute names for an SH order: ``["shl_vis_0", ...]`` (``ceil(order**2 / 4)`` names); ``side``
    "BACK": ``["shl_vis_back_0", ...]``."""
    k = int(order) * int(order)
    prefix = PREFIX if side == "FRONT" else BACK_PREFIX
    return ["%s%d" % (prefix, a) for a in range(int(math.ceil(k / 4.0)))]


def _own_attribute_names(mesh, prefix=PREFIX):
    return [a.name for a in mesh.attributes
            if a.name.startswith(prefix) and a.name[len(prefix):].isdigit()]


def _check_coeffs(mesh, coeffs):
    c = np.asarray(coeffs, dtype=np.float32)
    nv = len(mesh.vertices)
    if c.ndim != 2 or c.shape[0] != nv:
        raise BakeDataError("%s: visibility has shape %s but the mesh has %d vertices"
                            % (mesh.name, c.shape, nv))
    order = int(round(math.sqrt(c.shape[1])))
    if order < 1 or order * order != c.shape[1]:
        raise BakeDataError("%s: %d coefficients is not a square SH count" % (mesh.name, c.shape[1]))
    if not np.all(np.isfinite(c)):
        raise BakeDataError("%s: visibility contains NaN or infinite values" % mesh.name)
    return c, order


def _write_set(mesh, c, order, side):
    nv = len(mesh.vertices)
    colors = mesh.color_attributes
    names = attribute_names(order, side)
    packed = np.zeros((nv, len(names) * 4), dtype=np.float32)
    packed[:, :c.shape[1]] = c
    packed = packed.reshape(nv, len(names), 4)
    for name in _own_attribute_names(mesh, PREFIX if side == "FRONT" else BACK_PREFIX):
        if name not in names:
            mesh.attributes.remove(mesh.attributes[name])
    for a, name in enumerate(names):
        attr = mesh.attributes.get(name)
        if attr is not None and (attr.data_type != "FLOAT_COLOR" or attr.domain != "POINT"):
            mesh.attributes.remove(attr)
            attr = None
        if attr is None:
            attr = colors.new(name, "FLOAT_COLOR", "POINT")
            if attr is None:
                raise BakeDataError("%s: could not create attribute %s" % (mesh.name, name))
        attr.data.foreach_set("color", np.ascontiguousarray(packed[:, a]).ravel())


def write_two_sided(mesh, front, back, axes, meta):
    """Store a two-sided bake: ``front``/``back (V, K)``, ``axes (V, 3)`` and ``meta`` (``sides`` set to 2).

    Everything is checked before anything is written (:class:`BakeDataError`); the active / render colour
    attributes are kept as they were.
    """
    f, order = _check_coeffs(mesh, front)
    b, order_b = _check_coeffs(mesh, back)
    a = np.asarray(axes, dtype=np.float32)
    if order_b != order:
        raise BakeDataError("%s: front and back visibility differ in order" % mesh.name)
    if a.shape != (len(mesh.vertices), 3) or not np.all(np.isfinite(a)):
        raise BakeDataError("%s: bake axes have shape %s (or are not finite)" % (mesh.name, a.shape))
    meta = dict(meta)
    meta["sides"] = SIDES
    write_visibility(mesh, f, meta, _back=(b, a))


def meta_property(meta):
    """``meta`` as an ID-property dict: ints, floats and strings as they are, except ints outside 32 bits
    (ID properties hold C ints; a large bake's ``rays_traced`` passes 2^31), which become floats; anything
    else becomes its string."""
    def value(v):
        if isinstance(v, bool) or not isinstance(v, (int, float, str)):
            return str(v) if not isinstance(v, bool) else int(v)
        if isinstance(v, int) and not -2 ** 31 <= v < 2 ** 31:
            return float(v)
        return v
    return {str(k): value(v) for k, v in dict(meta).items()}


def write_visibility(mesh, coeffs, meta, _back=None):
    """Store ``coeffs (V, K)`` and ``meta`` on ``mesh`` (replacing any previous bake; nothing else touched).

    A one-sided bake (``meta`` without ``sides`` = 2 reads as stale); :func:`write_two_sided` stores both
    sides. Raises :class:`BakeDataError` before writing anything if the shape does not match the mesh, ``K``
    is not a square, or the data is not finite. Leftover ``shl_vis_*`` attributes of an earlier bake of
    higher order (or of the other layout) are removed. The active / render colour attributes are kept.
    """
    c, order = _check_coeffs(mesh, coeffs)
    stored = meta_property(meta)          # converted before anything is written
    colors = mesh.color_attributes
    active_name = colors.active_color_name
    render_name = colors[colors.render_color_index].name if 0 <= colors.render_color_index < len(colors) else None
    _write_set(mesh, c, order, "FRONT")
    if _back is None:
        for name in _own_attribute_names(mesh, BACK_PREFIX) + ([AXIS_NAME] if mesh.attributes.get(AXIS_NAME) else []):
            mesh.attributes.remove(mesh.attributes[name])
    else:
        _write_set(mesh, _back[0], order, "BACK")
        attr = mesh.attributes.get(AXIS_NAME)
        if attr is not None and (attr.data_type != "FLOAT_VECTOR" or attr.domain != "POINT"):
            mesh.attributes.remove(attr)
            attr = None
        if attr is None:
            attr = mesh.attributes.new(AXIS_NAME, "FLOAT_VECTOR", "POINT")
        attr.data.foreach_set("vector", np.ascontiguousarray(_back[1], np.float32).ravel())
    # creating colour attributes may change which one is active or rendered: restore the user's choice
    if active_name and active_name in colors:
        colors.active_color_name = active_name
    if render_name and render_name in colors:
        colors.render_color_index = list(colors).index(colors[render_name])
    mesh[META_KEY] = stored
    mesh.update_tag()


def read_meta(mesh):
    """The bake metadata dict of ``mesh``, or None if it was never baked."""
    prop = mesh.get(META_KEY)
    if prop is None:
        return None
    return prop.to_dict() if hasattr(prop, "to_dict") else dict(prop)


def read_visibility(mesh, order=None, side="FRONT"):
    """``(V, K) float32`` visibility of ``mesh`` (``K`` from the stored order), or None if absent or incomplete.

    ``side``: "FRONT" (``shl_vis_*``: the hemisphere around the bake axis; a one-sided bake's only set) or
    "BACK" (``shl_vis_back_*``, two-sided bakes). ``order`` given: read that many bands without looking at
    the metadata, e.g. from an *evaluated* mesh (``obj.evaluated_get(depsgraph).to_mesh()``), onto which
    modifiers such as Subdivision Surface interpolate the POINT attributes of the original mesh.
    """
    if order is None:
        meta = read_meta(mesh)
        if meta is None or "order" not in meta:
            return None
        order = meta["order"]
    order = int(order)
    k = order * order
    nv = len(mesh.vertices)
    names = attribute_names(order, side)
    out = np.empty((nv, len(names) * 4), dtype=np.float32)
    buf = np.empty(nv * 4, dtype=np.float32)
    for a, name in enumerate(names):
        attr = mesh.attributes.get(name)
        if attr is None or attr.data_type != "FLOAT_COLOR" or attr.domain != "POINT" or len(attr.data) != nv:
            return None
        attr.data.foreach_get("color", buf)
        out[:, 4 * a:4 * a + 4] = buf.reshape(nv, 4)
    return out[:, :k].copy()


def read_axes(mesh):
    """``(V, 3) float32`` bake axes of a two-sided bake (``shl_vis_axis``), or None."""
    attr = mesh.attributes.get(AXIS_NAME)
    nv = len(mesh.vertices)
    if attr is None or attr.data_type != "FLOAT_VECTOR" or attr.domain != "POINT" or len(attr.data) != nv:
        return None
    out = np.empty(nv * 3, dtype=np.float32)
    attr.data.foreach_get("vector", out)
    return out.reshape(nv, 3)


def read_two_sided(mesh, order=None):
    """``(front (V, K), back (V, K), axes (V, 3))`` of a two-sided bake, or None (absent, one-sided or
    incomplete). ``order`` as in :func:`read_visibility` (then the metadata is not consulted)."""
    if order is None:
        meta = read_meta(mesh)
        if meta is None or int(meta.get("sides", 1)) != SIDES:
            return None
    front = read_visibility(mesh, order)
    back = read_visibility(mesh, order, "BACK")
    axes = read_axes(mesh)
    if front is None or back is None or axes is None:
        return None
    return front, back, axes


def _read_attribute(mesh, name, prop, size, dtype, fallback, fallback_prop):
    """Bulk read of a built-in attribute (fast generic path; the RNA collection if it is not exposed)."""
    out = np.empty(size, dtype=dtype)
    attr = mesh.attributes.get(name)
    if attr is not None:
        attr.data.foreach_get(prop, out)
    else:
        fallback.foreach_get(fallback_prop, out)
    return out


def geometry_hash(obj, mode):
    """Hex digest of what a bake of ``obj`` depends on that can be checked cheaply.

    Covers the original mesh's vertex coordinates and face topology, and in SCENE mode (world-space
    bake) the object's world matrix too. Not covered: other casters and modifier settings (re-bake after
    changing those).
    """
    mesh = obj.data
    h = hashlib.blake2b(digest_size=16)
    nv, nl = len(mesh.vertices), len(mesh.loops)
    h.update(np.array([nv, nl, len(mesh.polygons)], dtype=np.int64).tobytes())
    h.update(_read_attribute(mesh, "position", "vector", nv * 3, np.float32, mesh.vertices, "co").tobytes())
    h.update(_read_attribute(mesh, ".corner_vert", "value", nl, np.int32, mesh.loops, "vertex_index").tobytes())
    if mode == "SCENE":
        m = np.array([list(row) for row in obj.matrix_world], dtype=np.float32)
        h.update(m.tobytes())
    return h.hexdigest()


def bake_status(obj, scene_order=None, hash_fn=None):
    """``(ok, message)`` for the PRT bake of ``obj``: missing, stale, order mismatch, or usable.

    Stale: a one-sided bake (older versions), or the vertex count or :func:`geometry_hash` changed since the bake. Order mismatch: the bake's
    order is below ``scene_order`` (a higher bake order is fine: the shader uses its lower bands).
    ``hash_fn(obj, mode)`` replaces :func:`geometry_hash` (``bake_cache`` passes its cached one).
    """
    if obj is None or getattr(obj, "type", None) != "MESH":
        return False, "not a mesh"
    mesh = obj.data
    refined = mesh.shl_refined     # a refined copy holds the bake (blender/prt_refined.py)
    if refined is not None:
        return _refined_status(obj, refined, scene_order, hash_fn or geometry_hash)
    meta = read_meta(mesh)
    if meta is None or not all(k in meta for k in ("order", "vertices", "mode")):
        return False, "no visibility bake"
    order = int(meta["order"])
    two_sided = int(meta.get("sides", 1)) == SIDES
    names = attribute_names(order) + (attribute_names(order, "BACK") + [AXIS_NAME] if two_sided else [])
    if any(mesh.attributes.get(n) is None for n in names):
        return False, "visibility bake incomplete: attributes %s missing" % ", ".join(
            n for n in names if mesh.attributes.get(n) is None)
    if not two_sided:
        return False, "stale visibility bake: one-sided (made by an older version, wrong where seen from behind): re-bake"
    if int(meta["vertices"]) != len(mesh.vertices):
        return False, "stale visibility bake: %d vertices baked, mesh has %d" % (int(meta["vertices"]),
                                                                                  len(mesh.vertices))
    if meta.get("geometry_hash") and meta["geometry_hash"] != (hash_fn or geometry_hash)(obj, meta["mode"]):
        what = "geometry or placement" if meta["mode"] == "SCENE" else "geometry"
        return False, "stale visibility bake: the %s changed since the bake" % what
    if scene_order is not None and order < int(scene_order):
        return False, "visibility baked at SH order %d, shading needs order %d: re-bake" % (order, int(scene_order))
    return True, "Visibility bake (%s), SH order %d, %d rays" % (meta["mode"].lower(), order, int(meta.get("rays", 0)))


def _refined_status(obj, refined, scene_order, hash_fn):
    """:func:`bake_status` of a bake held by the refined copy ``refined`` of ``obj``'s mesh: stale when the
    source's object-space geometry (``source_hash``) or, in SCENE mode, its placement changed."""
    meta = read_meta(refined)
    if meta is None or not all(k in meta for k in ("order", "vertices", "mode", "source_hash")):
        return False, "refined visibility bake incomplete: re-bake"
    order = int(meta["order"])
    names = attribute_names(order) + attribute_names(order, "BACK") + [AXIS_NAME]
    nv = len(refined.vertices)
    if int(meta.get("sides", 1)) != SIDES or int(meta["vertices"]) != nv or any(
            refined.attributes.get(n) is None or len(refined.attributes[n].data) != nv for n in names):
        return False, "refined visibility bake incomplete: attributes missing: re-bake"
    if meta["source_hash"] != hash_fn(obj, "SELF"):
        return False, "stale refined visibility bake: the mesh changed since the bake (its copy is not drawn)"
    if meta["mode"] == "SCENE" and meta.get("geometry_hash") and meta["geometry_hash"] != hash_fn(obj, "SCENE"):
        return False, "stale refined visibility bake: the placement changed since the bake"
    if scene_order is not None and order < int(scene_order):
        return False, "visibility baked at SH order %d, shading needs order %d: re-bake" % (order, int(scene_order))
    return True, "Refined visibility bake (%s), SH order %d, %d rays, %d vertices" % (
        meta["mode"].lower(), order, int(meta.get("rays", 0)), len(refined.vertices))
