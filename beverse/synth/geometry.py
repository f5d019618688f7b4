"""Geometry helpers of the synthetic world: 2D vectors, rectangles, densified segments, box corners, polylines.

Frames and units: global (map) frame, x east, y north, z up, metres; headings in radians counter-clockwise from +x.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["unit", "right_normal", "wrap_angle", "densify", "axis_rect", "oriented_rect", "box_corners", "Polyline"]


def unit(yaw: float) -> np.ndarray:
    """Unit vector (2,) of heading ``yaw``."""
    return np.array([math.cos(yaw), math.sin(yaw)])


def right_normal(yaw: float) -> np.ndarray:
    """Unit vector pointing to the right of heading ``yaw``."""
    return np.array([math.sin(yaw), -math.cos(yaw)])


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) wrapped into [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def densify(a: np.ndarray, b: np.ndarray, spacing: float) -> np.ndarray:
    """Points from a to b (both included) at most ``spacing`` apart, shape (N, 2)."""
    n = max(int(math.ceil(float(np.hypot(*(b - a))) / spacing)), 1)
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    return a[None] * (1 - t) + b[None] * t


def axis_rect(cx: float, cy: float, half_x: float, half_y: float) -> np.ndarray:
    """Axis-aligned rectangle as a counter-clockwise (4, 2) ring."""
    return np.array([[cx - half_x, cy - half_y], [cx + half_x, cy - half_y],
                     [cx + half_x, cy + half_y], [cx - half_x, cy + half_y]])


def oriented_rect(center: np.ndarray, yaw: float, length: float, width: float) -> np.ndarray:
    """Counter-clockwise (4, 2) ring of a rectangle with its length along ``yaw``."""
    f, l = unit(yaw) * length / 2, unit(yaw + math.pi / 2) * width / 2
    return np.stack([center - f - l, center + f - l, center + f + l, center - f + l])


def box_corners(center_bottom: np.ndarray, size_wlh: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Corners (N, 8, 3) of boxes given bottom centres (N, 3), sizes (N, 3) as (w, l, h) and yaws (N,).

    Order: front face first (nuScenes ``Box.corners`` order): (+l, +w, top), (+l, -w, top), (+l, -w, bottom),
    (+l, +w, bottom), then the same at -l.
    """
    w, l, h = size_wlh[:, 0:1], size_wlh[:, 1:2], size_wlh[:, 2:3]
    sx = np.array([1, 1, 1, 1, -1, -1, -1, -1], float)[None]
    sy = np.array([1, -1, -1, 1, 1, -1, -1, 1], float)[None]
    sz = np.array([1, 1, 0, 0, 1, 1, 0, 0], float)[None]
    lx, ly, lz = sx * l / 2, sy * w / 2, sz * h
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = center_bottom[:, 0:1] + c * lx - s * ly
    y = center_bottom[:, 1:2] + s * lx + c * ly
    z = center_bottom[:, 2:3] + lz
    return np.stack([x, y, z], -1)


class Polyline:
    """A 2D path (global metres) parametrised by arc length ``s`` with smooth (interpolated) headings."""

    def __init__(self, points: np.ndarray):
        pts = np.asarray(points, float)
        keep = np.r_[True, np.hypot(*np.diff(pts, axis=0).T) > 1e-6]
        pts = pts[keep]
        if len(pts) < 2:
            raise ValueError("a polyline needs two distinct points")
        seg = np.diff(pts, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.points = pts
        self.s = np.r_[0.0, np.cumsum(seg_len)]
        self.length = float(self.s[-1])
        seg_yaw = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        mid_s = (self.s[:-1] + self.s[1:]) / 2
        self._yaw_s = np.r_[0.0, mid_s, self.length]
        self._yaw = np.r_[seg_yaw[0], seg_yaw, seg_yaw[-1]]

    def position(self, s: np.ndarray | float) -> np.ndarray:
        """Points (..., 2) at arc lengths ``s`` (clamped to the path)."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        return np.stack([np.interp(s, self.s, self.points[:, 0]), np.interp(s, self.s, self.points[:, 1])], -1)

    def position_extended(self, s: np.ndarray | float) -> np.ndarray:
        """Like :meth:`position`, but continued straight beyond both ends."""
        s = np.asarray(s, float)
        p = self.position(s)
        before, after = np.minimum(s, 0.0), np.maximum(s - self.length, 0.0)
        u0 = (self.points[1] - self.points[0]) / max(self.s[1], 1e-9)
        u1 = (self.points[-1] - self.points[-2]) / max(self.s[-1] - self.s[-2], 1e-9)
        return p + before[..., None] * u0 + after[..., None] * u1

    def chord_pose(self, s: float, half_base: float) -> tuple[np.ndarray, float]:
        """Pose (centre, yaw) of a vehicle whose two axles, ``2 * half_base`` apart, are both on the path around
        arc length ``s`` (so long vehicles cut corners like real ones instead of swinging out)."""
        if half_base <= 1e-6:
            return self.position(s), float(self.heading(s))
        front, rear = self.position_extended(s + half_base), self.position_extended(s - half_base)
        d = front - rear
        return (front + rear) / 2, math.atan2(d[1], d[0])

    def heading(self, s: np.ndarray | float) -> np.ndarray:
        """Headings (radians, wrapped to [-pi, pi)) at arc lengths ``s``."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        return wrap_angle(np.interp(s, self._yaw_s, self._yaw))

    def curvature(self, s: np.ndarray) -> np.ndarray:
        """Absolute curvature (1/m) by finite differences of the heading (1 m baseline)."""
        d = 0.5
        return np.abs(wrap_angle(self.heading(s + d) - self.heading(s - d))) / (2 * d)

    def offset(self, distance: float) -> "Polyline":
        """The path shifted by ``distance`` metres to its right (mitred vertices)."""
        p = self.points
        seg = np.diff(p, axis=0)
        n = np.stack([seg[:, 1], -seg[:, 0]], -1) / np.hypot(seg[:, 0], seg[:, 1])[:, None]
        vn = np.concatenate([n[:1], n[:-1] + n[1:], n[-1:]])
        vn /= np.maximum(np.hypot(vn[:, 0], vn[:, 1])[:, None], 1e-9)
        cos_half = np.concatenate([[1.0], np.sum(n[:-1] * vn[1:-1], 1), [1.0]])
        return Polyline(p + vn * (distance / np.maximum(cos_half, 0.3))[:, None])
