"""The milk pack's texture, generated deterministically (no image file to ship or fetch).

One atlas image holds the six faces of the pack; ``PACK_FACES`` gives each face's rectangle
in the atlas (u0, v0, u1, v1 as fractions, v growing downward in the image). Every face has
its own base colour and graphics, and the top carries a cap and a wedge near one end, so the
pack at object roll theta and theta + 180 deg looks different (the ACCH still cannot tell two
images apart that differ by a half turn; see services/acch/histogram.py).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

ATLAS_SIZE = 510              # a 3 x 2 grid of cells, 170 x 255 px
GUTTER = 12                   # px of replicated border around each face: texture filtering
                              # near a face's edge must not pull in a neighbouring face

_GRID = {"front": (0, 0), "back": (1, 0), "left": (2, 0),     # +x, -x, +y faces
         "right": (0, 1), "top": (1, 1), "bottom": (2, 1)}    # -y, +z, -z faces


BOX_FACE_NAMES = tuple(_GRID)


def _face_rect_px(face: str, atlas_px: int = ATLAS_SIZE) -> tuple[int, int, int, int]:
    col, row = _GRID[face]
    cell_w, cell_h, gutter = atlas_px // 3, atlas_px // 2, GUTTER * atlas_px // ATLAS_SIZE
    x0, y0 = col * cell_w, row * cell_h
    return x0 + gutter, y0 + gutter, x0 + cell_w - gutter, y0 + cell_h - gutter


def box_faces_uv(atlas_px: int = ATLAS_SIZE) -> dict[str, tuple[float, float, float, float]]:
    """face -> (u0, v0, u1, v1): the face's picture inside its cell, as fractions of the atlas
    (v growing downward in the image)."""
    return {face: (x0 / atlas_px, y0 / atlas_px, x1 / atlas_px, y1 / atlas_px)
            for face, (x0, y0, x1, y1) in ((f, _face_rect_px(f, atlas_px)) for f in _GRID)}


PACK_FACES = box_faces_uv()

# RGB colours, chosen far apart in chromaticity so the palette separates them
_COLOURS = {
    "milk_blue": (40, 90, 200), "white": (235, 235, 230), "red": (210, 40, 40),
    "yellow": (240, 200, 40), "green": (40, 150, 70), "orange": (235, 120, 30),
    "purple": (120, 50, 150), "black": (25, 25, 30), "sky": (120, 190, 235),
    "brown": (120, 70, 35), "pink": (230, 120, 170),
}


def _cell(faces: dict, face: str) -> np.ndarray:
    x0, y0, x1, y1 = _face_rect_px(face)
    faces[face] = np.zeros((y1 - y0, x1 - x0, 3), np.uint8)
    return faces[face]


def _fill(img, colour):
    img[...] = _COLOURS[colour]


def _side_face(img, base, stripe, mark, spots, seed):
    rng = np.random.default_rng(seed)
    h, w = img.shape[:2]
    _fill(img, base)
    cv2.rectangle(img, (0, int(0.62 * h)), (w, int(0.78 * h)), _COLOURS[stripe], -1)
    cv2.circle(img, (int(0.5 * w), int(0.35 * h)), int(0.22 * w), _COLOURS[mark], -1)
    for _ in range(spots):
        x, y = int(rng.uniform(0.1, 0.9) * w), int(rng.uniform(0.82, 0.97) * h)
        cv2.rectangle(img, (x - 8, y - 5), (x + 8, y + 5), _COLOURS["black"], -1)


@functools.lru_cache(maxsize=1)
def pack_atlas() -> np.ndarray:
    """(ATLAS_SIZE, ATLAS_SIZE, 3) uint8 RGB atlas of the six faces."""
    faces: dict[str, np.ndarray] = {}
    _side_face(_cell(faces, "front"), "milk_blue", "white", "yellow", 3, 1)
    _side_face(_cell(faces, "back"), "white", "red", "milk_blue", 5, 2)
    _side_face(_cell(faces, "left"), "green", "yellow", "white", 2, 3)
    _side_face(_cell(faces, "right"), "orange", "purple", "sky", 4, 4)
    top = _cell(faces, "top")
    th, tw = top.shape[:2]
    _fill(top, "sky")
    cv2.circle(top, (int(0.3 * tw), int(0.28 * th)), int(0.16 * tw), _COLOURS["red"], -1)
    wedge = np.array([[int(0.55 * tw), int(0.6 * th)], [int(0.95 * tw), int(0.95 * th)],
                      [int(0.55 * tw), int(0.95 * th)]], np.int32)
    cv2.fillPoly(top, [wedge], _COLOURS["purple"])
    cv2.rectangle(top, (int(0.08 * tw), int(0.62 * th)), (int(0.4 * tw), int(0.7 * th)),
                  _COLOURS["black"], -1)
    bottom = _cell(faces, "bottom")
    _fill(bottom, "brown")
    return box_atlas(faces)


def box_atlas(pictures: dict[str, np.ndarray], atlas_px: int = ATLAS_SIZE) -> np.ndarray:
    """(atlas_px, atlas_px, 3) uint8 RGB atlas of a box's six faces (``pictures``: face -> RGB
    image, resized to its cell), each face's border replicated into its gutter."""
    atlas = np.zeros((atlas_px, atlas_px, 3), np.uint8)
    gutter = GUTTER * atlas_px // ATLAS_SIZE
    for face in BOX_FACE_NAMES:
        x0, y0, x1, y1 = _face_rect_px(face, atlas_px)
        picture = pictures[face]
        if picture.shape[:2] != (y1 - y0, x1 - x0):
            picture = cv2.resize(picture, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        atlas[y0 - gutter:y1 + gutter, x0 - gutter:x1 + gutter] = cv2.copyMakeBorder(
            picture, gutter, gutter, gutter, gutter, cv2.BORDER_REPLICATE)
    return atlas


def png_bytes(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError("could not encode the texture as PNG")
    return buf.tobytes()
