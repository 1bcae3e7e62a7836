"""bpy.ops.tetraquad.render_screenshot: PNG output, transparency, camera and framing,
object transforms, compositing over the scene, failures.

The oracle is analytic: the TetraQuad holds one sphere quadric on a tet grid, so its
zero set is exactly that sphere and the expected coverage of each pixel is a ray/sphere
intersection test with the same camera matrices.
"""

from __future__ import annotations

import bpy
import numpy as np
import pytest
from mathutils import Matrix

from tetraquads import storage
from tetraquads.core import quadric
from tetraquads.core.camera import frame_bounds, look_at, pixel_rays, window_depth
from tetraquads.core.tetraquad import constant_tetraquad
from tetraquads.operators.screenshot import camera_matrices
from tetraquads.shaders.offscreen import read_png, scene_depth

pytestmark = pytest.mark.gpu

W, H = 96, 72
CENTER = np.array([0.1, -0.2, 0.05])
RADIUS = 0.7


def sphere_object(name: str = "Sphere_TetraQuad", location=(0.0, 0.0, 0.0)) -> bpy.types.Object:
    tq = constant_tetraquad(quadric.sphere(CENTER, RADIUS), CENTER - 1.0, CENTER + 1.0, 4, 0.0)
    obj = storage.create_tetraquad_object(bpy.context.scene.collection, tq, name)
    obj.location = location
    bpy.context.view_layer.update()
    return obj


def sphere_hits(view, projection, width, height, center, radius=RADIUS):
    """(covered mask, window depth of the first hit or 1.0) of the analytic sphere."""
    p_near, _p_far, d = pixel_rays(view, projection, width, height)
    oc = p_near - np.asarray(center)
    b = np.einsum("hwk,hwk->hw", oc, d)
    c = np.einsum("hwk,hwk->hw", oc, oc) - radius**2
    disc = b * b - c
    hit = disc > 0
    s = -b - np.sqrt(np.where(hit, disc, 0.0))
    hit &= s > 0
    depth = np.ones((height, width))
    pts = p_near + s[..., None] * d
    depth[hit] = window_depth(pts[hit], view, projection)
    return hit, depth


def add_camera(eye, target, lens=50.0) -> bpy.types.Object:
    data = bpy.data.cameras.new("Cam")
    data.lens = lens
    cam = bpy.data.objects.new("Cam", data)
    bpy.context.scene.collection.objects.link(cam)
    cam.matrix_world = Matrix(np.linalg.inv(look_at(eye, target)).tolist())
    bpy.context.scene.camera = cam
    bpy.context.view_layer.update()
    return cam


def assert_coverage(alpha, expected, max_disagree=0.01):
    got = alpha > 0.5
    disagree = float((got != expected).mean())
    assert expected.sum() > 50, "test setup: the sphere should cover some pixels"
    assert disagree <= max_disagree, f"{disagree:.2%} of pixels disagree with the analytic sphere"


def test_auto_framing_writes_transparent_rgba_png(gpu_ready, tmp_path):
    sphere_object()
    out = tmp_path / "shot.png"
    result = bpy.ops.tetraquad.render_screenshot(filepath=str(out), width=W, height=H, use_scene_camera=True)
    assert result == {"FINISHED"}
    assert out.is_file() and out.stat().st_size > 100
    with open(out, "rb") as fh:
        header = fh.read(26)
    assert header[:8] == b"\x89PNG\r\n\x1a\n"
    assert header[25] == 6, "PNG colour type must be RGBA"
    px = read_png(out)
    assert px.shape == (H, W, 4)
    # no scene camera: framed automatically like core.camera.frame_bounds of the world bounds
    obj = bpy.context.scene.objects["Sphere_TetraQuad"]
    lo, hi = (np.array([tuple(c) for c in obj.bound_box]).min(0), np.array([tuple(c) for c in obj.bound_box]).max(0))
    view, proj = frame_bounds(lo, hi, aspect=W / H)
    expected, _ = sphere_hits(view, proj, W, H, CENTER)
    assert_coverage(px[..., 3], expected)
    assert px[0, 0, 3] == 0.0 and px[-1, -1, 3] == 0.0, "background must be transparent"
    inside = px[expected & (px[..., 3] > 0.5)]
    assert inside[:, :3].max() > 0.2, "the shaded sphere should not be black"


def test_scene_camera_and_object_transform(gpu_ready, tmp_path):
    offset = np.array([0.5, 0.0, 0.3])
    sphere_object(location=tuple(offset))
    cam = add_camera(eye=(0.5, -6.0, 0.3), target=(-1.0, 0.0, 0.3))  # sphere right of centre
    out = tmp_path / "cam.png"
    assert bpy.ops.tetraquad.render_screenshot(filepath=str(out), width=W, height=H) == {"FINISHED"}
    px = read_png(out)
    # camera matrices straight from Blender, independent of the operator's helper
    depsgraph = bpy.context.evaluated_depsgraph_get()
    view = np.array(cam.matrix_world.inverted())
    proj = np.array(cam.calc_matrix_camera(depsgraph, x=W, y=H))
    expected, _ = sphere_hits(view, proj, W, H, CENTER + offset)
    assert expected[:, W // 2 + 5 :].sum() > expected[:, : W // 2 - 5].sum(), "setup: the sphere is on the right"
    assert_coverage(px[..., 3], expected)

    # use_scene_camera=False: automatic framing instead, sphere centred
    out2 = tmp_path / "framed.png"
    assert bpy.ops.tetraquad.render_screenshot(filepath=str(out2), width=W, height=H, use_scene_camera=False) == {"FINISHED"}
    alpha = read_png(out2)[..., 3] > 0.5
    cols = np.nonzero(alpha.any(axis=0))[0]
    assert abs(0.5 * (cols.min() + cols.max()) - W / 2) < W * 0.1


def test_scene_settings_are_the_defaults(gpu_ready, tmp_path):
    sphere_object()
    settings = bpy.context.scene.tetraquad_screenshot
    settings.filepath = str(tmp_path / "from_settings")  # .png is appended
    settings.width, settings.height = 40, 30
    assert bpy.ops.tetraquad.render_screenshot() == {"FINISHED"}
    px = read_png(tmp_path / "from_settings.png")
    assert px.shape == (30, 40, 4)
    assert (px[..., 3] > 0.5).any()


def test_blend_relative_path_of_an_unsaved_file_goes_to_the_temp_folder(gpu_ready, tmp_path, monkeypatch, capfd):
    import tempfile

    sphere_object()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    assert bpy.data.filepath == ""
    assert bpy.ops.tetraquad.render_screenshot(filepath="//rel.png", width=32, height=24) == {"FINISHED"}
    assert (tmp_path / "rel.png").is_file()
    assert str(tmp_path / "rel.png") in capfd.readouterr().out, "the report says where the file went"


def test_composite_over_workbench_scene(gpu_ready, tmp_path):
    sphere_object()
    # a cube between the camera and the left part of the sphere, and one beside it
    bpy.ops.mesh.primitive_cube_add(size=0.5, location=(-0.4, -2.0, 0.0))
    bpy.ops.mesh.primitive_cube_add(size=0.4, location=(2.2, 0.0, 1.2))
    cam = add_camera(eye=(0.0, -7.0, 0.0), target=(0.0, 0.0, 0.0), lens=35.0)
    engine = bpy.context.scene.render.engine
    out = tmp_path / "composite.png"
    assert bpy.ops.tetraquad.render_screenshot(filepath=str(out), width=W, height=H, composite_scene=True) == {"FINISHED"}
    px = read_png(out)
    plain = tmp_path / "plain.png"
    assert bpy.ops.tetraquad.render_screenshot(filepath=str(plain), width=W, height=H) == {"FINISHED"}
    tq_only = read_png(plain)

    view, proj = camera_matrices(bpy.context, cam, W, H)
    sphere_mask, sphere_depth = sphere_hits(view, proj, W, H, CENTER)
    tq_objects = [o for o in bpy.context.scene.objects if storage.is_tetraquad(o)]
    cubes = scene_depth(bpy.context, tq_objects, view, proj, W, H)
    cube_mask = cubes < 1.0
    cube_in_front = cube_mask & sphere_mask & (cubes < sphere_depth)
    sphere_visible = sphere_mask & ~cube_mask
    cube_alone = cube_mask & ~sphere_mask
    assert cube_in_front.sum() > 20 and sphere_visible.sum() > 100 and cube_alone.sum() > 10

    def interior(mask, pixels=2):  # away from silhouettes, where anti-aliasing blends
        m = mask.copy()
        for _ in range(pixels):
            m = m & np.roll(m, 1, 0) & np.roll(m, -1, 0) & np.roll(m, 1, 1) & np.roll(m, -1, 1)
        return m

    # the cube occludes the TetraQuad: composite shows the Workbench cube, not the sphere
    front = interior(cube_in_front)
    assert np.abs(px[front, :3] - tq_only[front, :3]).max(axis=1).mean() > 0.05
    # where only the sphere is, the composite equals the TetraQuad picture
    vis = interior(sphere_visible)
    assert np.abs(px[vis] - tq_only[vis]).max() < 2.0 / 255
    # the other cube appears opaque, the empty background stays transparent
    assert (px[interior(cube_alone), 3] > 0.99).all()
    empty = ~(cube_mask | sphere_mask)
    assert (px[interior(empty), 3] == 0.0).all()
    # the scene was restored
    assert bpy.context.scene.render.engine == engine
    assert bpy.context.scene.camera == cam
    assert all(o.hide_render for o in tq_objects)


def test_composite_without_camera_uses_a_temporary_one(gpu_ready, tmp_path):
    obj = sphere_object()
    bpy.ops.mesh.primitive_cube_add(size=0.3, location=(0.0, 0.0, 1.3))
    names = sorted(o.name for o in bpy.data.objects)
    cameras = len(bpy.data.cameras)
    out = tmp_path / "comp_auto.png"
    assert bpy.ops.tetraquad.render_screenshot(filepath=str(out), width=W, height=H, composite_scene=True) == {"FINISHED"}
    px = read_png(out)
    # the temporary camera reproduces the automatic framing: sphere and cube where
    # frame_bounds' matrices put them
    box = np.array([tuple(c) for c in obj.bound_box])
    view, proj = frame_bounds(box.min(0), box.max(0), aspect=W / H)
    sphere_mask, _ = sphere_hits(view, proj, W, H, CENTER)
    cube_mask = scene_depth(bpy.context, [obj], view, proj, W, H) < 1.0
    assert cube_mask.sum() > 10
    covered = px[..., 3] > 0.5
    assert float((covered != (sphere_mask | cube_mask)).mean()) < 0.02
    assert sorted(o.name for o in bpy.data.objects) == names and len(bpy.data.cameras) == cameras
    assert bpy.context.scene.camera is None


def test_no_tetraquad_objects_fails_in_poll(gpu_ready, tmp_path):
    bpy.ops.mesh.primitive_cube_add()
    assert not bpy.ops.tetraquad.render_screenshot.poll()
    with pytest.raises(RuntimeError, match="no TetraQuad objects"):
        bpy.ops.tetraquad.render_screenshot(filepath=str(tmp_path / "x.png"))
    assert not (tmp_path / "x.png").exists()


def test_hidden_tetraquads_are_not_rendered(gpu_ready, tmp_path):
    obj = sphere_object()
    obj.hide_set(True)
    with pytest.raises(RuntimeError, match="no visible TetraQuad objects"):
        bpy.ops.tetraquad.render_screenshot(filepath=str(tmp_path / "hidden.png"), width=W, height=H)
    assert not (tmp_path / "hidden.png").exists()


def test_unwritable_path_fails_with_one_line(gpu_ready, tmp_path):
    sphere_object()
    missing = tmp_path / "no_such_folder" / "x.png"
    with pytest.raises(RuntimeError, match="does not exist") as info:
        bpy.ops.tetraquad.render_screenshot(filepath=str(missing), width=W, height=H)
    assert len(str(info.value).strip().splitlines()) <= 2  # "Error: <one line>" (+ location)
    assert not missing.parent.exists()
    # a path below a plain file, and a path that is a folder
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(RuntimeError, match="does not exist"):
        bpy.ops.tetraquad.render_screenshot(filepath=str(blocker / "x.png"), width=W, height=H)
    folder = tmp_path / "folder.png"
    folder.mkdir()
    with pytest.raises(RuntimeError, match="is a folder"):
        bpy.ops.tetraquad.render_screenshot(filepath=str(folder), width=W, height=H)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt", "folder.png"]



def cut_sphere_hits(view, projection, x_lo, x_hi):
    """Pixels whose ray meets the analytic sphere's surface within x_lo <= x <= x_hi
    (the sphere cut by a tet grid squashed in x)."""
    p_near, _p_far, d = pixel_rays(view, projection, W, H)
    oc = p_near - CENTER
    b = np.einsum("hwk,hwk->hw", oc, d)
    disc = b * b - (np.einsum("hwk,hwk->hw", oc, oc) - RADIUS**2)
    root = np.sqrt(np.where(disc > 0, disc, 0.0))
    covered = np.zeros((H, W), dtype=bool)
    for s in (-b - root, -b + root):  # the front and the back surface
        x = p_near[..., 0] + s * d[..., 0]
        covered |= (disc > 0) & (s > 0) & (x >= x_lo) & (x <= x_hi)
    return covered


def test_screenshots_share_the_viewport_upload_and_read_edit_mode(gpu_ready, tmp_path):
    """The upload is made once and kept for the viewport and later screenshots; an
    object in edit mode is drawn from its edit-mode data (uploaded for that image)."""
    from tetraquads.shaders import viewport

    obj = sphere_object()
    cam = add_camera((0.3, -5.0, 0.4), CENTER)
    view, projection = camera_matrices(bpy.context, cam, W, H)
    out = tmp_path / "a.png"

    def shot():
        assert bpy.ops.tetraquad.render_screenshot(filepath=str(out), width=W, height=H) == {"FINISHED"}
        return read_png(out)[..., 3]

    key = int(obj.data.session_uid)
    assert_coverage(shot(), sphere_hits(view, projection, W, H, CENTER)[0])
    first = viewport._cache.get(key)
    assert first is not None and first.nbytes > 0  # the upload is cached, not freed
    shot()
    assert viewport._cache.get(key) is first  # no second upload

    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        import bmesh

        bm = bmesh.from_edit_mesh(obj.data)
        for v in bm.verts:  # the grid (CENTER ± 1) halved in x: the sphere is cut there
            v.co.x *= 0.5
        bmesh.update_edit_mesh(obj.data)
        alpha = shot()
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    lo, hi = 0.5 * (CENTER[0] - 1.0), 0.5 * (CENTER[0] + 1.0)
    assert_coverage(alpha, cut_sphere_hits(view, projection, lo, hi))
    assert viewport._cache.get(key) is first  # the edit-mode image had its own upload
    assert viewport.cached_data(obj) is not first  # leaving edit mode changed the data
