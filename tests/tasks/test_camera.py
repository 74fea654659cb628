"""The camera model: turning and cropping a camera agree with turning and cropping its image."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from edgerecon.tasks.capture.camera import Camera


def _camera(dist=(0.0, 0.0, 0.0, 0.0, 0.0)):
    R = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0]
    K = np.array([[400.0, 0.0, 150.3], [0.0, 410.0, 95.7], [0.0, 0.0, 1.0]])
    return Camera("c", K, np.array(dist), R, np.array([0.1, -0.05, 0.3]), 320, 200)


def _points(cam, n=12, seed=0):
    rng = np.random.default_rng(seed)
    uv = rng.uniform([20, 20], [cam.width - 20, cam.height - 20], (n, 2))
    z = rng.uniform(1.0, 3.0, n)
    xc = np.column_stack([(uv - cam.K[:2, 2]) / np.diag(cam.K)[:2] * z[:, None], z])
    return (xc - cam.t) @ cam.R  # world points


@pytest.mark.parametrize(
    ("turns", "code"),
    [(1, cv2.ROTATE_90_CLOCKWISE), (-1, cv2.ROTATE_90_COUNTERCLOCKWISE), (2, cv2.ROTATE_180)],
)
def test_turned_camera_projects_where_the_turned_image_shows_the_point(turns, code):
    cam = _camera()
    X = _points(cam, 1)
    uv, _ = cam.project(X)
    u, v = np.round(uv[0]).astype(int)
    img = np.zeros((cam.height, cam.width), np.uint8)
    img[v, u] = 255  # mark the pixel the point projects to, turn the image, find the mark again
    found = np.argwhere(cv2.rotate(img, code) == 255)[0][::-1]
    turned = cam.rotated(turns)
    assert (turned.width, turned.height) == cv2.rotate(img, code).shape[::-1]
    uv_t, z_t = turned.project(X)
    assert z_t[0] > 0
    assert np.abs(uv_t[0] - found).max() <= 0.5 + 1e-9
    np.testing.assert_array_equal(_turn_pixel(np.array([u, v]), cam, turns), found)  # the helper below


def _turn_pixel(uv, cam, turns):
    u, v = uv
    w, h = cam.width, cam.height
    return {1: np.array([h - 1 - v, u]), 3: np.array([v, w - 1 - u]), 2: np.array([w - 1 - u, h - 1 - v])}[
        turns % 4
    ]


@pytest.mark.parametrize("turns", [1, 2, 3])
def test_turned_camera_keeps_the_distorted_projection(turns):
    cam = _camera((-0.2, 0.05, 0.003, -0.002, 0.01))
    X = _points(cam, 20, seed=1)
    uv, _ = cam.project(X, distort=True)
    uv_t, _ = cam.rotated(turns).project(X, distort=True)
    expected = np.array([_turn_pixel(p, cam, turns) for p in uv])
    np.testing.assert_allclose(uv_t, expected, atol=1e-6)


def test_full_turn_and_back_is_the_same_camera():
    cam = _camera((-0.2, 0.05, 0.003, -0.002, 0.0))
    for back in (cam.rotated(4), cam.rotated(1).rotated(-1), cam.rotated(2).rotated(2)):
        np.testing.assert_allclose(back.K, cam.K, atol=1e-12)
        np.testing.assert_allclose(back.R, cam.R, atol=1e-12)
        np.testing.assert_allclose(back.dist, cam.dist, atol=1e-15)
        assert (back.width, back.height) == (cam.width, cam.height)


def test_cropped_camera_sees_the_point_shifted_by_the_window():
    cam = _camera()
    X = _points(cam, 5)
    crop = cam.cropped(4, 6, cam.width - 8, cam.height - 10)
    np.testing.assert_allclose(crop.project(X)[0], cam.project(X)[0] - [4, 6], atol=1e-9)
    assert (crop.width, crop.height) == (312, 190)


def test_scaled_camera_keeps_the_relative_position_of_a_point():
    cam = _camera()
    X = _points(cam, 10)
    uv1, _ = cam.project(X)
    half = cam.scaled(0.5)
    uv5, _ = half.project(X)
    # Pixel centres map to pixel centres: (u + 0.5) / width is the same at both sizes.
    rel1 = (uv1 + 0.5) / [cam.width, cam.height]
    rel5 = (uv5 + 0.5) / [half.width, half.height]
    np.testing.assert_allclose(rel5, rel1, atol=1e-12)
    with pytest.raises(ValueError, match=r"r=1\.5"):
        cam.scaled(1.5)
