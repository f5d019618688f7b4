"""A simple ego-car mesh (trimesh): body, cabin and four wheels, vertex-coloured (no scipy needed for export).

Ego frame (nuScenes): origin at the rear axle on the ground, x forward, y left, z up.
"""
from __future__ import annotations

import functools

import numpy as np
import trimesh

LENGTH, WIDTH, HEIGHT = 4.6, 1.9, 1.5
REAR_OVERHANG = 1.0
WHEEL_RADIUS, WHEEL_WIDTH = 0.35, 0.25
WHEELBASE = 2.7


def _coloured(mesh: trimesh.Trimesh, rgb: tuple[int, int, int]) -> trimesh.Trimesh:
    mesh.visual.vertex_colors = np.tile(np.array([*rgb, 255], np.uint8), (len(mesh.vertices), 1))
    return mesh


def ego_car_mesh() -> trimesh.Trimesh:
    """The car as one vertex-coloured mesh in the ego frame."""
    body_h = HEIGHT * 0.55
    body = trimesh.creation.box(extents=(LENGTH, WIDTH, body_h))
    body.apply_translation((LENGTH / 2 - REAR_OVERHANG, 0.0, WHEEL_RADIUS * 0.6 + body_h / 2))
    cabin_h = HEIGHT - WHEEL_RADIUS * 0.6 - body_h
    cabin = trimesh.creation.box(extents=(LENGTH * 0.5, WIDTH * 0.9, cabin_h))
    cabin.apply_translation((LENGTH * 0.2, 0.0, WHEEL_RADIUS * 0.6 + body_h + cabin_h / 2))
    parts = [_coloured(body, (230, 230, 235)), _coloured(cabin, (90, 140, 200))]
    for x in (0.0, WHEELBASE):
        for y in (-(WIDTH - WHEEL_WIDTH) / 2, (WIDTH - WHEEL_WIDTH) / 2):
            wheel = trimesh.creation.cylinder(radius=WHEEL_RADIUS, height=WHEEL_WIDTH, sections=16)
            wheel.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
            wheel.apply_translation((x, y, WHEEL_RADIUS))
            parts.append(_coloured(wheel, (30, 30, 30)))
    return trimesh.util.concatenate(parts)


@functools.lru_cache(maxsize=1)
def ego_car_glb() -> bytes:
    """The car as GLB bytes (for viser ``add_glb`` / rerun ``Asset3D``)."""
    return trimesh.Scene(ego_car_mesh()).export(file_type="glb")
