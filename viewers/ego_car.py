"""The ego-car mesh (trimesh): body, glass cabin, four wheels, yellow headlights at the front, red tail lights at
the back and an orange arrow on the roof pointing forward, so the car and its heading read from any view,
top-down included; vertex-coloured (no scipy needed for export).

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
HEADLIGHT_RGB = (255, 220, 60)
TAILLIGHT_RGB = (220, 30, 30)
ARROW_RGB = (255, 140, 0)


def _roof_arrow(z: float) -> trimesh.Trimesh:
    """A flat forward-pointing arrow (shaft + head, 5 cm thick) on the roof at height ``z``."""
    shaft = trimesh.creation.box(extents=(1.0, 0.3, 0.05))
    shaft.apply_translation((LENGTH * 0.2 - 0.35, 0.0, z))
    x0, x1, hw, t = LENGTH * 0.2 + 0.15, LENGTH * 0.2 + 0.75, 0.45, 0.05
    tri = np.array([(x0, -hw), (x1, 0.0), (x0, hw)])
    verts = np.array([(x, y, z - t / 2) for x, y in tri] + [(x, y, z + t / 2) for x, y in tri])
    faces = np.array([(0, 2, 1), (3, 4, 5), (0, 1, 4), (0, 4, 3), (1, 2, 5), (1, 5, 4), (2, 0, 3), (2, 3, 5)])
    head = trimesh.Trimesh(verts, faces, process=False)  # a triangular prism
    return trimesh.util.concatenate([shaft, head])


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
    parts = [_coloured(body, (235, 235, 240)), _coloured(cabin, (70, 110, 170))]
    front, back = LENGTH - REAR_OVERHANG, -REAR_OVERHANG
    light_z = WHEEL_RADIUS * 0.6 + body_h * 0.65
    for y in (-(WIDTH / 2 - 0.3), WIDTH / 2 - 0.3):
        head = trimesh.creation.box(extents=(0.08, 0.45, 0.18))
        head.apply_translation((front - 0.03, y, light_z))  # 1 cm proud of the body
        tail = trimesh.creation.box(extents=(0.08, 0.45, 0.15))
        tail.apply_translation((back + 0.03, y, light_z))
        parts += [_coloured(head, HEADLIGHT_RGB), _coloured(tail, TAILLIGHT_RGB)]
    parts.append(_coloured(_roof_arrow(WHEEL_RADIUS * 0.6 + body_h + cabin_h + 0.01), ARROW_RGB))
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
