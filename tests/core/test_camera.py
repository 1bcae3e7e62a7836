"""core.camera: the one camera convention (column vectors, OpenGL clip space, window
depth 0.5·ndc_z + 0.5, image row 0 at the top) and CAMERA.npz files."""

from __future__ import annotations

import re

import numpy as np
import pytest

from tetraquads.core import camera as cam
from tetraquads.core.errors import FormatError


def cameras():
    V = cam.look_at((3.0, -2.0, 1.5), (0.1, 0.2, -0.1))
    return [
        ("perspective", V, cam.perspective(np.radians(50.0), 1.5, 0.5, 20.0), 0.5, 20.0),
        ("orthographic", V, cam.orthographic(1.2, 1.5, 0.5, 20.0), 0.5, 20.0),
    ]


@pytest.mark.parametrize("name, V, P, near, far", cameras(), ids=lambda x: x if isinstance(x, str) else "")
def test_window_depth_convention(name, V, P, near, far):
    eye = -V[:3, :3].T @ V[:3, 3]
    forward = -V[2, :3]
    np.testing.assert_allclose(eye, [3.0, -2.0, 1.5])
    d = np.array([near, 0.5 * (near + far), far])
    points = eye + d[:, None] * forward
    depth = cam.window_depth(points, V, P)
    np.testing.assert_allclose(depth[[0, 2]], [0.0, 1.0], atol=1e-12)
    assert 0.0 < depth[1] < 1.0
    # independent formula for the eye distance → depth
    if name == "perspective":
        ndc_z = (far + near) / (far - near) - 2 * far * near / ((far - near) * d)
    else:
        ndc_z = 2 * (d - near) / (far - near) - 1
    np.testing.assert_allclose(depth, 0.5 * ndc_z + 0.5, atol=1e-12)
    # monotone in distance
    many = eye + np.linspace(near, far, 50)[:, None] * forward
    assert (np.diff(cam.window_depth(many, V, P)) > 0).all()


def test_look_at_maps_eye_and_target():
    eye, target = np.array([1.0, 2.0, 3.0]), np.array([-1.0, 0.5, 0.0])
    V = cam.look_at(eye, target)
    np.testing.assert_allclose(V @ np.append(eye, 1.0), [0, 0, 0, 1], atol=1e-12)
    t_eye = V @ np.append(target, 1.0)
    np.testing.assert_allclose(t_eye[:2], 0.0, atol=1e-12)
    np.testing.assert_allclose(t_eye[2], -np.linalg.norm(target - eye))  # looks down −Z
    np.testing.assert_allclose(V[:3, :3] @ V[:3, :3].T, np.eye(3), atol=1e-12)
    assert V[1, 2] > 0  # world +Z is up on screen
    Vd = cam.look_at((0, 0, 5), (0, 0, 0))  # looking along the up vector
    assert np.isfinite(Vd).all()
    np.testing.assert_allclose(Vd[:3, :3] @ Vd[:3, :3].T, np.eye(3), atol=1e-12)


def test_pixel_ndc_centres():
    x, y = cam.pixel_ndc(4, 2)
    np.testing.assert_allclose(x[0], [-0.75, -0.25, 0.25, 0.75])
    np.testing.assert_allclose(y[:, 0], [0.5, -0.5])  # row 0 is the top


@pytest.mark.parametrize("name, V, P, near, far", cameras(), ids=lambda x: x if isinstance(x, str) else "")
def test_pixel_rays_rows_and_planes(name, V, P, near, far):
    W, H = 6, 4
    p_near, p_far, d = cam.pixel_rays(V, P, W, H)
    assert p_near.shape == p_far.shape == d.shape == (H, W, 3)
    np.testing.assert_allclose(cam.window_depth(p_near, V, P), 0.0, atol=1e-9)
    np.testing.assert_allclose(cam.window_depth(p_far, V, P), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)
    up, right = V[1, :3], V[0, :3]
    # row 0 is the top of the image: its rays point further up than the bottom row's
    assert (p_far[0] @ up > p_far[-1] @ up).all()
    assert (p_far[:, 0] @ right < p_far[:, -1] @ right).all()
    # projecting a pixel's ray point gives back that pixel's centre
    x, y = cam.pixel_ndc(W, H)
    mid = 0.5 * (p_near + p_far)
    h = np.concatenate([mid, np.ones((H, W, 1))], axis=-1) @ (P @ V).T
    np.testing.assert_allclose(h[..., 0] / h[..., 3], x, atol=1e-12)
    np.testing.assert_allclose(h[..., 1] / h[..., 3], y, atol=1e-12)
    if name == "orthographic":
        np.testing.assert_allclose(d, np.broadcast_to(-V[2, :3], d.shape), atol=1e-12)


def test_unproject_inverts_the_projection(rng):
    _, V, P, _, _ = cameras()[0]
    ndc = rng.uniform(-1, 1, (20, 3))
    w = cam.unproject(ndc, V, P)
    h = np.concatenate([w, np.ones((20, 1))], axis=1) @ (P @ V).T
    np.testing.assert_allclose(h[:, :3] / h[:, 3:], ndc, atol=1e-9)


@pytest.mark.parametrize("aspect", [1.0, 16 / 9, 0.5])
def test_frame_bounds_contains_the_box(aspect):
    lo, hi = np.array([-0.3, 2.0, 10.0]), np.array([0.7, 2.5, 13.0])
    V, P = cam.frame_bounds(lo, hi, aspect)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    h = np.concatenate([corners, np.ones((8, 1))], axis=1) @ (P @ V).T
    ndc = h[:, :3] / h[:, 3:]
    assert (h[:, 3] > 0).all()
    assert (np.abs(ndc[:, :2]) < 1.0).all()
    depth = cam.window_depth(corners, V, P)
    assert ((depth > 0) & (depth < 1)).all()
    np.testing.assert_allclose(P[0, 0] / P[1, 1], 1.0 / aspect)
    centre = cam.window_depth(0.5 * (lo + hi), V, P)
    assert 0 < centre < 1


def test_camera_file_round_trip(tmp_path):
    _, V, P, _, _ = cameras()[0]
    path = tmp_path / "CAMERA.npz"
    cam.save_camera(path, V, P)
    V2, P2 = cam.load_camera(path)
    np.testing.assert_array_equal(V2, V)
    np.testing.assert_array_equal(P2, P)


def test_load_camera_errors(tmp_path):
    V, P = np.eye(4), cam.perspective(1.0, 1.0, 0.1, 10.0)

    def fails(path, message):
        with pytest.raises(FormatError, match=re.escape(message)) as e:
            cam.load_camera(path)
        assert "\n" not in str(e.value)

    fails(tmp_path / "none.npz", "none.npz: file not found")
    (tmp_path / "text.npz").write_text("not a camera")
    fails(tmp_path / "text.npz", "text.npz: not a camera .npz")
    np.savez(tmp_path / "half.npz", view_matrix=V)
    fails(tmp_path / "half.npz", "half.npz: missing key(s) projection_matrix (found: view_matrix)")
    np.savez(tmp_path / "shape.npz", view_matrix=V[:3], projection_matrix=P)
    fails(tmp_path / "shape.npz", "shape.npz: view_matrix must be a 4x4 matrix, got shape (3, 4)")
    Pn = P.copy()
    Pn[0, 0] = np.nan
    np.savez(tmp_path / "nan.npz", view_matrix=V, projection_matrix=Pn)
    fails(tmp_path / "nan.npz", "nan.npz: projection_matrix contains NaN or infinite values")
    np.savez(tmp_path / "sing.npz", view_matrix=V, projection_matrix=np.zeros((4, 4)))
    fails(tmp_path / "sing.npz", "sing.npz: camera matrices are singular")
    np.savez(tmp_path / "obj.npz", view_matrix=np.array([None] * 16, dtype=object), projection_matrix=P)
    fails(tmp_path / "obj.npz", "obj.npz: contains object arrays (pickled data), refusing to load")
    (tmp_path / "junk.npz").write_bytes(bytes(range(256)) * 4)
    fails(tmp_path / "junk.npz", "junk.npz: not a camera .npz file (not a zip archive)")
    np.savez(tmp_path / "huge.npz", view_matrix=V * 1e300, projection_matrix=P)
    fails(tmp_path / "huge.npz", "huge.npz: view_matrix has entries up to 1e+300")


@pytest.mark.parametrize("kind", ["perspective", "off_centre", "orthographic"])
def test_ray_direction_matrix_gives_the_pixel_rays(kind):
    V = cam.look_at((0.4, -3.0, 1.1), (0.1, 0.2, 0.0))
    if kind == "orthographic":
        P = cam.orthographic(1.2, 1.5, 0.1, 9.0)
    else:
        P = cam.perspective(np.radians(45), 1.5, 0.01, 1000.0)
        if kind == "off_centre":
            P[0, 2], P[1, 2] = 0.2, -0.1  # a shifted frustum (lens shift)
    M = np.diag([1.5, 0.7, 1.0, 1.0])
    M[:3, 3] = (0.3, -0.2, 0.5)
    mvp = P @ V @ M
    R = cam.ray_direction_matrix(mvp)
    _, _, d_world = cam.pixel_rays(V, P, 7, 5)
    x, y = cam.pixel_ndc(7, 5)
    d = np.einsum("ij,hwj->hwi", R, np.stack([x, y, np.ones_like(x)], axis=-1))  # object space
    d_w = np.einsum("ij,hwj->hwi", M[:3, :3], d)
    d_w /= np.linalg.norm(d_w, axis=-1, keepdims=True)
    np.testing.assert_allclose(d_w, d_world, atol=1e-9)


def test_inverse_matches_lapack(rng):
    for _ in range(200):
        m = rng.normal(size=(4, 4))
        np.testing.assert_allclose(cam.inverse(m) @ m, np.eye(4), atol=1e-9)
    V = cam.look_at((3.0, -2.0, 1.5), (0.1, 0.0, -0.2))
    for P in (cam.perspective(0.7, 1.3, 1e-3, 1e4), cam.orthographic(2.0, 1.5, 0.1, 100.0)):
        expected = np.linalg.inv(P @ V)
        np.testing.assert_allclose(cam.inverse(P @ V), expected, rtol=0, atol=1e-11 * np.abs(expected).max())
    with pytest.raises(np.linalg.LinAlgError):
        cam.inverse(np.diag([1.0, 1.0, 0.0, 1.0]))
