"""Face orientation in the draw module: mirrored receivers and the material's Backface Culling.

A mirrored object (negative scale) turns its front faces clockwise on screen; the shader flips the normal
of back-facing fragments (two-sided shading), so the draw must tell the GPU which winding faces front, or a
mirrored receiver is shaded with its normals turned inwards. Reference: the same symmetric mesh unmirrored
(a sphere is its own mirror image), pixel by pixel. Backface Culling (the material's flag, as Material
Preview and EEVEE honour it) must hide exactly the faces that point away from the camera: a plane seen from
below disappears, seen from above it stays; a mirrored one the same."""
import bpy
import numpy as np
import pytest
from mathutils import Matrix, Vector

from helpers import require_gpu
from shlight_addon.blender import draw, offscreen

SIZE = 64


def _camera(eye, target=(0.0, 0.0, 0.0)):
    eye, target = Vector(eye), Vector(target)
    rot = (target - eye).to_track_quat("-Z", "Y").to_matrix().to_4x4()
    view = np.array((Matrix.Translation(eye) @ rot).inverted())
    f, n, fa = 1.0 / np.tan(np.radians(20.0)), 0.1, 50.0
    proj = np.array([[f, 0, 0, 0], [0, f, 0, 0], [0, 0, (fa + n) / (n - fa), 2 * fa * n / (n - fa)], [0, 0, -1, 0]])
    return view, proj


def _scene_with(obj_maker):
    scene = bpy.context.scene
    obj = obj_maker()
    obj.shlight.role = "DYNAMIC"
    sun = bpy.data.lights.new("Sun", "SUN")
    sun.energy = 3.0
    sun_ob = bpy.data.objects.new("Sun", sun)
    sun_ob.rotation_euler = (0.5, 0.3, 0.0)
    scene.collection.objects.link(sun_ob)
    scene.shlight.light_model = "SH"
    return scene, obj


def _render(scene, eye):
    view, proj = _camera(eye)
    draw.clear_caches()
    rgba, _depth, _rep = offscreen.render_offscreen(bpy.context.evaluated_depsgraph_get(), view, proj, SIZE, SIZE)
    return rgba


def _sphere():
    bpy.ops.mesh.primitive_uv_sphere_add(segments=24, ring_count=12, radius=1.0)
    return bpy.context.active_object


def _plane():
    bpy.ops.mesh.primitive_plane_add(size=2.0)
    return bpy.context.active_object


@pytest.mark.parametrize("axis", [0, 2])
def test_mirrored_receiver_is_shaded_like_its_unmirrored_twin(blank, axis):
    require_gpu()
    scene, obj = _scene_with(_sphere)
    eye = (2.5, -3.5, 2.0)
    plain = _render(scene, eye)
    scale = [1.0, 1.0, 1.0]
    scale[axis] = -1.0
    obj.scale = scale
    mirrored = _render(scene, eye)
    covered = (plain[..., 3] > 0.5) & (mirrored[..., 3] > 0.5)
    assert covered.mean() > 0.2
    lit = plain[..., 1][covered]
    diff = np.abs(mirrored[..., 1][covered] - lit)
    # the triangulation is mirrored too, so edge pixels differ slightly; a flipped normal is a gross error
    assert np.quantile(diff / max(lit.max(), 1e-6), 0.95) < 0.02, np.quantile(diff / lit.max(), [0.5, 0.95, 1.0])


@pytest.mark.parametrize("mirror", [False, True])
def test_backface_culling_follows_the_material(blank, mirror):
    require_gpu()
    scene, obj = _scene_with(_plane)
    if mirror:
        obj.scale = (-1.0, 1.0, 1.0)
    mat = bpy.data.materials.new("M")
    obj.data.materials.append(mat)
    above, below = (0.3, -0.4, 4.0), (0.3, -0.4, -4.0)
    for culled in (False, True):
        mat.use_backface_culling = culled
        top = _render(scene, above)[..., 3] > 0.5
        bottom = _render(scene, below)[..., 3] > 0.5
        assert top.mean() > 0.2                         # the front side always draws
        if culled:
            assert bottom.sum() == 0                    # its back side is culled
        else:
            assert bottom.mean() > 0.2                  # two-sided
