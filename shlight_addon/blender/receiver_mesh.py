"""The receiver mesh as the draw reads it: ``DrawMesh`` (object-space positions, corner layout, split normals)
and ``read_draw_mesh`` (one pass over an evaluated mesh's attribute arrays)."""
import numpy as np

from .scene_arrays import read_corner_vertices, read_positions


class DrawMesh:
    """What draw.py needs of one evaluated mesh, read in the same pass as the plan's world arrays
    (object space, float32, the draw module's corner layout: corner ``3 t + k`` of loop triangle t):
    ``co (V, 3)``, ``corner_vert (3T,) int32`` vertex of each corner, ``corner_normals (3T, 3)`` split
    (custom) normals, ``loops (3T,) int32`` loop of each corner, ``loop_count``; ``uv (3T, 2)`` or None
    when not read (draw.py reads it itself when its topology cache misses); ``normal_matrix (3, 3)`` (set by
    ``read_receiver``, None otherwise: world rows are ``n @ normal_matrix``, the inverse transpose) and
    ``world_corner_normals (3T, 3)`` float64 the corner normals in world space (not normalised; made on first
    use by ``world_normals``): the normals the shader interpolates, for the culling cones."""

    __slots__ = ("co", "corner_vert", "corner_normals", "loops", "loop_count", "uv", "world_corner_normals",
                 "normal_matrix")

    def world_normals(self):
        """``world_corner_normals``, made on first use from ``normal_matrix`` (None without either)."""
        if self.world_corner_normals is None and self.normal_matrix is not None:
            self.world_corner_normals = times(self.corner_normals, self.normal_matrix)
        return self.world_corner_normals


def read_draw_mesh(mesh):
    """``DrawMesh`` of a (temporary, evaluated) ``bpy.types.Mesh``, ``uv`` None. Positions and corner
    vertices come from the attribute arrays (``position``, ``.corner_vert``: one copy each, much faster
    than the per-item RNA paths); the triangles' corners from ``loop_triangles`` unless every face is a
    triangle, where Blender's corner triangles are the faces' own corners in order."""
    nv, nl = len(mesh.vertices), len(mesh.loops)
    co = read_positions(mesh).reshape(-1)
    corner_vert = read_corner_vertices(mesh)
    mesh.calc_loop_triangles()
    nt = len(mesh.loop_triangles)
    if nt and nl == 3 * nt and len(mesh.polygons) == nt:
        loops = np.arange(3 * nt, dtype=np.int32)      # all triangles: corner triangles = faces
    else:
        loops = np.empty(nt * 3, np.int32)
        if nt:
            mesh.loop_triangles.foreach_get("loops", loops)
    cn = np.empty(nl * 3, np.float32)
    if nt:
        mesh.corner_normals.foreach_get("vector", cn)
    dm = DrawMesh()
    dm.co = co.reshape(nv, 3)
    identity = nl == 3 * nt and len(mesh.polygons) == nt       # loops == arange: no gather
    dm.corner_vert = corner_vert if identity else corner_vert[loops]
    dm.corner_normals = cn.reshape(nl, 3) if identity else cn.reshape(nl, 3)[loops]
    dm.loops = loops
    dm.loop_count = nl
    dm.uv = None
    dm.world_corner_normals = None
    dm.normal_matrix = None
    return dm


def times(a, m):
    """``a @ m`` (float64 ``(N, 3)``) for ``a (N, 3)``, ``m (3, 3)`` without BLAS (whose thread pool stalls
    next to llvmpipe): on the transposed, contiguous ``(3, N)`` copy (strided column products of the
    ``(N, 3)`` layout cost ~6x more)."""
    t = np.asarray(a, np.float64).T.copy()
    m = np.asarray(m, np.float64)
    out = np.empty((3, t.shape[1]))
    for j in range(3):
        np.multiply(t[0], m[0, j], out=out[j])
        out[j] += t[1] * m[1, j]
        out[j] += t[2] * m[2, j]
    return out.T.copy()
