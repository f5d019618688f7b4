"""nuScenes schema constants and token helpers of the synthetic dataroot writer.

The 23 real category names, the 8 attributes, the 4 visibility levels, the mini scene names, the borrowed map
location and its semantic-prior file name; deterministic md5 tokens; value rounding of the written JSON.
"""
from __future__ import annotations

import hashlib
import math

import numpy as np

__all__ = [
    "LOCATION", "OTHER_LOCATIONS", "MAP_MASK_FILENAME", "SCENE_NAMES", "MINI_VAL_SCENES", "CATEGORIES",
    "ATTRIBUTES", "VISIBILITY_LEVELS", "LIDAR_CHANNEL", "MAP_LIST_LAYERS", "token", "visibility_token",
    "round_list", "yaw_quaternion",
]

LOCATION = "boston-seaport"
"""The synthetic world borrows this real map name (the devkit's NuScenesMap accepts only the 4 real ones)."""
OTHER_LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown")
MAP_MASK_FILENAME = "maps/36092f0b03a857c6a3403e25b4b7aab3.png"
"""The real semantic-prior file name of boston-seaport (the devkit's BitMap looks for it)."""
SCENE_NAMES = ("scene-0061", "scene-0103", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-0916",
               "scene-1077", "scene-1094", "scene-1100")
"""The official v1.0-mini scene names, in the order scenes are named (so 4 scenes give 3 mini_train + 1 mini_val)."""
MINI_VAL_SCENES = ("scene-0103", "scene-0916")
LIDAR_CHANNEL = "LIDAR_TOP"

CATEGORIES: tuple[tuple[str, str], ...] = (
    ("human.pedestrian.adult", "Adult subcategory."),
    ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.wheelchair", "Wheelchairs."),
    ("human.pedestrian.stroller", "Strollers."),
    ("human.pedestrian.personal_mobility", "Personal mobility devices."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.construction_worker", "Construction worker."),
    ("animal", "All animals."),
    ("vehicle.car", "Vehicle designed primarily for personal use."),
    ("vehicle.motorcycle", "Gasoline or electric powered 2-wheeled vehicle."),
    ("vehicle.bicycle", "Human or electric powered 2-wheeled vehicle."),
    ("vehicle.bus.bendy", "Bendy bus subcategory."),
    ("vehicle.bus.rigid", "Rigid bus subcategory."),
    ("vehicle.truck", "Vehicles primarily designed to haul cargo."),
    ("vehicle.construction", "Vehicles primarily designed for construction."),
    ("vehicle.emergency.ambulance", "All types of ambulances."),
    ("vehicle.emergency.police", "All types of police vehicles."),
    ("vehicle.trailer", "Any vehicle trailer."),
    ("movable_object.barrier", "Temporary road barrier placed in the scene."),
    ("movable_object.trafficcone", "All types of traffic cone."),
    ("movable_object.pushable_pullable", "Objects that a pedestrian may push or pull."),
    ("movable_object.debris", "Movable object that is left on the driveable surface."),
    ("static_object.bicycle_rack", "Area or device intended to park or secure the bicycles in a row."),
)
"""The 23 nuScenes categories (name, description); descriptions are short paraphrases."""

ATTRIBUTES: tuple[tuple[str, str], ...] = (
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
)

VISIBILITY_LEVELS: tuple[tuple[str, str, str], ...] = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)

MAP_LIST_LAYERS = ("polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
                    "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
                    "lane_connector")


def token(*parts: object) -> str:
    """Deterministic 32-hex token from a descriptive key."""
    return hashlib.md5(":".join(str(p) for p in parts).encode()).hexdigest()


def visibility_token(visible_px: int, silhouette_px: int) -> str:
    """nuScenes visibility bin ('1'..'4') of the fraction of the silhouette that is visible (all cameras)."""
    if silhouette_px <= 0:
        return "1"
    frac = visible_px / silhouette_px
    return "1" if frac < 0.4 else "2" if frac < 0.6 else "3" if frac < 0.8 else "4"


def round_list(values: np.ndarray | list[float], nd: int) -> list[float]:
    """Values rounded to ``nd`` decimals as Python floats (-0.0 written as 0.0)."""
    return [round(float(v), nd) + 0.0 for v in values]


def yaw_quaternion(yaw: float) -> list[float]:
    """Yaw-only quaternion (w, x, y, z), rounded to 8 decimals."""
    return round_list([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], 8)
