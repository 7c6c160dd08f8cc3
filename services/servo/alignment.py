"""How the view at the top is turned and shifted against the goal image the cell recorded.

At the top the camera looks straight down at the object's top, a flat face the directional light
shades alike at every roll: the view at the goal pose, wherever the object stands and however it
is turned, is the recorded goal image turned by the gripper's roll error and shifted by its
centring error. ``align`` finds that turn and shift to a small fraction of a pixel and of a degree
by maximising the enhanced correlation coefficient between the two grey images (OpenCV's
``findTransformECC``, a Euclidean warp; invariant to the light's brightness and the camera's
contrast), over the camera's disk:

* the start turns (the fine phase's first view: every 10 deg of a turn; a later one: what the
  last command left), ranked by the grey images' correlation at a quarter of the resolution, in
  polar coordinates about the centre, where every whole-degree turn is a shift (one FFT);
* the best of them, and the best at least ``FAR_DEG`` from it (a narrow top's outline looks
  alike half a turn away), aligned at half the resolution, the better correlation kept. ECC's
  sub-pixel warp there is good to 0.02 deg and 0.04 px of the full image (p95 over views turned
  3 deg and shifted 4 px under noise and a contrast change), where refining it at full
  resolution took 4.5x the time for 0.01 deg and 0.02 px (measured on this machine:
  docs/precise.md, "The last fraction of a step").

The warp maps the goal's pixels to this view's: ``rotation_deg`` is how far the view is turned
against the goal (the gripper's roll beyond the goal's, positive counter-clockwise), and
``offset_px`` where the goal's centre, the grasp centre, lies in this view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

SMOOTHING_PX = 1.0      # the grey images are smoothed this much first (noise, JPEG blocks)
ITERATIONS = 30         # ECC's iterations at half resolution
EPSILON = 1e-4          # ... and the change in the correlation that ends them
MIN_SCORE = 0.5         # a correlation below this is no alignment (another face, the object out of view)
POLAR_ANGLES = 360      # the start turns are ranked to the whole degree
ECC_STARTS = 2          # of many start turns, ECC runs from this many of the best-ranked ...
FAR_DEG = 45.0          # ... each this far from the others' (the half turn a narrow top aliases)
MAX_TRIES = 4           # ... trying at most this many (a start ECC fails from gives way to the next)
RETRY_TURNS_DEG = (1.0, -1.0, 2.0)   # ECC failing from a start tries again this much turned: on a top
                        # of stripes running out of view its Hessian is near singular, and it met NaN
                        # from turns of 0, 0.05 and 0.5 deg of one view and converged from 0.2, 1 and 2
WEAK_SHIFT = 0.05       # a goal image fixes no shift along a direction its texture's gradients
                        # carry under this share of the other's (built-in tops: 0.28-0.99, but a
                        # top of stripes running out of view 0.0000)


@dataclass(frozen=True)
class Alignment:
    rotation_deg: float                 # the view turned against the goal image
    offset_px: tuple[float, float]      # where the goal's centre lies in this view (right, down of the centre)
    score: float                        # the correlation reached (1: the same image)


def grey(image: np.ndarray) -> np.ndarray:
    """The image as ECC reads it: grey, float32, smoothed ``SMOOTHING_PX``."""
    gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    return cv2.GaussianBlur(gray, (0, 0), SMOOTHING_PX).astype(np.float32)


def unseen_shift(goal: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
    """The direction (unit, goal image px: right, down) along which ``goal`` cannot fix a shift,
    or None: where the grey image's gradients over the disk (its structure tensor) carry under
    ``WEAK_SHIFT`` of the strongest direction's, as a top of stripes running out of view does
    along them. ECC's shift along it is noise; the fine phase corrects only across it."""
    g = grey(goal)
    gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    inside = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    x, y = gx[inside].astype(np.float64), gy[inside].astype(np.float64)
    values, vectors = np.linalg.eigh(np.array([[x @ x, x @ y], [x @ y, y @ y]]))
    if values[1] <= 0 or values[0] >= WEAK_SHIFT * values[1]:
        return None
    return vectors[:, 0]


def _warp(rotation_deg: float, centre: float, scale: float = 1.0) -> np.ndarray:
    """The warp turning the goal by ``rotation_deg`` about the image's centre (at ``scale``)."""
    a = math.radians(rotation_deg)
    c = centre * scale
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], np.float32)
    return np.hstack([rot, (np.array([c, c], np.float32) - rot @ np.array([c, c], np.float32))[:, None]])


def _rank(view: np.ndarray, goal: np.ndarray, mask: np.ndarray, starts_deg) -> list[float]:
    """The start turns, best first, by the grey images' correlation at a quarter of the resolution
    over the camera's disk: in polar coordinates a turn about the centre is a shift along the
    angle, so every whole-degree turn's correlation comes from one FFT (rings weighted by their
    radius, as their area grows)."""
    starts = list(starts_deg)
    if len(starts) == 1:
        return starts
    size = view.shape[1] // 4
    small_view, small_goal = (cv2.resize(x, (size, size), interpolation=cv2.INTER_AREA) for x in (view, goal))
    radius = math.sqrt(float(mask.sum()) / math.pi) / 4.0
    rings = max(4, int(radius))
    centre = ((size - 1) / 2.0, (size - 1) / 2.0)
    weights = np.arange(rings) + 0.5
    polar = []
    for image in (small_view, small_goal):
        p = cv2.warpPolar(image, (rings, POLAR_ANGLES), centre, radius, cv2.INTER_LINEAR | cv2.WARP_POLAR_LINEAR)
        polar.append(p - float((p @ weights).sum() / (weights.sum() * POLAR_ANGLES)))
    seen, goal_polar = polar
    # score[k] = sum over rings r of w_r * sum over angles a of seen[a, r] * goal[a - k, r]: the goal turned by k deg
    spectrum = np.fft.rfft(seen, axis=0) * np.conj(np.fft.rfft(goal_polar, axis=0))
    scores = np.fft.irfft(spectrum, n=POLAR_ANGLES, axis=0) @ weights
    return sorted(starts, key=lambda s: -scores[int(round(s)) % POLAR_ANGLES])


def _ecc(view: np.ndarray, goal: np.ndarray, mask: np.ndarray, warp: np.ndarray, iterations: int):
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, EPSILON)
    try:
        return cv2.findTransformECC(goal, view, warp.copy(), cv2.MOTION_EUCLIDEAN, criteria,
                                    mask.astype(np.uint8), 3)
    except cv2.error:            # it did not converge
        return None


def align(image: np.ndarray, goal: np.ndarray, mask: np.ndarray, starts_deg=(0.0,),
          middles=None) -> Alignment | None:
    """The turn and shift of ``image`` against ``goal`` (both RGB uint8 of one size) over
    ``mask`` (bool), from the best of ``starts_deg``; None when they do not align. The goal is
    turned by the start first and ECC finds the rest from no turn (OpenCV's Euclidean ECC meets
    NaN from a start near a half turn). Of many starts, ECC runs from the best-ranked one and
    from the best one at least ``FAR_DEG`` from it, and the better correlation wins: a top whose
    outline looks alike turned half a turn (a narrow box's) ranks that turn first as often as
    not, and ECC from there settles at a shift that is not the object's.

    ``middles``: where the object's middle lies in the view and in the goal (px right and down
    of the centre; ``centring.outline_centre``), or None. ECC then starts from the shift that
    puts the one on the other (at each start's turn), and the turns are ranked with the view so
    shifted: a view a third of a top's width off made ECC from no shift settle where another
    stripe of the goal met this one (a top of two stripes, 22 mm off, correlation 0.8)."""
    view, reference = grey(image), grey(goal)
    seen, held = ((0.0, 0.0), (0.0, 0.0)) if middles is None else middles
    ranked = _rank(_shifted(view, -seen[0], -seen[1]) if middles is not None else view, reference, mask, starts_deg)
    found, from_starts, tried = [], [], 0
    for start in ranked:
        if len(found) >= ECC_STARTS or tried >= MAX_TRIES:
            break
        if any(abs(((start - t + 180.0) % 360.0) - 180.0) < FAR_DEG for t in from_starts):
            continue
        tried += 1
        alignment = _align_from(view, reference, mask, start, _start_shift(start, seen, held))
        if alignment is not None:       # a start ECC failed from does not stand for its neighbours
            found.append(alignment)
            from_starts.append(start)
    return max(found, key=lambda a: a.score) if found else None


def _shifted(image: np.ndarray, du: float, dv: float) -> np.ndarray:
    """``image`` moved ``du`` px right and ``dv`` px down (the edges repeated)."""
    move = np.array([[1.0, 0.0, du], [0.0, 1.0, dv]], np.float32)
    return cv2.warpAffine(image, move, (image.shape[1], image.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def _nudged(warp: np.ndarray, turn_deg: float, centre: float) -> np.ndarray:
    """``warp`` turned a further ``turn_deg`` about the image's centre."""
    turn = np.vstack([_warp(turn_deg, centre), [0.0, 0.0, 1.0]]).astype(np.float32)
    return (np.vstack([warp, [0.0, 0.0, 1.0]]).astype(np.float32) @ turn)[:2]


def _start_shift(start_deg: float, seen, held) -> tuple[float, float]:
    """Where the goal's centre lies in the view when its object's middle (``held``) turned by
    ``start_deg`` about the centre meets the view's (``seen``)."""
    a = math.radians(start_deg)
    u = held[0] * math.cos(a) - held[1] * math.sin(a)
    v = held[0] * math.sin(a) + held[1] * math.cos(a)
    return seen[0] - u, seen[1] - v


def _align_from(view: np.ndarray, reference: np.ndarray, mask: np.ndarray, start: float,
                shift_px=(0.0, 0.0)) -> Alignment | None:
    """ECC at half resolution from the goal turned by ``start`` and moved ``shift_px``."""
    size = view.shape[1]
    centre = (size - 1) / 2.0
    turned = cv2.warpAffine(reference, _warp(start, centre), (size, size), flags=cv2.INTER_LINEAR)
    half = size // 2
    half_view, half_goal = (cv2.resize(x, (half, half), interpolation=cv2.INTER_AREA) for x in (view, turned))
    half_mask = cv2.resize(mask.astype(np.uint8), (half, half), interpolation=cv2.INTER_NEAREST).astype(bool)
    warp = _warp(0.0, (half - 1) / 2.0)
    warp[:, 2] += np.array(shift_px, np.float32) * (half / size)
    found = _ecc(half_view, half_goal, half_mask, warp, ITERATIONS)
    for nudge in RETRY_TURNS_DEG:
        if found is not None:
            break
        found = _ecc(half_view, half_goal, half_mask, _nudged(warp, nudge, (half - 1) / 2.0), ITERATIONS)
    if found is None or found[0] < MIN_SCORE:
        return None
    score, warp = found[0], found[1].copy()
    warp[:, 2] = warp[:, 2] * (size / half) + (size / half - 1) / 2 * (1 - warp[:, :2].sum(axis=1))   # pixel centres
    u, v = warp @ np.array([centre, centre, 1.0]) - centre      # the goal's centre: the start's turn keeps it
    rotation = start + math.degrees(math.atan2(warp[1, 0], warp[0, 0]))
    return Alignment(((rotation + 180.0) % 360.0) - 180.0, (float(u), float(v)), float(score))
