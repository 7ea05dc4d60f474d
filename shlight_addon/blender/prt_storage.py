"""PRT visibility storage on meshes (docs/architecture.md, "Storage / PRT").

* Coefficients ``(V, K) float32`` (``K = order**2``, SH index order of ``sh/basis.py``) live in FLOAT_COLOR
  POINT attributes ``shl_vis_0 .. shl_vis_{ceil(K/4)-1}``: coefficient ``4a + c`` in attribute ``a``,
  channel ``c`` (RGBA); unused channels are 0.
* The mesh ID property ``shl_vis_meta`` is a dict: ``order``, ``rays``, ``mode`` (SCENE|SELF),
  ``seconds``, ``vertices``, ``baked_at`` (ISO time), ``geometry_hash`` (see :func:`geometry_hash`),
  plus informative keys (``seed``, ``rays_traced``, ``placement``).
* Attributes belong to the *original* mesh's POINT domain (one value per ``mesh.vertices``).
"""
import hashlib
import math

import numpy as np

from ..errors import BakeDataError

PREFIX = "shl_vis_"
META_KEY = "shl_vis_meta"
META_KEYS = ("order", "rays", "mode", "seconds", "vertices", "baked_at", "geometry_hash")


def attribute_names(order):
    """Attribute names for an SH order: ``["shl_vis_0", ...]`` (``ceil(order**2 / 4)`` names)."""
    k = int(order) * int(order)
    return ["%s%d" % (PREFIX, a) for a in range(int(math.ceil(k / 4.0)))]


def _own_attribute_names(mesh):
    return [a.name for a in mesh.attributes
            if a.name.startswith(PREFIX) and a.name[len(PREFIX):].isdigit()]


def write_visibility(mesh, coeffs, meta):
    """Store ``coeffs (V, K)`` and ``meta`` on ``mesh`` (replacing any previous bake; nothing else touched).

    Raises :class:`BakeDataError` before writing anything if the shape does not match the mesh, ``K``
    is not a square, or the data is not finite. Leftover ``shl_vis_*`` attributes of an earlier bake of
    higher order are removed. The active / render colour attributes are kept as they were.
    """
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
    names = attribute_names(order)
    packed = np.zeros((nv, len(names) * 4), dtype=np.float32)
    packed[:, :c.shape[1]] = c
    packed = packed.reshape(nv, len(names), 4)

    colors = mesh.color_attributes
    active_name = colors.active_color_name
    render_name = colors[colors.render_color_index].name if 0 <= colors.render_color_index < len(colors) else None
    for name in _own_attribute_names(mesh):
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
    # creating colour attributes may change which one is active or rendered: restore the user's choice
    if active_name and active_name in colors:
        colors.active_color_name = active_name
    if render_name and render_name in colors:
        colors.render_color_index = list(colors).index(colors[render_name])
    mesh[META_KEY] = {k: (v if isinstance(v, (int, float, str)) else str(v)) for k, v in dict(meta).items()}
    mesh.update_tag()


def read_meta(mesh):
    """The bake metadata dict of ``mesh``, or None if it was never baked."""
    prop = mesh.get(META_KEY)
    if prop is None:
        return None
    return prop.to_dict() if hasattr(prop, "to_dict") else dict(prop)


def read_visibility(mesh, order=None):
    """``(V, K) float32`` visibility of ``mesh`` (``K`` from the stored order), or None if absent or incomplete.

    ``order`` given: read that many bands without looking at the metadata, e.g. from an *evaluated* mesh
    (``obj.evaluated_get(depsgraph).to_mesh()``), onto which modifiers such as Subdivision Surface
    interpolate the ``shl_vis_*`` POINT attributes of the original mesh.
    """
    if order is None:
        meta = read_meta(mesh)
        if meta is None or "order" not in meta:
            return None
        order = meta["order"]
    order = int(order)
    k = order * order
    nv = len(mesh.vertices)
    names = attribute_names(order)
    out = np.empty((nv, len(names) * 4), dtype=np.float32)
    buf = np.empty(nv * 4, dtype=np.float32)
    for a, name in enumerate(names):
        attr = mesh.attributes.get(name)
        if attr is None or attr.data_type != "FLOAT_COLOR" or attr.domain != "POINT" or len(attr.data) != nv:
            return None
        attr.data.foreach_get("color", buf)
        out[:, 4 * a:4 * a + 4] = buf.reshape(nv, 4)
    return out[:, :k].copy()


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

    Stale: the vertex count or :func:`geometry_hash` changed since the bake. Order mismatch: the bake's
    order is below ``scene_order`` (a higher bake order is fine: the shader uses its lower bands).
    ``hash_fn(obj, mode)`` replaces :func:`geometry_hash` (``bake_cache`` passes its cached one).
    """
    if obj is None or getattr(obj, "type", None) != "MESH":
        return False, "not a mesh"
    mesh = obj.data
    meta = read_meta(mesh)
    if meta is None or not all(k in meta for k in ("order", "vertices", "mode")):
        return False, "no visibility bake"
    order = int(meta["order"])
    if any(mesh.attributes.get(n) is None for n in attribute_names(order)):
        return False, "visibility bake incomplete: attributes %s missing" % ", ".join(
            n for n in attribute_names(order) if mesh.attributes.get(n) is None)
    if int(meta["vertices"]) != len(mesh.vertices):
        return False, "stale visibility bake: %d vertices baked, mesh has %d" % (int(meta["vertices"]),
                                                                                  len(mesh.vertices))
    if meta.get("geometry_hash") and meta["geometry_hash"] != (hash_fn or geometry_hash)(obj, meta["mode"]):
        what = "geometry or placement" if meta["mode"] == "SCENE" else "geometry"
        return False, "stale visibility bake: the %s changed since the bake" % what
    if scene_order is not None and order < int(scene_order):
        return False, "visibility baked at SH order %d, shading needs order %d: re-bake" % (order, int(scene_order))
    return True, "Visibility bake (%s), SH order %d, %d rays" % (meta["mode"].lower(), order, int(meta.get("rays", 0)))
