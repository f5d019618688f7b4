"""Small numpy geometry for drawing: box corners and edges, yaw quaternions, camera projection, BEV cell centres.

Ego frame: x forward, y left, z up. Box yaw is the clockwise convention of docs/PAPER_TO_CODE.md §2: a box with yaw ``a`` has its
``x_size`` edge along ``(cos a, -sin a)`` (the box frame is turned by ``-a`` counter-clockwise) and its ``y_size``
edge (a vehicle's length) along ``(sin a, cos a)``. The object faces ``(-sin a, -cos a)``, the box frame's -y: its
counter-clockwise heading is ``-a - pi/2``, the nuScenes yaw (:func:`front_direction`).
"""
from __future__ import annotations

import numpy as np

from beverse.config import BEVGrid
from beverse.data.nuscenes import matrix_to_quaternion

BOX_EDGES: np.ndarray = np.array([
    [0, 1], [1, 2], [2, 3], [3, 0],  # bottom
    [4, 5], [5, 6], [6, 7], [7, 4],  # top
    [0, 4], [1, 5], [2, 6], [3, 7],  # vertical
], dtype=np.int64)
"""The 12 edges of the corner order of :func:`box_corners`."""
WIREFRAME_SEGMENTS = len(BOX_EDGES) + 1
"""Segments per box of :func:`box_wireframe_segments`: the edges and the front mark."""


def box_frame_angle(yaw: np.ndarray) -> np.ndarray:
    """Counter-clockwise angle (rad) of the box frame (its ``x_size`` axis) of clockwise-convention yaws."""
    return -np.asarray(yaw, dtype=np.float64)


def front_direction(yaw: np.ndarray) -> np.ndarray:
    """``[n]`` clockwise yaws -> ``[n, 2]`` BEV unit vectors the objects face (move along when driving forward):
    ``(-sin a, -cos a)``, the box frame's -y (the mmdet3d 0.17 convention; nuScenes yaw = ``-a - pi/2``)."""
    a = np.asarray(yaw, dtype=np.float64).reshape(-1)
    return np.stack([-np.sin(a), -np.cos(a)], -1)


def front_centers(centers: np.ndarray, sizes: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """BEV centres ``[n, 2]`` of the front faces of boxes (gravity centres ``[n, 3]``, sizes ``[n, 3]``, clockwise
    yaw ``[n]``): half the ``y_size`` ahead of the centre along :func:`front_direction`."""
    c = np.asarray(centers, np.float64).reshape(-1, 3)[:, :2]
    half = np.asarray(sizes, np.float64).reshape(-1, 3)[:, 1:2] / 2.0
    return c + front_direction(yaw) * half


def rotation_z(angle: np.ndarray) -> np.ndarray:
    """``[n]`` counter-clockwise angles -> ``[n, 3, 3]`` rotations acting on column vectors."""
    a = np.asarray(angle, dtype=np.float64).reshape(-1)
    c, s = np.cos(a), np.sin(a)
    r = np.zeros((len(a), 3, 3))
    r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1], r[:, 2, 2] = c, -s, s, c, 1.0
    return r


def box_corners(centers: np.ndarray, sizes: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Corners ``[n, 8, 3]`` of boxes with gravity centres ``[n, 3]``, sizes ``[n, 3]`` and clockwise yaw ``[n]``.

    Order: bottom face (-x-y, +x-y, +x+y, -x+y in the box frame) then the top face in the same order.
    """
    unit = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                     [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=np.float64) * 0.5
    local = unit[None] * np.asarray(sizes, np.float64).reshape(-1, 1, 3)
    rot = rotation_z(box_frame_angle(yaw))
    return (local @ rot.transpose(0, 2, 1) + np.asarray(centers, np.float64).reshape(-1, 1, 3)).astype(np.float32)


def box_edge_segments(centers: np.ndarray, sizes: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """All wireframe edges of ``n`` boxes as segments ``[n * 12, 2, 3]``."""
    corners = box_corners(centers, sizes, yaw)
    return corners[:, BOX_EDGES].reshape(-1, 2, 3)


def box_front_segments(centers: np.ndarray, sizes: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """The front mark of ``n`` boxes: segments ``[n, 2, 3]`` on the top face, from its centre to the middle of its
    front edge (:func:`front_centers`; drawn on top so that ground layers never hide it)."""
    c = np.asarray(centers, np.float64).reshape(-1, 3)
    top = c[:, 2:3] + np.asarray(sizes, np.float64).reshape(-1, 3)[:, 2:3] / 2.0
    start = np.concatenate([c[:, :2], top], 1)
    end = np.concatenate([front_centers(centers, sizes, yaw), top], 1)
    return np.stack([start, end], 1).astype(np.float32)


def box_wireframe_segments(centers: np.ndarray, sizes: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """The 12 edges and the front mark of ``n`` boxes, box by box: segments ``[n * 13, 2, 3]``
    (:func:`box_edge_segments`, :func:`box_front_segments`)."""
    n = np.asarray(centers).reshape(-1, 3).shape[0]
    edges = box_edge_segments(centers, sizes, yaw).reshape(n, len(BOX_EDGES), 2, 3)
    front = box_front_segments(centers, sizes, yaw).reshape(n, 1, 2, 3)
    return np.concatenate([edges, front], 1).reshape(-1, 2, 3)


def yaw_quaternion_wxyz(yaw: np.ndarray) -> np.ndarray:
    """``[n]`` clockwise yaws -> ``[n, 4]`` (w, x, y, z) rotations about +z (viser order)."""
    h = box_frame_angle(yaw).reshape(-1)
    return np.stack([np.cos(h / 2), np.zeros_like(h), np.zeros_like(h), np.sin(h / 2)], -1).astype(np.float32)


def yaw_quaternion_xyzw(yaw: np.ndarray) -> np.ndarray:
    """``[n]`` clockwise yaws -> ``[n, 4]`` (x, y, z, w) rotations about +z (rerun order)."""
    q = yaw_quaternion_wxyz(yaw)
    return q[:, [1, 2, 3, 0]]


def matrix_to_wxyz(rot: np.ndarray) -> np.ndarray:
    """A ``[3, 3]`` rotation -> unit quaternion (w, x, y, z), float32 (the data layer's conversion)."""
    return matrix_to_quaternion(rot).astype(np.float32)


def project_to_image(points_ego: np.ndarray, cam_to_ego: np.ndarray, intrinsic: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Project ego points ``[..., 3]`` into a camera: returns pixels ``[..., 2]`` (u, v) and camera depth ``[...]``
    (z along the optical axis; <= 0 means behind the camera)."""
    ego_to_cam = np.linalg.inv(cam_to_ego)
    p = np.asarray(points_ego, dtype=np.float64)
    cam = p @ ego_to_cam[:3, :3].T + ego_to_cam[:3, 3]
    z = cam[..., 2]
    uvw = cam @ np.asarray(intrinsic, np.float64).T
    uv = uvw[..., :2] / np.where(np.abs(uvw[..., 2:3]) < 1e-6, 1e-6, uvw[..., 2:3])
    return uv.astype(np.float32), z.astype(np.float32)


def projected_box_segments(boxes_centers: np.ndarray, sizes: np.ndarray, yaw: np.ndarray, cam_to_ego: np.ndarray,
                           intrinsic: np.ndarray, image_size: tuple[int, int], min_depth: float = 0.5
                           ) -> tuple[np.ndarray, np.ndarray]:
    """2D wireframe segments of boxes in one camera image: the 12 edges and the front mark of each
    (:func:`box_wireframe_segments`).

    Returns segments ``[k, 2, 2]`` (pixels) and the index of the box of each segment ``[k]``; segments with an end
    behind ``min_depth`` and boxes fully outside the ``(H, W)`` image are dropped.
    """
    n = len(boxes_centers)
    if n == 0:
        return np.zeros((0, 2, 2), np.float32), np.zeros(0, np.int64)
    segs3 = box_wireframe_segments(boxes_centers, sizes, yaw).reshape(n, WIREFRAME_SEGMENTS * 2, 3)
    uv, z = project_to_image(segs3, cam_to_ego, intrinsic)  # [n, 2S, 2], [n, 2S]
    h, w = image_size
    inside = ((uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h) & (z > min_depth)).any(1)
    uv, z = uv.reshape(n, WIREFRAME_SEGMENTS, 2, 2), z.reshape(n, WIREFRAME_SEGMENTS, 2)
    keep = (z > min_depth).all(-1) & inside[:, None]
    box, seg = np.nonzero(keep)  # box-major, segments in box_wireframe_segments order
    if box.size == 0:
        return np.zeros((0, 2, 2), np.float32), np.zeros(0, np.int64)
    return uv[box, seg].astype(np.float32), box.astype(np.int64)


def cell_centers(grid: BEVGrid) -> tuple[np.ndarray, np.ndarray]:
    """Metric cell centres of a grid: xs ``[W]``, ys ``[H]``."""
    nx, ny, _ = grid.nx
    xs = grid.xbound[0] + (np.arange(nx) + 0.5) * grid.xbound[2]
    ys = grid.ybound[0] + (np.arange(ny) + 0.5) * grid.ybound[2]
    return xs, ys


def pixel_to_metric(rows: np.ndarray, cols: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """Fractional BEV (row, col) -> ego (x, y) ``[..., 2]`` (cell centres at integer indices)."""
    x = grid.xbound[0] + (np.asarray(cols, np.float64) + 0.5) * grid.xbound[2]
    y = grid.ybound[0] + (np.asarray(rows, np.float64) + 0.5) * grid.ybound[2]
    return np.stack([x, y], -1)


def ray_ground_point(origin: np.ndarray, direction: np.ndarray, ground_z: float = 0.0) -> np.ndarray | None:
    """Where a viewer ray ``origin + t * direction`` (ego frame) meets the plane ``z = ground_z``; None when the ray
    points away from it."""
    o, d = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
    if abs(d[2]) < 1e-9:
        return None
    t = (ground_z - o[2]) / d[2]
    return None if t <= 0 else o + t * d


def pick_camera_pixel(point_ego: np.ndarray, cameras: list[tuple[str, np.ndarray, np.ndarray, tuple[int, int]]]
                      ) -> tuple[str, float, float] | None:
    """The camera that sees an ego point most centrally, and the pixel it lands on.

    cameras: ``(name, cam_to_ego [4, 4], intrinsic [3, 3], (H, W))`` per camera. Returns ``(name, u, v)`` or None
    when no camera sees the point in front of it.
    """
    best: tuple[float, str, float, float] | None = None
    for name, c2e, k, (h, w) in cameras:
        uv, z = project_to_image(np.asarray(point_ego, np.float64)[None], c2e, k)
        u, v = float(uv[0, 0]), float(uv[0, 1])
        if z[0] <= 0.1 or not (0 <= u <= w - 1 and 0 <= v <= h - 1):
            continue
        off_centre = abs(u - (w - 1) / 2) / w
        if best is None or off_centre < best[0]:
            best = (off_centre, name, u, v)
    return None if best is None else best[1:]
