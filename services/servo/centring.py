"""Where the object is in the view: the pixels whose colours the empty cell does not show.

A cell records its empty turntable once (``Background.learn``: the palette labels its views show
over the camera's disk); in any later view, the object is every pixel of another label. Its
middle's offset from the image centre (``object_offset``) and the arm's own camera frame give the
table point it lies at (``seen_point``): the controller aims there next.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MIN_SHARE = 0.002       # a label of the empty cell: at least this share of its views' pixels
MIN_OBJECT_PIXELS = 60  # fewer object pixels than this: the object is not in view
END_PX = 1.5            # an end of the object: its pixels this near its outermost along a direction


@dataclass(frozen=True)
class Background:
    """The palette labels of the empty cell (a boolean per label)."""
    labels: np.ndarray

    @classmethod
    def learn(cls, label_images, mask: np.ndarray, n_colors: int, min_share: float = MIN_SHARE) -> "Background":
        """The labels that cover at least ``min_share`` of the empty cell's views (within ``mask``)."""
        counts = np.zeros(n_colors, np.int64)
        total = 0
        for labels in label_images:
            inside = labels[mask]
            counts += np.bincount(inside, minlength=n_colors)[:n_colors]
            total += inside.size
        return cls(counts >= max(1, min_share * total))


def _object_pixels(labels: np.ndarray, mask: np.ndarray, background: Background):
    """(xs, ys) of the object's pixels in the disk, and the image centre (x, y); None when
    fewer than ``MIN_OBJECT_PIXELS`` are in view."""
    ys, xs = np.nonzero(mask & ~background.labels[labels])
    if len(xs) < MIN_OBJECT_PIXELS:
        return None
    return xs, ys, ((labels.shape[1] - 1) / 2.0, (labels.shape[0] - 1) / 2.0)


def object_offset(labels: np.ndarray, mask: np.ndarray, background: Background) -> tuple[float, float, int] | None:
    """(u, v, n): how far right and down of the image centre the object's pixels' middle lies
    (px), and how many there are; None when too few are in view."""
    found = _object_pixels(labels, mask, background)
    if found is None:
        return None
    xs, ys, (centre_x, centre_y) = found
    return float(xs.mean() - centre_x), float(ys.mean() - centre_y), int(len(xs))


def outline_centre(labels: np.ndarray, mask: np.ndarray, background: Background) -> tuple[float, float] | None:
    """The middle of the object's outline (px right and down of the image centre): the centroid
    of the convex hull of its pixels (a mark or a band across the top in a colour the empty cell
    shows too is still the top); None when too few are in view."""
    found = _object_pixels(labels, mask, background)
    if found is None:
        return None
    xs, ys, (centre_x, centre_y) = found
    moments = cv2.moments(cv2.convexHull(np.stack([xs, ys], axis=1).astype(np.int32)))
    if moments["m00"] <= 0:
        return None
    return float(moments["m10"] / moments["m00"] - centre_x), float(moments["m01"] / moments["m00"] - centre_y)


def middle_along(labels: np.ndarray, background: Background, direction,
                 margin_px: int = 2) -> tuple[float, int] | None:
    """Where the object's middle lies along ``direction`` (unit, px right and down), over the
    whole image (its corners too, past the camera's disk): (px from the image centre, beyond).
    With both ends in view it is halfway between them (``beyond`` 0). Where the image's edge
    cuts one end (the object's pixels within ``margin_px`` of the edge there), the object runs
    on past the edge, so its middle lies at least halfway between the end in view and the edge:
    that point, and ``beyond`` +1 or -1, the way the middle may lie farther. None when the edge
    cuts both ends or too few pixels are. The object is the connected region of its pixels
    nearest the centre (a stray patch of a colour the empty cell does not show is not it)."""
    found = ~background.labels[labels]
    n, regions, stats, _ = cv2.connectedComponentsWithStats(found.astype(np.uint8), connectivity=8)
    if n <= 1:
        return None
    h, w = labels.shape
    centre_x, centre_y = (w - 1) / 2.0, (h - 1) / 2.0
    ys, xs = np.nonzero(regions)
    nearest = regions[ys, xs][np.argmin((xs - centre_x) ** 2 + (ys - centre_y) ** 2)]
    if stats[nearest, cv2.CC_STAT_AREA] < MIN_OBJECT_PIXELS:
        return None
    ys, xs = np.nonzero(regions == nearest)
    along = (xs - centre_x) * float(direction[0]) + (ys - centre_y) * float(direction[1])
    inside = (np.minimum(xs, ys) >= margin_px) & (xs <= w - 1 - margin_px) & (ys <= h - 1 - margin_px)
    low, high = float(along.min()), float(along.max())
    # an end is in view where some of its outermost pixels lie off the image's edge; where the
    # edge cuts the object, all of them lie on it
    low_seen, high_seen = (bool(inside[end].any()) for end in (along <= low + END_PX, along >= high - END_PX))
    if not (low_seen or high_seen):
        return None
    return (low + high) / 2.0, int(low_seen) - int(high_seen)


def seen_point(camera_frame, u: float, v: float, focal_px: float, distance_m: float) -> np.ndarray:
    """The point (world, m) that the image point (u, v) px right and down of the centre shows
    ``distance_m`` along the camera's axis: the camera's position, its axis and its image axes
    (``camera_frame``: position, right, up, forward) from the arm's own joints."""
    position, right, up, forward = camera_frame
    return position + distance_m * (forward + (u * right - v * up) / focal_px)


def ray_on_plane(camera_frame, u: float, v: float, focal_px: float, z: float) -> np.ndarray | None:
    """Where the ray through the image point (u, v) meets the horizontal plane at height ``z``
    (world, m); None for a ray that does not (a camera looking level)."""
    position, right, up, forward = camera_frame
    ray = forward + (u * right - v * up) / focal_px
    if ray[2] > -1e-6:
        return None
    return position + (z - position[2]) / ray[2] * ray
