"""Writes the two example objects of the README (run from the repository's root; the files are
committed, so nobody needs to): ``biscuit-box/`` (a box by its size and six face images) and
``flask/`` (a textured OBJ: a flask whose footprint is a D, one flat label side, in mm)."""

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


if __name__ == "__main__":
    biscuit_box()
    flask()
