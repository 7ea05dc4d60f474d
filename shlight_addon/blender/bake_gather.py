"""Receivers of the visibility bake, gathered before the job runs (``ops_bake``): the arrays of one object
(evaluated or snapped placement, generative modifiers applied with consent) or of one Static mesh instance, and
what the job fills in. No Blender references are kept (names only)."""
import numpy as np

from ..errors import InvalidGeometryError
from .scene_arrays import evaluated_mesh_arrays, mesh_arrays_from_mesh
from ..bake.ray_engine import validate_mesh


#: modifier types that can put copies of base vertices at other places (their visibility differs)
GENERATIVE_MODIFIERS = frozenset(("ARRAY", "MIRROR", "NODES", "SCREW", "SOLIDIFY", "WELD", "BOOLEAN",
                                  "BUILD", "DECIMATE", "EDGE_SPLIT", "MASK", "MULTIRES", "REMESH", "SKIN",
                                  "TRIANGULATE", "WIREFRAME", "OCEAN", "PARTICLE_INSTANCE", "EXPLODE"))
#: of those, the ones that copy geometry to other places (a snapped base bake is wrong there)
COPYING_MODIFIERS = frozenset(("ARRAY", "MIRROR", "NODES", "SCREW", "SOLIDIFY", "PARTICLE_INSTANCE",
                               "WIREFRAME", "SKIN"))


def generative_modifiers(obj, depsgraph=None):
    """Names of the enabled (viewport) modifiers of ``obj`` that can copy its geometry to other places; with
    ``depsgraph`` only when they do (the evaluated mesh has another vertex count than the base mesh)."""
    names = [m.name for m in obj.modifiers if m.type in COPYING_MODIFIERS and m.show_viewport]
    if names and depsgraph is not None:
        evaluated = obj.evaluated_get(depsgraph).data
        if evaluated is not None and len(evaluated.vertices) == len(obj.data.vertices):
            return []
    return names


class Receiver:
    """Arrays of one receiver, gathered before the job runs (names, not Blender references, are kept)."""

    def __init__(self, obj, evaluated, points, normals, placement, max_snap=None, triangles=None):
        self.object_name = obj.name
        self.mesh_name = obj.data.name
        self.n_vertices = len(obj.data.vertices)
        self.single_user = False        # commit gives the object its own copy of the mesh (shared mesh)
        self.apply_modifiers = False    # commit makes the evaluated mesh the object's mesh
        self.evaluated = evaluated      # MeshArrays of the evaluated mesh (bake space)
        self.points = points            # (V, 3) original-vertex positions in bake space
        self.normals = normals          # (V, 3)
        self.placement = placement      # "EVALUATED" | "SNAPPED"
        self.max_snap = max_snap        # (V,) snap reach, SNAPPED only
        #: (T, 3) triangles over ``points`` (the bake axes and the buried-side fill's neighbours)
        self.triangles = evaluated.triangles if triangles is None else triangles
        self.coeffs = None              # front hemisphere (V, K)
        self.back = None                # back hemisphere (V, K)
        self.axes = None                # (V, 3) bake axes
        self.buried = (0, 0)            # (sides found buried, of which filled from neighbours)
        self.orientation = None         # (flip, closed) of ``triangles`` when the scene bake oriented them
        self.seconds = 0.0
        self.rays_traced = 0
        self.fit_points = 0             # buried / contact sides' edge samples (two_sided FIT), in rays_traced
        self.invalid_normals = 0
        self.snapped = 0
        self.hash = None                # prt_storage.geometry_hash when gathered (edits during the bake
                                        # then show as stale, not as fresh)
        self.instance = None            # (instancer name, instance key, source name) of an instance's bake
        self.refine = None              # prt_refined.RefineSource: baked on a refined copy (issue 19)
        self.refined = None             # its finished RefinedTwoSidedBake
        self.contact_source = None      # RefineSource refined from its contacts after the per-vertex bake
        self.source_hash = None         # prt_storage.geometry_hash(obj, "SELF") when gathered

    @classmethod
    def for_instance(cls, part, instancer, key):
        """The receiver of one Static mesh instance (``scene_arrays.instance_parts``: world arrays)."""
        rec = cls.__new__(cls)
        rec.object_name, rec.mesh_name, rec.n_vertices = part.name, "", len(part.vertices)
        rec.evaluated, rec.points, rec.normals = part, part.vertices, part.normals
        rec.placement, rec.max_snap, rec.triangles = "EVALUATED", None, part.triangles
        rec.single_user = rec.apply_modifiers = False
        rec.coeffs, rec.seconds, rec.rays_traced, rec.invalid_normals, rec.snapped = None, 0.0, 0, 0, 0
        rec.back, rec.axes, rec.buried, rec.orientation = None, None, (0, 0), None
        rec.hash = None
        rec.fit_points = 0
        rec.refine = rec.refined = rec.source_hash = rec.contact_source = None
        rec.instance = (instancer, key, key.split("|")[0])
        return rec


def _longest_incident_edge(mesh, points):
    """``(V,)`` length of the longest edge at each vertex (0 for loose vertices), in the units of ``points``."""
    ne = len(mesh.edges)
    ev = np.empty(ne * 2, dtype=np.int32)
    mesh.edges.foreach_get("vertices", ev)
    ev = ev.reshape(ne, 2)
    length = np.linalg.norm(points[ev[:, 0]] - points[ev[:, 1]], axis=1)
    out = np.zeros(len(points))
    np.maximum.at(out, ev[:, 0], length)
    np.maximum.at(out, ev[:, 1], length)
    return out


def gather_receiver(obj, depsgraph, mode, notes, apply_modifiers=False):
    """Receiver arrays of one object; raises :class:`InvalidGeometryError` (the object is then skipped).
    ``apply_modifiers``: an object with generative modifiers is baked at its evaluated vertices (the commit
    makes the evaluated mesh its own)."""
    space = "WORLD" if mode == "SCENE" else "OBJECT"
    mesh = obj.data
    if len(mesh.polygons) == 0:
        raise InvalidGeometryError("%s has no faces" % obj.name)
    evaluated = evaluated_mesh_arrays(obj, depsgraph, space)
    validate_mesh(evaluated.vertices, evaluated.triangles, obj.name)  # no faces, NaN/inf, all zero-area
    nv = len(mesh.vertices)
    if space == "WORLD" and np.linalg.det(evaluated.matrix[:3, :3]) < 0.0:
        notes.append(("WARNING", "%s has a negative scale (mirrored): its normals and face winding were "
                                 "corrected for the bake" % obj.name))
    copying = generative_modifiers(obj) if len(evaluated.vertices) != nv else []
    if copying and apply_modifiers:
        rec = Receiver(obj, evaluated, evaluated.vertices, evaluated.normals, "EVALUATED")
        rec.n_vertices = len(evaluated.vertices)
        rec.apply_modifiers = True
        notes.append(("INFO", "%s: modifiers %s applied; the evaluated mesh (%d vertices) was baked"
                      % (obj.name, ", ".join(copying), rec.n_vertices)))
        return rec
    if copying:
        notes.append(("WARNING", "%s: modifier%s %s cop%s the mesh to other places, where the base mesh's bake "
                                 "cannot hold the right visibility (the copies are drawn without it): apply the "
                                 "modifier%s, or bake with Apply Modifiers"
                      % (obj.name, "s" if len(copying) > 1 else "", ", ".join(copying),
                         "y" if len(copying) > 1 else "ies", "s" if len(copying) > 1 else "")))
    if len(evaluated.vertices) == nv:
        return Receiver(obj, evaluated, evaluated.vertices, evaluated.normals, "EVALUATED")
    original = mesh_arrays_from_mesh(mesh, evaluated.matrix if space == "WORLD" else None, obj.name)
    if not np.all(np.isfinite(original.vertices)):
        raise InvalidGeometryError("%s has NaN or infinite vertex coordinates" % obj.name)
    notes.append(("INFO", "%s: modifiers change the vertex count (%d -> %d); its %d original vertices were "
                          "moved onto the evaluated surface and baked there"
                  % (obj.name, nv, len(evaluated.vertices), nv)))
    reach = _longest_incident_edge(mesh, original.vertices)
    return Receiver(obj, evaluated, original.vertices, original.normals, "SNAPPED", reach, original.triangles)
