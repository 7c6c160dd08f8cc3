"""Writes the example objects (run from the repository's root; the files are committed, so nobody
needs to): ``biscuit-box/`` (a box by its size and six face images), ``flask/`` (a textured OBJ: a
flask whose footprint is a D, one flat label side, in mm), ``tea-caddy/`` (a squat box of square
footprint with six faces drawn: leaves, stripes, a label), two that ``acch-servo check-object
--task paper`` fails, each for its own reason, and the precise task learns (its fine phase aligns
their outlines): ``plain-box/`` (one colour all over: nothing to tell rolls apart) and
``blank-top/`` (textured sides under a plain top: the top view looks alike at every roll), and one
neither task can learn, ``plain-cube/`` (a square box of one colour declared with a half-turn
grasp: nothing in its views tells a quarter turn apart)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from services.world.meshes import prism_mesh  # noqa: E402

HERE = Path(__file__).resolve().parent


def biscuit_box() -> None:
    folder = HERE / "biscuit-box"
    folder.mkdir(exist_ok=True)
    rng = np.random.default_rng(7)
    colours = {"front": (30, 60, 160), "back": (200, 40, 40), "left": (240, 190, 40), "right": (40, 140, 70),
               "top": (235, 120, 30), "bottom": (120, 70, 35)}
    for face, colour in colours.items():
        img = np.zeros((240, 320, 3), np.uint8)
        img[...] = colour[::-1]                      # OpenCV writes BGR
        for _ in range(12):
            x, y = int(rng.uniform(20, 300)), int(rng.uniform(20, 220))
            cv2.circle(img, (x, y), int(rng.uniform(8, 30)), tuple(int(v) for v in rng.integers(0, 255, 3)), -1)
        cv2.rectangle(img, (0, 0), (320, 40), (245, 245, 245), -1)     # a white band along one edge
        cv2.imwrite(str(folder / f"{face}.png"), img)
    (folder / "object.json").write_text(json.dumps({
        "name": "biscuit-box", "box_m": [0.12, 0.07, 0.16], "grasp_axis": [0, 1, 0], "symmetry_deg": 180,
        "faces": {face: f"{face}.png" for face in colours},
        "description": "a box given by its size and six face images"}, indent=2) + "\n")


def flask() -> None:
    folder = HERE / "flask"
    folder.mkdir(exist_ok=True)
    # a D: a half ellipse towards -y, the flat label side facing +y; in mm
    outline = [(45 * math.cos(a), -30 * math.sin(a)) for a in np.linspace(0, math.pi, 25)]
    outline += [(-45 + 90 * t, 10.0) for t in np.linspace(0.1, 0.9, 5)]
    mesh = prism_mesh(np.array(outline) - [0, -10], 70.0, "a flask with a flat label side, in mm")
    (folder / "flask.obj").write_text(mesh)
    atlas = np.zeros((512, 512, 3), np.uint8)
    atlas[...] = (90, 160, 60)
    cv2.circle(atlas, (128, 128), 60, (40, 40, 200), -1)           # the lid's cap, off its middle
    cv2.rectangle(atlas, (30, 40), (226, 70), (240, 240, 240), -1)
    atlas[256:, :] = (200, 120, 60)           # blue (OpenCV writes BGR)
    cv2.rectangle(atlas, (300, 300), (500, 470), (245, 245, 245), -1)   # the label on the side
    cv2.imwrite(str(folder / "flask.png"), atlas)
    (folder / "object.json").write_text(json.dumps({
        "name": "flask", "mesh": "flask.obj", "texture": "flask.png", "size_m": [0.09, 0.04, 0.14],
        "grasp_axis": [0, 1, 0], "symmetry_deg": 180,
        "description": "a flask with a flat label side: a textured OBJ in mm"}, indent=2) + "\n")


def _box(name: str, box_m, faces: dict, description: str) -> None:
    folder = HERE / name
    folder.mkdir(exist_ok=True)
    for face, img in faces.items():
        cv2.imwrite(str(folder / f"{face}.png"), img)
    (folder / "object.json").write_text(json.dumps({
        "name": name, "box_m": list(box_m), "grasp_axis": [0, 1, 0], "symmetry_deg": 180,
        "faces": {face: f"{face}.png" for face in faces}, "description": description}, indent=2) + "\n")


def _drawn_face(rng, background, kind: str) -> np.ndarray:
    """A face of a tea caddy: a background, and leaves, stripes or a label (BGR)."""
    img = np.zeros((256, 256, 3), np.uint8)
    img[...] = background[::-1]
    if kind == "leaves":
        for _ in range(9):
            centre = (int(rng.uniform(30, 226)), int(rng.uniform(30, 226)))
            axes = (int(rng.uniform(18, 40)), int(rng.uniform(7, 14)))
            cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, (40, 130, 30), -1)
            cv2.ellipse(img, centre, (axes[0], 1), 0, 0, 360, (20, 70, 10), 1)
    elif kind == "stripes":
        for k, x in enumerate(range(0, 256, 32)):
            cv2.rectangle(img, (x, 0), (x + 14, 256), (30, 30, 160) if k % 2 else (220, 210, 200), -1)
    else:
        cv2.rectangle(img, (30, 80), (226, 176), (235, 240, 245), -1)
        cv2.putText(img, "TEA", (62, 150), cv2.FONT_HERSHEY_SIMPLEX, 2.0, (20, 20, 120), 5, cv2.LINE_AA)
        cv2.circle(img, (200, 40), 22, (0, 180, 230), -1)
    return img


def tea_caddy() -> None:
    rng = np.random.default_rng(11)
    faces = {"front": ((190, 40, 40), "label"), "back": ((40, 90, 160), "leaves"), "left": ((230, 200, 60), "stripes"),
             "right": ((60, 150, 90), "leaves"), "top": ((120, 60, 140), "label"), "bottom": ((90, 60, 40), "stripes")}
    _box("tea-caddy", (0.085, 0.085, 0.12), {face: _drawn_face(rng, colour, kind) for face, (colour, kind) in faces.items()},
         "a squat tea caddy of square footprint, six faces drawn")


def plain_box() -> None:
    plain = np.full((64, 64, 3), (150, 170, 180), np.uint8)
    _box("plain-box", (0.10, 0.07, 0.16), {face: plain for face in ("front", "back", "left", "right", "top", "bottom")},
         "a box of one colour all over (check-object --task paper fails it: nothing to tell rolls apart)")


def blank_top() -> None:
    rng = np.random.default_rng(5)
    sides = {face: _drawn_face(rng, colour, kind) for face, colour, kind in (
        ("front", (190, 40, 40), "label"), ("back", (40, 90, 160), "leaves"), ("left", (230, 200, 60), "stripes"),
        ("right", (60, 150, 90), "leaves"), ("bottom", (90, 60, 40), "stripes"))}
    sides["top"] = np.full((64, 64, 3), (200, 200, 200), np.uint8)
    _box("blank-top", (0.10, 0.07, 0.16), sides,
         "textured sides under a plain top (check-object --task paper fails it: the top looks alike at every roll)")


def plain_cube() -> None:
    plain = np.full((64, 64, 3), (60, 120, 200), np.uint8)
    _box("plain-cube", (0.08, 0.08, 0.12), {face: plain for face in ("front", "back", "left", "right", "top", "bottom")},
         "a square box of one colour, its grasp declared by half turns: nothing in its views tells a quarter turn "
         "apart (check-object fails it for either task)")


if __name__ == "__main__":
    biscuit_box()
    flask()
    tea_caddy()
    plain_box()
    blank_top()
    plain_cube()
