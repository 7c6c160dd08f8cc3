"""Where the object stands and how far the camera looks from: the cell's layout for an object.

The camera looks at the object's centre from ``camera_distance_m`` at every elevation 0..90, so
the distance sets how much of the view the object fills. The default is the milk pack's
framing: at elevation 90 the top face's farthest point from the axis is ``VIEW_FILL`` of its
distance from the camera (the pack's corners just reach the rim of the camera's disk of view),
and the camera stays ``CLEARANCE_M`` outside the object's bounding sphere on the way up.

The arm must reach that pose at every elevation. In the task where the object may stand anywhere
near its place (``placement_layout``), the arm must reach it while aiming at any point within
``PLACEMENT_RADIUS_M`` of the place; that cell's place and distance are chosen for the room.
Otherwise the object's centre stands at the pack's place when it can (0.31 m in front of the arm, 0.11 m below its base); otherwise at the place
nearest to it, on a turntable raised or lowered to carry it, where the inverse kinematics
solves every elevation with room to spare (``REACH_MARGIN``). An object whose framing no place
allows is too large for this arm (``ObjectError``, one sentence).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .objects import ObjectError, SceneObject

NOMINAL_CENTRE_M = (0.31, -0.11)        # x (in front of the arm), z of the milk pack's centre
TURNTABLE_BOTTOM_Z = -0.2975            # the turntable's underside, just above the floor
TURNTABLE_MIN_THICKNESS_M = 0.02
REACH_MARGIN = 0.99                     # |cos(elbow)| at most this at every elevation
CLEARANCE_M = 0.03
PACK_TOP_RADIUS_M = math.hypot(0.0475, 0.0325)
VIEW_FILL = PACK_TOP_RADIUS_M / (0.20 - 0.0975)   # the milk pack at 0.20 m: its corners at the view's rim
SEARCH_X_M = np.round(np.arange(0.15, 0.45001, 0.005), 4)
PLACEMENT_RADIUS_M = 0.04               # the task with the object anywhere: within 40 mm of its place
MIN_PLACEMENT_RADIUS_M = 0.03           # ... at least 30 mm, where the arm's reach allows no more
NEAREST_FRAMING = 0.85                  # ... the camera then as near as 0.85 of the framing distance
SEARCH_Z_M = np.round(np.arange(-0.26, 0.10001, 0.005), 4)


@dataclass(frozen=True)
class Arm:
    """The pitch chain in the arm's vertical plane (read from the scene's XML)."""
    shoulder_z: float
    upper_arm_m: float
    forearm_m: float
    wrist_to_camera_m: float


@dataclass(frozen=True)
class Layout:
    centre_x: float           # the object's centre, m in front of the arm's axis
    centre_z: float           # its height
    camera_distance_m: float
    turntable_top_z: float    # where the object's base stands
    placement_radius_m: float = 0.0   # the object may stand anywhere this near its place (the arm aims there)


def planar_ik(arm: Arm, rho: float, z: float, distance: float, elevation_deg: float):
    """(shoulder, elbow, wrist) pitch angles in rad putting the camera ``distance`` from the point
    (rho, z) of the arm's plane, looking at it from ``elevation_deg``; elbow up. ``cos_elbow``
    outside -1..1 means out of reach: returned as the fourth value."""
    e = math.radians(elevation_deg)
    rho_c, z_c = rho - distance * math.cos(e), z + distance * math.sin(e)
    rho_w, z_w = rho_c - arm.wrist_to_camera_m * math.cos(e), z_c + arm.wrist_to_camera_m * math.sin(e)
    dx, dz = rho_w, z_w - arm.shoulder_z
    l1, l2 = arm.upper_arm_m, arm.forearm_m
    cos_elbow = (dx * dx + dz * dz - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    if not -1.0 <= cos_elbow <= 1.0:
        return None, None, None, cos_elbow
    elbow = math.acos(cos_elbow)   # lift2 > 0: the forearm turns down from the upper arm
    shoulder = math.atan2(-dz, dx) - math.atan2(l2 * math.sin(elbow), l1 + l2 * math.cos(elbow))
    return shoulder, elbow, e - shoulder - elbow, cos_elbow


def reaches(arm: Arm, rho: float, z: float, distance: float) -> bool:
    """Every elevation 0..90 (1-deg steps) solvable with ``REACH_MARGIN`` to spare."""
    return all(abs(planar_ik(arm, rho, z, distance, e)[3]) <= REACH_MARGIN for e in range(0, 91))


def framing_distance(obj: SceneObject) -> float:
    """The camera distance that frames ``obj`` as the milk pack is framed (module docstring)."""
    framed = obj.half_height_m + obj.top_radius_m / VIEW_FILL
    return round(max(framed, obj.bounding_radius_m + CLEARANCE_M), 3)


def _cos_elbows(arm: Arm, rho: np.ndarray, z: np.ndarray, distance: float, elevations_deg: np.ndarray) -> np.ndarray:
    """``planar_ik``'s cos(elbow) for every (rho, z) pair (rows) at every elevation (columns)."""
    e = np.radians(elevations_deg)[None, :]
    reach = distance + arm.wrist_to_camera_m
    dx = rho[:, None] - reach * np.cos(e)
    dz = z[:, None] + reach * np.sin(e) - arm.shoulder_z
    l1, l2 = arm.upper_arm_m, arm.forearm_m
    return (dx * dx + dz * dz - l1 * l1 - l2 * l2) / (2 * l1 * l2)


def _room(arm: Arm, z: float, distance: float) -> tuple[float, float]:
    """(the place x, the room r) at height ``z``: the most room for aim points around a place
    (every rho in x - r .. x + r reaches every elevation with ``REACH_MARGIN`` to spare), up to
    ``PLACEMENT_RADIUS_M`` (1 mm steps), at the place nearest the pack's that has it."""
    rho = np.round(np.arange(0.10, 0.50, 0.001), 4)
    ok = (np.abs(_cos_elbows(arm, rho, np.full_like(rho, z), distance, np.arange(0, 91))) <= REACH_MARGIN).all(axis=1)
    if not ok.any():
        return NOMINAL_CENTRE_M[0], 0.0
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(np.int8), 0]))
    stretches = [(float(rho[a]), float(rho[b - 1])) for a, b in zip(edges[::2], edges[1::2])]
    lo, hi = max(stretches, key=lambda s: s[1] - s[0])
    room = min(PLACEMENT_RADIUS_M, math.floor((hi - lo) / 2 * 1000 + 1e-9) / 1000)
    x = min(max(NOMINAL_CENTRE_M[0], lo + room), hi - room)     # the room, as near the pack's place as it goes
    return round(x, 3), room


@functools.lru_cache(maxsize=64)
def placement_layout(obj: SceneObject, arm: Arm) -> Layout:
    """The cell of the task where the object may stand anywhere near its place: the place and
    camera distance that leave the arm room to aim at every point within ``PLACEMENT_RADIUS_M``
    (40 mm) of it at every elevation. The camera looks from the object's framing distance (or as
    near as ``NEAREST_FRAMING`` of it, where the arm needs it: the cereal box); the place is the
    one nearest the pack's with room for the whole disk, else the one with the most room (at
    least ``MIN_PLACEMENT_RADIUS_M``; ObjectError otherwise)."""
    h = obj.half_height_m
    framing = framing_distance(obj)
    lowest = TURNTABLE_BOTTOM_Z + TURNTABLE_MIN_THICKNESS_M + h
    best = None          # (room, layout) of the most room seen
    x0, z0 = NOMINAL_CENTRE_M
    for distance in np.round(np.arange(framing, max(obj.bounding_radius_m + CLEARANCE_M, NEAREST_FRAMING * framing)
                                       - 1e-9, -0.005), 3):
        fitting = []
        for z in SEARCH_Z_M[SEARCH_Z_M >= lowest]:
            x, room = _room(arm, float(z), float(distance))
            if best is None or room > best[0]:
                best = (room, Layout(float(x), float(z), float(distance), round(float(z) - h, 6), room))
            if room >= PLACEMENT_RADIUS_M:
                fitting.append((float(z), float(x)))
        if fitting:
            z, x = min(fitting, key=lambda p: (p[1] - x0) ** 2 + (p[0] - z0) ** 2)
            return Layout(x, z, float(distance), round(z - h, 6), PLACEMENT_RADIUS_M)
    if best is None or best[0] < MIN_PLACEMENT_RADIUS_M:
        room = 0.0 if best is None else best[0]
        raise ObjectError(f"{obj.describe()} leaves the arm room to aim within {room * 1000:.0f} mm of its place "
                          f"at most, fewer than the {MIN_PLACEMENT_RADIUS_M * 1000:.0f} mm the task with the object "
                          f"anywhere needs; scale it down (size_m, or box_m for a box) or use --task paper")
    return best[1]


@functools.lru_cache(maxsize=64)
def layout(obj: SceneObject, arm: Arm, camera_distance_m: float | None = None) -> Layout:
    """Where ``obj`` stands and the camera's distance (ObjectError: no place the arm reaches)."""
    distance = framing_distance(obj) if camera_distance_m is None else float(camera_distance_m)
    inside = obj.bounding_radius_m + 0.005
    if distance < inside:
        raise ObjectError(f"a camera {distance:g} m from {obj.name}'s centre would be inside it (it reaches "
                          f"{obj.bounding_radius_m:.3f} m from its centre); use a camera distance of at least "
                          f"{inside:.3f} m, or the object's default ({framing_distance(obj):g} m)")
    h = obj.half_height_m

    def fits(x, z):
        return z - h >= TURNTABLE_BOTTOM_Z + TURNTABLE_MIN_THICKNESS_M and reaches(arm, x, z, distance)

    x0, z0 = NOMINAL_CENTRE_M
    if fits(x0, z0):
        return Layout(x0, z0, distance, round(z0 - h, 6))
    places = sorted(((x, z) for x in SEARCH_X_M for z in SEARCH_Z_M), key=lambda p: (p[0] - x0) ** 2 + (p[1] - z0) ** 2)
    for x, z in places:
        if fits(float(x), float(z)):
            return Layout(float(x), float(z), distance, round(float(z) - h, 6))
    reach = max_distance(arm)
    what = ("to see its top whole" if camera_distance_m is None else "as asked")
    raise ObjectError(f"{obj.describe()} is too large for the arm: the camera must look from {distance:g} m "
                      f"{what}, and the arm reaches every elevation from at most {reach:.2f} m; scale the object "
                      f"down (size_m, or box_m for a box) to at most about {math.floor(reach / distance * 100) / 100:.2f} "
                      f"of its size")


@functools.lru_cache(maxsize=4)
def max_distance(arm: Arm) -> float:
    """The largest camera distance some place of the object's centre allows."""
    best = 0.0
    for distance in np.arange(0.10, 0.40, 0.005):
        if any(reaches(arm, float(x), float(z), float(distance)) for x in SEARCH_X_M[::2] for z in SEARCH_Z_M[::2]):
            best = float(distance)
        elif best:
            break
    return best
