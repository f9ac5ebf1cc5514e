"""Cameras: JSON convention, validation, the orthogonal view family, projection."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from render.camera import Camera, default_camera, load_cameras, orthogonal_views, save_cameras, visible_vertices
from render.errors import CameraError


def test_json_round_trip_one_and_many(tmp_path):
    cam = Camera(position=(1, 2, 3), target=(0, 0.5, 0), up=(0, 1, 0), fov_deg=35, width=320, height=240)
    save_cameras(tmp_path / "one.json", [cam])
    assert load_cameras(tmp_path / "one.json") == [cam]
    save_cameras(tmp_path / "two.json", [cam, default_camera()])
    assert load_cameras(tmp_path / "two.json") == [cam, default_camera()]
    assert json.loads((tmp_path / "one.json").read_text())["fov_deg"] == 35.0


@pytest.mark.parametrize("text,message", [
    ("{", "cannot read"),
    ("[]", "empty list"),
    ('{"target": [0, 0, 0]}', "needs a position"),
    ('{"position": [0, 0, 1], "fov": 40}', "unknown camera field"),
    ('{"position": [0, 0, 1], "fov_deg": 190}', "fov_deg"),
    ('{"position": [0, 0, 1], "width": 0}', "width and height"),
    ('{"position": [0, 0, 1], "width": 100000}', "width and height"),
    ('{"position": [0, 0, 0]}', "coincide"),
    ('{"position": [0, 2, 0], "up": [0, 1, 0]}', "parallel"),
    ('{"position": [0, "a", 1]}', "three"),
    ('{"position": [0, NaN, 1]}', "finite"),
    ('{"position": [0, true, 1]}', "three numbers"),
    ('{"position": [0, 0, 1e308]}', "at most 1e\\+12"),
    ('{"position": [0, 0, 1], "fov_deg": true}', "must be numbers"),  # once read as 1 degree
    ('{"position": [0, 0, 1], "width": true}', "must be numbers"),  # once read as 1 pixel
    ('{"position": [0, 0, 1], "width": 1, "height": 1}', "at least 16 pixels"),
    ('[{"position": [0, 0, 1]}, {"position": [0, 0, 1], "height": 8}]', "camera 1 .* at least 16"),
    ('"camera"', "JSON object"),
])
def test_bad_camera_files(tmp_path, text, message):
    path = tmp_path / "cam.json"
    path.write_text(text)
    with pytest.raises(CameraError, match=message):
        load_cameras(path)


def test_missing_camera_file(tmp_path):
    with pytest.raises(CameraError, match="not found"):
        load_cameras(tmp_path / "nope.json")


def test_default_camera_and_views():
    cam = default_camera()
    assert cam.position == (0.0, 0.0, 2.2) and cam.target == (0.0, 0.0, 0.0) and cam.fov_deg == 40.0
    views = orthogonal_views(cam)
    np.testing.assert_allclose([v.position for v in views],
                               [[0, 0, 2.2], [2.2, 0, 0], [0, 0, -2.2], [-2.2, 0, 0]], atol=1e-9)
    # the normalised cube fits the default view with a margin
    corners = torch.tensor(np.array(np.meshgrid([-.5, .5], [-.5, .5], [-.5, .5])).reshape(3, -1).T, dtype=torch.float64)
    for view in views:
        uv, depth = view.project(corners)
        assert (depth > 0).all() and (uv > 0).all() and (uv < 256).all()


def test_projection_convention():
    cam = default_camera(100, 80)
    uv, depth = cam.project(torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]], dtype=torch.float64))
    assert uv[0].tolist() == pytest.approx([50.0, 40.0])
    assert uv[1, 0] > 50 and uv[1, 1] == pytest.approx(40.0)  # +X to the right
    assert uv[2, 1] < 40 and uv[2, 0] == pytest.approx(50.0)  # +Y up (rows grow downwards)
    assert depth[0] == pytest.approx(2.2)
    assert uv[1, 0] - 50 == pytest.approx(cam.focal_px * 0.1 / 2.2)


def test_transformed_follows_the_world():
    cam = Camera(position=(0, 0, 5), width=64, height=64)
    moved = cam.transformed(0.5, (1, 0, 0))
    p = torch.tensor([[0.2, 0.1, 0.3]], dtype=torch.float64)
    np.testing.assert_allclose(cam.project(p)[0], moved.project(0.5 * p + torch.tensor([1.0, 0, 0], dtype=torch.float64))[0])


def test_visible_vertices_of_a_sphere_are_its_near_half():
    """From +Z the sphere's near cap is seen, its far half is not (facing), and a point hidden behind the near
    surface along the same ray fails the z-buffer even when it faces the camera."""
    import trimesh

    sphere = trimesh.creation.icosphere(3, radius=0.3)
    v = np.asarray(sphere.vertices, np.float64)
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    hidden = np.array([[0.0, 0.0, -0.1]])  # inside the sphere, facing +Z, behind its near pole
    points, normals = np.concatenate([v, hidden]), np.concatenate([n, [[0.0, 0.0, 1.0]]])
    cam = default_camera(64, 64)
    uv, depth = (x.numpy() for x in cam.project(torch.as_tensor(points)))
    seen = visible_vertices(points, normals, uv, depth, cam.position, 64, 64)
    assert seen[:-1][v[:, 2] > 0.25].all() and not seen[:-1][v[:, 2] < 0].any()
    assert seen[:-1][v[:, 2] > 0.1].mean() > 0.7  # steeper parts: a cell can span more than the slack of depths
    assert not seen[-1]
    # a margin keeps points near the image's border out; facing 0.3 drops grazing points
    assert visible_vertices(points, normals, uv, depth, cam.position, 64, 64, margin=40).sum() == 0
    grazing = visible_vertices(points, normals, uv, depth, cam.position, 64, 64, facing=0.3)
    assert grazing.sum() < seen.sum() and not (grazing & ~seen).any()
