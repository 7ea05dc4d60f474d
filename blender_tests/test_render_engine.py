"""The SH Light render engine through ``bpy.ops.render.render``: stills and animations equal the draw module's
offscreen output, the passes in a multilayer EXR (Depth against the closed-form camera distance) and in the
compositor, Film > Transparent, the world drawn behind (against a Cycles render of the same world), FFmpeg movies read back
frame by frame, cancel and error behaviour, the panels Blender shows for the engine, the Rendered viewport
(``view_draw`` with a stand-in region) and the command line's ``-E`` / ``-f`` / ``-a`` in a fresh process.

The scene: a white 10 m floor at z = 0, a sun, a sphere blocker (an SH Light BLOCKER empty) moving over
the floor between frames 1 and 3 so that its soft shadow moves, a camera 3 m above looking straight down,
a constant grey world.
"""
import os
import struct

import bpy
import numpy as np
import pytest

from helpers import make_mesh_object, require_gpu
from shlight_addon.blender import draw, offscreen, render_engine
from shlight_addon.blender.ops_render import set_file_format
from shlight_addon.shading import shader_source

W, H = 48, 32
CAM_HEIGHT = 3.0


def _scene(scene, world_color=(0.2, 0.25, 0.3), floor_half=5.0):
    f = floor_half
    floor = make_mesh_object("Floor", [(-f, -f, 0), (f, -f, 0), (f, f, 0), (-f, f, 0)], [(0, 1, 2, 3)])
    mat = bpy.data.materials.new("White")
    mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.8, 0.8, 0.8, 1)
    floor.data.materials.append(mat)
    world = bpy.data.worlds.new("W")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = tuple(world_color) + (1,)
    scene.world = world
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (0.3, 0.2, 0.0)
    scene.collection.objects.link(sun)
    ball = bpy.data.objects.new("Ball", None)
    ball.empty_display_type = "SPHERE"
    ball.empty_display_size = 0.5
    ball.shlight.kind = "BLOCKER"
    scene.collection.objects.link(ball)
    for frame, x in ((1, -0.8), (3, 0.8)):
        ball.location = (x, 0.0, 0.7)
        ball.keyframe_insert("location", frame=frame)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (0, 0, CAM_HEIGHT)
    scene.collection.objects.link(cam)
    scene.camera = cam
    r = scene.render
    r.engine = render_engine.ENGINE_ID
    r.resolution_x, r.resolution_y, r.resolution_percentage = 2 * W, 2 * H, 50
    scene.view_settings.view_transform = "Standard"
    scene.frame_start, scene.frame_end = 1, 3
    scene.frame_set(1)
    return floor, ball


def _exr_settings(scene, fmt="OPEN_EXR"):
    s = scene.render.image_settings
    set_file_format(s, fmt)
    s.color_depth = "32"
    s.color_mode = "RGBA"
    s.exr_codec = "NONE"


def _load(path):
    img = bpy.data.images.load(str(path), check_existing=False)
    try:
        w, h = img.size
        px = np.empty(w * h * img.channels, np.float32)
        img.pixels.foreach_get(px)
    finally:
        bpy.data.images.remove(img)
    return px.reshape(h, w, -1)


def _reference(scene, frame, transparent=True):
    """The draw module's own offscreen render of ``frame`` (the viewport's code), bottom-up linear RGBA."""
    scene.frame_set(frame)
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, W, H)
    rgba, _d, _r = offscreen.render_offscreen(dg, view, proj, W, H, draw.DrawSettings.from_scene(scene))
    return rgba


def _exr_header(data, pos):
    attrs = {}
    while data[pos] != 0:
        end = data.index(b"\0", pos)
        name = data[pos:end].decode()
        end2 = data.index(b"\0", end + 1)
        size = struct.unpack_from("<i", data, end2 + 1)[0]
        attrs[name] = data[end2 + 5:end2 + 5 + size]
        pos = end2 + 5 + size
    return attrs, pos + 1


def read_exr_channels(path):
    """Channels of an uncompressed scanline OpenEXR, single or multi-part (FLOAT or HALF):
    ``{name: (H, W) float32}``, rows bottom-up like Blender's pixels. Independent of Blender's loader."""
    data = open(path, "rb").read()
    assert struct.unpack_from("<i", data, 0)[0] == 20000630, "not an OpenEXR file"
    multipart = bool(struct.unpack_from("<i", data, 4)[0] & 0x1000)
    pos, parts = 8, []
    while True:
        attrs, pos = _exr_header(data, pos)
        parts.append(attrs)
        if not multipart or data[pos] == 0:
            break
    pos += 1 if multipart else 0
    layout = []
    for attrs in parts:
        assert attrs["compression"][0] == 0, "the reader handles uncompressed files only"
        chans, cpos, blob = [], 0, attrs["channels"]
        while blob[cpos] != 0:
            end = blob.index(b"\0", cpos)
            chans.append((blob[cpos:end].decode(), struct.unpack_from("<i", blob, end + 1)[0]))
            cpos = end + 1 + 16
        x0, y0, x1, y1 = struct.unpack("<4i", attrs["dataWindow"])
        layout.append((chans, x1 - x0 + 1, y1 - y0 + 1, y0))
    pos += sum(8 * h for _c, _w, h, _y in layout)            # line offset tables
    out = {name: np.empty((h, w), np.float32) for chans, w, h, _y in layout for name, _ in chans}
    for _ in range(sum(h for _c, _w, h, _y in layout)):
        part = 0
        if multipart:
            part = struct.unpack_from("<i", data, pos)[0]
            pos += 4
        chans, w, h, y0 = layout[part]
        y, _size = struct.unpack_from("<ii", data, pos)
        pos += 8
        for name, ptype in chans:
            dt, n = (np.float16, 2) if ptype == 1 else (np.float32, 4)
            out[name][y - y0] = np.frombuffer(data, dt, w, pos).astype(np.float32)
            pos += n * w
    return {k: v[::-1] for k, v in out.items()}


# ------------------------------------------------------------------------------------------------ stills

def test_still_and_animation_equal_the_draw_module(blank, tmp_path):
    require_gpu()
    scene = blank
    _scene(scene)
    scene.render.film_transparent = True     # the draw module's offscreen has no world behind it
    _exr_settings(scene)
    scene.render.filepath = str(tmp_path / "still")
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    still = _load(tmp_path / "still.exr")
    ref = _reference(scene, 1)
    assert still.shape == (H, W, 4)
    assert ref[..., 3].min() > 0.99 and np.ptp(ref[..., :3]) > 0.05      # the floor fills the view, shaded
    np.testing.assert_allclose(still, ref, atol=1e-3)

    scene.render.filepath = str(tmp_path / "anim_##")
    assert bpy.ops.render.render(animation=True) == {"FINISHED"}
    frames = [_load(tmp_path / ("anim_%02d.exr" % f)) for f in (1, 2, 3)]
    for f, img in zip((1, 2, 3), frames):
        np.testing.assert_allclose(img, _reference(scene, f), atol=1e-3)
    assert np.abs(frames[0] - frames[2]).max() > 0.02        # the blocker's shadow moved


def test_multilayer_exr_holds_the_three_passes(blank, tmp_path):
    require_gpu()
    scene = blank
    _scene(scene)
    scene.view_layers[0].use_pass_z = True
    scene.view_layers[0].shlight_use_pass_visibility = True
    _exr_settings(scene, "OPEN_EXR_MULTILAYER")
    scene.render.filepath = str(tmp_path / "layers")
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    ch = read_exr_channels(str(tmp_path / "layers.exr"))
    layer = scene.view_layers[0].name
    for name in ("Combined.R", "Combined.A", "Visibility.R", "Visibility.G", "Visibility.B", "Depth.Z"):
        assert "%s.%s" % (layer, name) in ch, sorted(ch)
    # Depth: a floor perpendicular to the camera axis at 3 m is 3 m along the axis at every pixel
    np.testing.assert_allclose(ch[layer + ".Depth.Z"], CAM_HEIGHT, rtol=1e-4)
    # Visibility: the visibility-only look of the draw module (display mode VISIBILITY)
    scene.shlight.display_mode = "VISIBILITY"
    scene.render.film_transparent = True
    vis_ref = _reference(scene, 1)
    vis = np.stack([ch[layer + ".Visibility." + c] for c in "RGB"], -1)
    np.testing.assert_allclose(vis, vis_ref[..., :3], atol=1e-3)
    assert vis.min() < 0.9 * vis.max()                        # the blocker's shadow is in it


def _compositor_output(scene, pass_name):
    """Route the Render Layers node's ``pass_name`` output to the compositor's result (5.0: a compositor node
    group with a Group Output; 4.2 to 4.5: the scene's node tree with a Composite node). Returns the outputs
    the Render Layers node offers."""
    if hasattr(scene, "compositing_node_group"):
        tree = bpy.data.node_groups.new("Comp", "CompositorNodeTree")
        tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        out = tree.nodes.new("NodeGroupOutput")
        scene.compositing_node_group = tree
    else:
        scene.use_nodes = True
        tree = scene.node_tree
        tree.nodes.clear()
        out = tree.nodes.new("CompositorNodeComposite")
    rl = tree.nodes.new("CompositorNodeRLayers")
    rl.scene = scene
    tree.links.new(rl.outputs[pass_name], out.inputs[0])
    scene.render.use_compositing = True
    return [o.name for o in rl.outputs if o.enabled]


def test_passes_reach_the_compositor(blank, tmp_path):
    """The Visibility pass, routed by the compositor to the output image, is the draw module's visibility look."""
    require_gpu()
    scene = blank
    _scene(scene)
    scene.view_layers[0].use_pass_z = True
    scene.view_layers[0].shlight_use_pass_visibility = True
    offered = _compositor_output(scene, "Visibility")
    assert {"Image", "Alpha", "Visibility", "Depth"} <= set(offered), offered
    _exr_settings(scene)
    scene.render.filepath = str(tmp_path / "comp")
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    img = _load(tmp_path / "comp.exr")
    scene.shlight.display_mode = "VISIBILITY"
    scene.render.film_transparent = True
    np.testing.assert_allclose(img[..., :3], _reference(scene, 1)[..., :3], atol=1e-3)


# ------------------------------------------------------------------------------------- film and world

def test_film_transparent_and_opaque_world(blank, tmp_path):
    require_gpu()
    scene = blank
    world_color = (0.2, 0.25, 0.3)
    _scene(scene, world_color, floor_half=0.5)                # the floor covers the middle of the view only
    _exr_settings(scene)
    ref = _reference(scene, 1)
    covered = ref[..., 3] > 0.5
    assert 0.1 < covered.mean() < 0.6
    scene.render.film_transparent = True
    scene.render.filepath = str(tmp_path / "transparent")
    bpy.ops.render.render(write_still=True)
    img = _load(tmp_path / "transparent.exr")
    assert (img[~covered] == 0.0).all()
    np.testing.assert_allclose(img[covered], ref[covered], atol=1e-3)
    scene.render.film_transparent = False
    scene.render.filepath = str(tmp_path / "opaque")
    bpy.ops.render.render(write_still=True)
    img = _load(tmp_path / "opaque.exr")
    assert (img[..., 3] == 1.0).all()
    np.testing.assert_allclose(img[~covered][:, :3], np.broadcast_to(world_color, (int((~covered).sum()), 3)),
                               atol=1e-4)
    np.testing.assert_allclose(img[covered], ref[covered], atol=1e-3)


def test_world_image_behind_matches_cycles(blank, tmp_path):
    """An equirectangular world image drawn behind, against Cycles' camera rays into the same world."""
    require_gpu()
    scene = blank
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (0, 0, 0)
    cam.rotation_euler = (1.3, 0.0, 0.7)             # looking sideways and a little down: sky and ground
    cam.data.lens = 18
    scene.collection.objects.link(cam)
    scene.camera = cam
    iw, ih = 64, 32
    img = bpy.data.images.new("Sky", iw, ih, float_buffer=True)
    u, v = np.meshgrid((np.arange(iw) + 0.5) / iw, (np.arange(ih) + 0.5) / ih)
    px = np.stack([0.5 + 0.4 * np.sin(2 * np.pi * u), 0.5 + 0.4 * np.cos(2 * np.pi * u), v, np.ones_like(u)], -1)
    img.pixels.foreach_set(px.astype(np.float32).ravel())
    world = bpy.data.worlds.new("W")
    world.use_nodes = True
    nt = world.node_tree
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.image = img
    bg = nt.nodes["Background"]
    bg.inputs["Strength"].default_value = 1.5
    nt.links.new(env.outputs["Color"], bg.inputs["Color"])
    scene.world = world
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 64, 40, 100
    scene.view_settings.view_transform = "Standard"
    _exr_settings(scene)
    r.engine = render_engine.ENGINE_ID
    r.filepath = str(tmp_path / "sh")
    bpy.ops.render.render(write_still=True)
    ours = _load(tmp_path / "sh.exr")
    r.engine = "CYCLES"
    scene.cycles.samples = 16
    scene.cycles.use_denoising = False
    scene.cycles.device = "CPU"
    r.filepath = str(tmp_path / "cycles")
    bpy.ops.render.render(write_still=True)
    ref = _load(tmp_path / "cycles.exr")
    assert np.ptp(ref[..., :3]) > 0.5                                  # the view really shows the image
    err = np.abs(ours[..., :3] - ref[..., :3])
    # Cycles filters each pixel over 1.5 px (Blackman-Harris): a small blur of a smooth image
    assert err.mean() < 0.01 and np.percentile(err, 99) < 0.05, (err.mean(), np.percentile(err, 99))


# ------------------------------------------------------------------------------------------------ movies

def test_ffmpeg_h264_reads_back_as_n_frames(blank, tmp_path):
    require_gpu()
    scene = blank
    _scene(scene)
    scene.frame_end = 5
    set_file_format(scene.render.image_settings, "FFMPEG")
    scene.render.ffmpeg.format = "MPEG4"
    scene.render.ffmpeg.codec = "H264"
    scene.render.filepath = str(tmp_path / "walk")
    assert bpy.ops.render.render(animation=True) == {"FINISHED"}
    movies = [n for n in os.listdir(tmp_path) if n.endswith(".mp4")]
    assert len(movies) == 1, os.listdir(tmp_path)
    clip = bpy.data.movieclips.load(str(tmp_path / movies[0]))
    assert clip.frame_duration == 5
    assert tuple(clip.size) == (W, H)


# ------------------------------------------------------------------------------------- cancel and errors

def test_cancel_keeps_finished_frames_and_writes_nothing_after(blank, tmp_path):
    require_gpu()
    scene = blank
    _scene(scene)
    scene.frame_end = 5
    set_file_format(scene.render.image_settings, "PNG")
    scene.render.filepath = str(tmp_path / "f_###")
    drawn = []

    def cancel_at_3(sc):
        drawn.append(sc.frame_current)
        return sc.frame_current >= 3

    render_engine.cancel_hooks.append(cancel_at_3)
    try:
        with pytest.raises(RuntimeError, match="cancelled before frame 3"):
            bpy.ops.render.render(animation=True)
    finally:
        render_engine.cancel_hooks.remove(cancel_at_3)
    assert sorted(os.listdir(tmp_path)) == ["f_001.png", "f_002.png"]
    assert max(drawn) == 3                                          # frames 4 and 5 were never started
    for name in ("f_001.png", "f_002.png"):                         # complete files
        assert _load(tmp_path / name).shape == (H, W, 4)


def test_shader_build_error_is_reported_and_nothing_written(blank, tmp_path, monkeypatch):
    require_gpu()
    scene = blank
    _scene(scene)
    set_file_format(scene.render.image_settings, "PNG")
    scene.render.filepath = str(tmp_path / "bad_#")
    monkeypatch.setattr(shader_source, "fragment_source", lambda *a, **k: "void main() { frag_color = undefined_thing; }")
    draw.clear_caches()
    try:
        with pytest.raises(RuntimeError, match="shader failed to build"):
            bpy.ops.render.render(animation=True)
        assert os.listdir(tmp_path) == []
    finally:
        monkeypatch.undo()
        draw.clear_caches()


def test_missing_bake_is_a_warning_and_the_frame_renders(blank, tmp_path):
    """A Static receiver without a bake: the render goes on (unit visibility), the frame is written."""
    require_gpu()
    scene = blank
    floor, _ball = _scene(scene)
    floor.shlight.role = "STATIC"
    _exr_settings(scene)
    scene.render.film_transparent = True
    scene.render.filepath = str(tmp_path / "nobake")
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    np.testing.assert_allclose(_load(tmp_path / "nobake.exr"), _reference(scene, 1), atol=1e-3)


# ------------------------------------------------------------------------------------------------ panels

def test_blender_panels_show_for_the_engine(blank):
    for name in ("RENDER_PT_format", "RENDER_PT_output", "RENDER_PT_frame_range", "RENDER_PT_stamp",
                 "RENDER_PT_color_management", "RENDER_PT_opengl_film", "VIEWLAYER_PT_layer_passes",
                 "RENDER_PT_encoding", "EEVEE_WORLD_PT_surface", "EEVEE_MATERIAL_PT_surface"):
        assert render_engine.ENGINE_ID in getattr(bpy.types, name).COMPAT_ENGINES, name
    blank.render.engine = render_engine.ENGINE_ID          # the engine menu offers it
    assert blank.render.engine == "SHLIGHT" and render_engine.SHLIGHT_RE_engine.bl_label == "SH Light"


# -------------------------------------------------------------------------------- Rendered viewport

def test_rendered_viewport_draws_the_sh_shading_and_world(blank):
    """``view_draw`` (the Rendered shading mode) with a stand-in region and engine: what it puts into the
    framebuffer bound before the call (as Blender binds the region's) equals the draw module's render plus the
    world behind, in linear values (Blender's viewport applies the view transform after the engine draws)."""
    require_gpu()
    import gpu
    from types import SimpleNamespace
    from mathutils import Matrix
    scene = blank
    world_color = (0.2, 0.25, 0.3)
    _scene(scene, world_color, floor_half=0.5)
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, W, H)
    ref = _reference(scene, 1)
    covered = ref[..., 3] > 0.5
    stand_in = SimpleNamespace(_view_offscreen=None, bind_display_space_shader=lambda scene: None,
                               unbind_display_space_shader=lambda: None, update_stats=lambda a, b: None)
    ctx = SimpleNamespace(region=SimpleNamespace(width=W, height=H),
                          region_data=SimpleNamespace(view_matrix=Matrix(view.tolist()),
                                                      window_matrix=Matrix(proj.tolist())))
    offscreen.prepare_resources(dg)
    outer = gpu.types.GPUOffScreen(W, H, format="RGBA32F")
    try:
        render_engine.SHLIGHT_RE_engine.view_update(stand_in, ctx, dg)
        with outer.bind():
            fb = gpu.state.active_framebuffer_get()
            fb.clear(color=(0, 0, 0, 0), depth=1.0)
            with gpu.matrix.push_pop(), gpu.matrix.push_pop_projection():   # the viewport's pixel space
                gpu.matrix.load_identity()
                gpu.matrix.load_projection_matrix(Matrix(((2 / W, 0, 0, -1), (0, 2 / H, 0, -1),
                                                          (0, 0, 1, 0), (0, 0, 0, 1))))
                render_engine.SHLIGHT_RE_engine.view_draw(stand_in, ctx, dg)
            px = np.array(fb.read_color(0, 0, W, H, 4, 0, "FLOAT").to_list(), np.float32).reshape(H, W, 4)
    finally:
        outer.free()
        if stand_in._view_offscreen is not None:
            stand_in._view_offscreen.free()
    np.testing.assert_allclose(px[covered], ref[covered], atol=2e-3)          # RGBA16F viewport buffer
    np.testing.assert_allclose(px[~covered][:, :3], np.broadcast_to(world_color, (int((~covered).sum()), 3)),
                               atol=2e-3)


# -------------------------------------------------------------------------------------- command line

RUNNER = r"""
import sys, bpy
sys.path.insert(0, sys.argv[1])
import shlight_addon
shlight_addon.register()                       # the extension, installed and enabled
bpy.ops.wm.open_mainfile(filepath=sys.argv[2])
scene = bpy.context.scene
scene.render.engine = "SHLIGHT"                # -E SHLIGHT
if sys.argv[3] == "-f":
    scene.frame_set(int(sys.argv[4]))           # -f N
    scene.render.filepath = scene.render.frame_path(frame=int(sys.argv[4]))
    bpy.ops.render.render(write_still=True)
else:
    bpy.ops.render.render(animation=True)        # -a
from shlight_addon.blender import compat
compat.end_process(0)                          # bpy 4.2 / 4.5 crash in Python's finalisation
"""


def test_command_line_frame_and_animation(blank, tmp_path):
    """What ``blender -b file.blend -E SHLIGHT -f 1`` and ``-a`` do (there is no ``blender`` binary beside the
    bpy wheel): a fresh process with the add-on enabled opens the file, selects the engine by its id and
    renders through the file's own output settings."""
    require_gpu()
    import subprocess
    import sys
    from helpers import ROOT
    scene = blank
    _scene(scene)
    scene.render.engine = "BLENDER_WORKBENCH"       # the file's own engine: -E overrides it
    scene.render.film_transparent = True
    _exr_settings(scene)
    scene.render.filepath = "//cli_####"
    blend = tmp_path / "cli.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    for args, frames in ((["-f", "2"], [2]), (["-a"], [1, 2, 3])):
        for f in tmp_path.glob("cli_*.exr"):
            f.unlink()
        res = subprocess.run([sys.executable, "-c", RUNNER, ROOT, str(blend)] + args, capture_output=True,
                             text=True, timeout=300)
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
        assert sorted(p.name for p in tmp_path.glob("cli_*.exr")) == ["cli_%04d.exr" % f for f in frames]
    for f in (1, 2, 3):
        np.testing.assert_allclose(_load(tmp_path / ("cli_%04d.exr" % f)), _reference(scene, f), atol=1e-3)
