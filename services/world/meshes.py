"""Textured meshes as Wavefront OBJ text (metres, z up, centred on the bounding box): a box with
one atlas rectangle per face, and a vertical prism over a convex outline (lid, base, side strip)."""

from __future__ import annotations

import numpy as np


def box_mesh(half_size, faces_uv: dict, comment: str) -> str:
    """A box as a textured mesh: 4 vertices per face, each face its atlas rectangle
    (``faces_uv``: face -> u0, v0, u1, v1, v growing downward in the image)."""
    hx, hy, hz = half_size
    # face -> corners (counter-clockwise seen from outside), in the order image
    # bottom-left, bottom-right, top-right, top-left of its atlas cell
    corners = {
        "front": [(hx, -hy, -hz), (hx, hy, -hz), (hx, hy, hz), (hx, -hy, hz)],
        "back": [(-hx, hy, -hz), (-hx, -hy, -hz), (-hx, -hy, hz), (-hx, hy, hz)],
        "left": [(hx, hy, -hz), (-hx, hy, -hz), (-hx, hy, hz), (hx, hy, hz)],
        "right": [(-hx, -hy, -hz), (hx, -hy, -hz), (hx, -hy, hz), (-hx, -hy, hz)],
        "top": [(-hx, -hy, hz), (hx, -hy, hz), (hx, hy, hz), (-hx, hy, hz)],
        "bottom": [(-hx, hy, -hz), (hx, hy, -hz), (hx, -hy, -hz), (-hx, -hy, -hz)],
    }
    lines = [f"# {comment}"]
    faces = []
    for n, (face, quad) in enumerate(corners.items()):
        u0, v0, u1, v1 = faces_uv[face]
        # OBJ texture v runs upward from the image's bottom row
        uv = [(u0, 1 - v1), (u1, 1 - v1), (u1, 1 - v0), (u0, 1 - v0)]
        for (x, y, z), (u, v) in zip(quad, uv):
            lines.append(f"v {x:.6f} {y:.6f} {z:.6f}")
            lines.append(f"vt {u:.6f} {v:.6f}")
        a = 4 * n + 1
        faces += [f"f {a}/{a} {a + 1}/{a + 1} {a + 2}/{a + 2}",
                  f"f {a}/{a} {a + 2}/{a + 2} {a + 3}/{a + 3}"]
    return "\n".join(lines + faces) + "\n"


# the prism atlas: lid, base and the side's strip (u0, v0, u1, v1, v growing downward)
PRISM_ATLAS_PX = 512
_G = 8 / PRISM_ATLAS_PX
PRISM_REGIONS = {"top": (_G, _G, 0.5 - _G, 0.5 - _G), "bottom": (0.5 + _G, _G, 1 - _G, 0.5 - _G),
                 "side": (_G, 0.5 + _G, 1 - _G, 1 - _G)}


def prism_mesh(outline: np.ndarray, half_height: float, comment: str) -> str:
    """A vertical prism over a convex ``outline`` (N x 2 around the origin, either way round): its lid and base mapped flat onto their atlas squares (the outline's
    bounding box filling them), its side wrapped once round the side strip."""
    outline = np.asarray(outline, float)
    x, y = outline[:, 0], outline[:, 1]
    if np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) < 0:    # clockwise: turn it round
        outline = outline[::-1]
    lo, hi = outline.min(axis=0), outline.max(axis=0)
    lines, faces = [f"# {comment}"], []

    def vertex(x, y, z, u, v):      # its OBJ index (1-based; each vertex has its own vt)
        lines.append(f"v {x:.6f} {y:.6f} {z:.6f}")
        lines.append(f"vt {u:.6f} {1 - v:.6f}")
        return (len(lines) - 1) // 2

    for cap, z in (("top", half_height), ("bottom", -half_height)):
        u0, v0, u1, v1 = PRISM_REGIONS[cap]

        def uv(x, y, u0=u0, v0=v0, u1=u1, v1=v1, cap=cap):
            fx = (x - lo[0]) / (hi[0] - lo[0])
            fy = (y - lo[1]) / (hi[1] - lo[1])
            # the lid seen from above (+x right, +y up); the base seen from below (mirrored)
            return u0 + (fx if cap == "top" else 1 - fx) * (u1 - u0), v0 + (1 - fy) * (v1 - v0)

        centre = vertex(0.0, 0.0, z, *uv(0.0, 0.0))
        ring = [vertex(x, y, z, *uv(x, y)) for x, y in outline]
        for i in range(len(ring)):
            a, b = ring[i], ring[(i + 1) % len(ring)]
            faces.append(f"f {centre}/{centre} {a}/{a} {b}/{b}" if cap == "top" else
                         f"f {centre}/{centre} {b}/{b} {a}/{a}")
    u0, v0, u1, v1 = PRISM_REGIONS["side"]
    edges = np.linalg.norm(np.roll(outline, -1, axis=0) - outline, axis=1)
    along = np.concatenate([[0.0], np.cumsum(edges)]) / edges.sum()
    for i in range(len(outline)):
        (xa, ya), (xb, yb) = outline[i], outline[(i + 1) % len(outline)]
        ua, ub = u0 + along[i] * (u1 - u0), u0 + along[i + 1] * (u1 - u0)
        quad = [vertex(xa, ya, -half_height, ua, v1), vertex(xb, yb, -half_height, ub, v1),
                vertex(xb, yb, half_height, ub, v0), vertex(xa, ya, half_height, ua, v0)]
        faces += [f"f {quad[0]}/{quad[0]} {quad[1]}/{quad[1]} {quad[2]}/{quad[2]}",
                  f"f {quad[0]}/{quad[0]} {quad[2]}/{quad[2]} {quad[3]}/{quad[3]}"]
    return "\n".join(lines + faces) + "\n"
