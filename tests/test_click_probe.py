"""Depth probe by clicking the scene: ray -> ground point -> the camera that sees it and its pixel."""
import numpy as np

from viewers.geometry3d import pick_camera_pixel, project_to_image, ray_ground_point


def _camera(yaw: float):
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    c2e = np.eye(4)
    c2e[:3, :3] = rz @ np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])
    c2e[:3, 3] = [0, 0, 1.5]
    return c2e


K = np.array([[100.0, 0, 175.5], [0, 100.0, 63.5], [0, 0, 1]])


def test_ray_meets_the_ground():
    p = ray_ground_point(np.array([0.0, 0.0, 10.0]), np.array([1.0, 0.0, -1.0]))
    assert np.allclose(p, [10.0, 0.0, 0.0])
    assert ray_ground_point(np.array([0.0, 0.0, 10.0]), np.array([1.0, 0.0, 1.0])) is None


def test_the_most_central_camera_is_picked_with_its_pixel():
    cams = [("CAM_FRONT", _camera(0.0), K, (128, 352)), ("CAM_FRONT_LEFT", _camera(np.radians(55)), K, (128, 352)),
            ("CAM_BACK", _camera(np.pi), K, (128, 352))]
    point = np.array([10.0, 1.0, 0.0])
    name, u, v = pick_camera_pixel(point, cams)
    assert name == "CAM_FRONT"
    uv, _ = project_to_image(point[None], cams[0][1], K)
    assert np.allclose([u, v], uv[0], atol=1e-4)
    # u = cx - f * y / x, v = cy + f * 1.5 / x
    assert abs(u - (175.5 - 100 * 1 / 10)) < 1e-3 and abs(v - (63.5 + 150 / 10)) < 1e-3
    name, _, _ = pick_camera_pixel(np.array([-10.0, 0.5, 0.0]), cams)
    assert name == "CAM_BACK"
    assert pick_camera_pixel(np.array([0.0, -30.0, 0.0]), cams) is None  # right side: no camera in this rig
