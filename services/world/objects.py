"""The object on the turntable: a built-in one or a user's own (``--object NAME|FOLDER``).

An object is a textured mesh (metres, z up, centred on its bounding box), a grasp axis and the
symmetry of its grasp. The grasp axis is the horizontal direction, in the object's own frame,
along which the parallel gripper's fingers close; the goal is the gripper roll that lines the
fingers up with it (``grasp_offset_deg`` from the object roll), modulo ``symmetry_deg``: 180
for a box (the fingers close alike from either side), 90 for a square footprint (either pair of
faces), 60 for a hexagonal tin (any pair of flats). The ACCH cannot tell a half turn apart
either (``services/acch/histogram.py``), so a symmetry must divide 180.

A user's object is a folder with ``object.json``::

    {"name": "my-tin", "mesh": "tin.obj", "texture": "tin.png",
     "size_m": [0.08, 0.08, 0.12], "grasp_axis": [0, 1, 0], "symmetry_deg": 180}

(``"up": "y"`` for a mesh exported y-up), or a box given by its size and six face images::

    {"name": "my-box", "box_m": [0.09, 0.06, 0.18], "grasp_axis": [0, 1, 0],
     "faces": {"front": "front.png", "back": "back.png", "left": "left.png",
               "right": "right.png", "top": "top.png", "bottom": "bottom.png"}}

Every problem with a folder is one sentence naming the file and the fix (``ObjectError``).
The built-in objects are in ``builtin_objects.py``; where the object stands and how far the
camera looks from is ``cell.py``'s.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from services.errors import UsageError

from .meshes import box_mesh
from .texture import BOX_FACE_NAMES, box_atlas, box_faces_uv, png_bytes

SYMMETRIES_DEG = (10, 15, 20, 30, 45, 60, 90, 180)   # the divisors of 180 that are whole roll steps
SIZE_RANGE_M = (0.01, 0.5)
MAX_TEXTURE_PX = 4096


class ObjectError(UsageError):
    """An object folder that cannot be used; the message names the file and the fix."""


@dataclass(frozen=True)
class SceneObject:
    """What the scene needs of an object. ``mesh``: OBJ text in metres, centred on its bounding
    box, z up; ``texture``: PNG bytes; ``grasp_axis``: a horizontal unit vector."""
    name: str
    mesh: str = field(repr=False)
    texture: bytes = field(repr=False)
    grasp_axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    symmetry_deg: float = 180.0
    source: str = "built-in"       # or the folder it was read from
    description: str = ""
    # (goal tolerance deg, tone read trusted, codebook harmonic) as the env derives them
    # (AcchServoEnv.derived_tolerance, tone_trusted, state_harmonic), measured once under the
    # default view for a built-in; None: derived when used
    calibration: tuple[float, bool, int] | None = None

    @functools.cached_property
    def vertices(self) -> np.ndarray:
        return np.array([[float(v) for v in line.split()[1:4]] for line in self.mesh.splitlines()
                         if line.startswith("v ")])

    @property
    def size_m(self) -> tuple[float, float, float]:
        extent = self.vertices.max(axis=0) - self.vertices.min(axis=0)
        return tuple(round(float(v), 6) for v in extent)

    @property
    def half_height_m(self) -> float:
        return self.size_m[2] / 2

    @property
    def top_radius_m(self) -> float:
        """The farthest a point of the object is from its vertical axis."""
        return float(np.hypot(self.vertices[:, 0], self.vertices[:, 1]).max())

    @property
    def bounding_radius_m(self) -> float:
        return float(np.linalg.norm(self.vertices, axis=1).max())

    @property
    def grasp_offset_deg(self) -> float:
        """The goal's gripper roll minus the object roll: 0 when the fingers close along the
        object's y axis (the milk pack's), in [0, symmetry)."""
        gx, gy, _ = self.grasp_axis
        return round((math.degrees(math.atan2(gy, gx)) - 90.0) % self.symmetry_deg, 6)

    @functools.cached_property
    def digest(self) -> str:
        """Content hash of everything that makes the object what it is (the name aside)."""
        h = hashlib.sha256()
        h.update(self.mesh.encode())
        h.update(self.texture)
        h.update(json.dumps([list(self.grasp_axis), self.symmetry_deg]).encode())
        return h.hexdigest()[:16]

    def describe(self) -> str:
        x, y, z = (v * 100 for v in self.size_m)
        return (f"{self.name} ({x:.1f} x {y:.1f} x {z:.1f} cm, grasp symmetry {self.symmetry_deg:g} deg"
                f"{'' if self.source == 'built-in' else ', from ' + self.source})")


# -- a user's folder -------------------------------------------------------------------------
def _number_list(value, n: int, what: str, where: Path) -> list[float]:
    if not (isinstance(value, list) and len(value) == n and
            all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        raise ObjectError(f"{where}: {what} must be a list of {n} numbers, got {value!r}")
    return [float(v) for v in value]


def load(path: Path) -> SceneObject:
    """The object described by ``path`` (an ``object.json``); ObjectError for anything wrong."""
    path = Path(path)
    if not path.is_file():
        raise ObjectError(f"{path}: no such file; an object folder holds object.json (its name, mesh, texture, "
                          f"size_m and grasp_axis: README, bring your own object)")
    try:
        spec = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ObjectError(f"{path}: cannot be read as JSON ({str(exc).splitlines()[0]}); fix the file") from None
    if not isinstance(spec, dict):
        raise ObjectError(f"{path}: must hold a JSON object with name, mesh, texture, size_m and grasp_axis")
    known = {"name", "mesh", "texture", "size_m", "up", "box_m", "faces", "grasp_axis", "symmetry_deg",
             "description"}
    unknown = sorted(set(spec) - known)
    if unknown:
        raise ObjectError(f"{path}: unknown field(s) {', '.join(unknown)}; the fields are {', '.join(sorted(known))}")
    name = spec.get("name", path.parent.name)
    if not (isinstance(name, str) and name.strip() and len(name) <= 64):
        raise ObjectError(f"{path}: name must be a short text, got {name!r}")
    axis = _grasp_axis(spec.get("grasp_axis"), path)
    symmetry = spec.get("symmetry_deg", 180)
    if symmetry not in SYMMETRIES_DEG or isinstance(symmetry, bool):
        raise ObjectError(f"{path}: symmetry_deg must be one of {', '.join(map(str, SYMMETRIES_DEG))} (the grasp's "
                          f"symmetry, dividing the ACCH's half turn into whole roll steps), got {symmetry!r}")
    if ("box_m" in spec) == ("mesh" in spec):
        raise ObjectError(f"{path}: give either mesh, texture and size_m (a textured OBJ) or box_m and faces "
                          f"(a box and its six face images), not {'both' if 'mesh' in spec else 'neither'}")
    folder = path.parent
    if "box_m" in spec:
        mesh, texture = _box_from_faces(spec, folder, path)
    else:
        mesh, texture = _mesh_from_obj(spec, folder, path)
    return SceneObject(name=name.strip(), mesh=mesh, texture=texture, grasp_axis=axis, symmetry_deg=float(symmetry),
                       source=str(folder), description=str(spec.get("description", "")))


def _grasp_axis(value, where: Path) -> tuple[float, float, float]:
    if value is None:
        raise ObjectError(f"{where}: grasp_axis is missing; give the horizontal unit vector the gripper's fingers "
                          f"close along, in the object's frame, e.g. [0, 1, 0]")
    axis = _number_list(value, 3, "grasp_axis", where)
    length = math.sqrt(sum(v * v for v in axis))
    if abs(length - 1.0) > 1e-3:
        hint = (f"; e.g. [{axis[0] / length:.4g}, {axis[1] / length:.4g}, {axis[2] / length:.4g}]"
                if length > 0 else "")
        raise ObjectError(f"{where}: grasp_axis {value} is not a unit vector (its length is {length:.4g}){hint}")
    if abs(axis[2]) > 1e-3:
        raise ObjectError(f"{where}: grasp_axis {value} must be horizontal (its z 0): the gripper comes from above "
                          f"and closes across the object")
    return axis[0], axis[1], 0.0


def _size(value, what: str, where: Path) -> np.ndarray:
    size = np.array(_number_list(value, 3, what, where))
    low, high = SIZE_RANGE_M
    if not ((size >= low) & (size <= high)).all():
        raise ObjectError(f"{where}: {what} {value} must be three extents x, y, z in metres, each "
                          f"{low:g}..{high:g} (a size in mm? divide by 1000)")
    return size


def _image(folder: Path, name, what: str, where: Path) -> np.ndarray:
    if not isinstance(name, str) or not name:
        raise ObjectError(f"{where}: {what} must name an image file in {folder}, got {name!r}")
    file = folder / name
    if not file.is_file():
        raise ObjectError(f"{file}: no such file ({what} in {where.name}); put the image there or fix its name")
    bgr = cv2.imread(str(file), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ObjectError(f"{file}: cannot be read as an image; save it as PNG")
    h, w = bgr.shape[:2]
    if min(h, w) < 8 or max(h, w) > MAX_TEXTURE_PX:
        raise ObjectError(f"{file}: {w}x{h} px; a texture must be 8..{MAX_TEXTURE_PX} px on each side")
    return np.ascontiguousarray(bgr[..., ::-1])


def _box_from_faces(spec: dict, folder: Path, where: Path) -> tuple[str, bytes]:
    size = _size(spec.get("box_m"), "box_m", where)
    faces = spec.get("faces")
    if not isinstance(faces, dict) or sorted(faces) != sorted(BOX_FACE_NAMES):
        raise ObjectError(f"{where}: faces must map each of {', '.join(BOX_FACE_NAMES)} to an image file "
                          f"(front +x, back -x, left +y, right -y; sides upright, top seen from above with +x "
                          f"right), got {faces!r}")
    if "texture" in spec or "size_m" in spec or "up" in spec:
        raise ObjectError(f"{where}: a box takes box_m and faces; texture, size_m and up are for a mesh")
    pictures = {face: _image(folder, faces[face], f"face {face}", where) for face in BOX_FACE_NAMES}
    atlas_px = 1020
    mesh = box_mesh(size / 2, box_faces_uv(atlas_px), f"acch-servo object {spec.get('name', '')}: a box")
    return mesh, png_bytes(box_atlas(pictures, atlas_px))


def _mesh_from_obj(spec: dict, folder: Path, where: Path) -> tuple[str, bytes]:
    mesh_name = spec.get("mesh")
    if not isinstance(mesh_name, str) or not mesh_name.lower().endswith(".obj"):
        raise ObjectError(f"{where}: mesh must name a Wavefront OBJ file (.obj) in {folder}, got {mesh_name!r}")
    if "texture" not in spec:
        raise ObjectError(f"{where}: texture is missing; name the PNG the mesh's texture coordinates refer to")
    if "size_m" not in spec:
        raise ObjectError(f"{where}: size_m is missing; give the object's extents x, y, z in metres "
                          f"(the mesh is scaled to them)")
    texture = _image(folder, spec["texture"], "texture", where)
    size = _size(spec["size_m"], "size_m", where)
    up = spec.get("up", "z")
    if up not in ("z", "y"):
        raise ObjectError(f"{where}: up must be \"z\" or \"y\" (the mesh's vertical axis), got {up!r}")
    file = folder / mesh_name
    if not file.is_file():
        raise ObjectError(f"{file}: no such file (the mesh in {where.name}); put the OBJ there or fix its name")
    try:
        text = file.read_text(errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise ObjectError(f"{file}: cannot be read as a text OBJ file ({exc.__class__.__name__}); export it as "
                          f"Wavefront OBJ") from None
    return normalise_obj(text, file, size, up), png_bytes(texture)


def normalise_obj(text: str, file: Path, size: np.ndarray, up: str = "z") -> str:
    """An OBJ's triangles with their texture coordinates, turned z up, centred on the bounding
    box and scaled to ``size`` (metres); ObjectError naming the line for what cannot be used."""
    vs, vts, faces = _parse_obj(text, file)
    points = np.array(vs, float)
    if not np.isfinite(points).all() or not np.isfinite(np.array(vts)).all():
        raise ObjectError(f"{file}: holds a coordinate that is not a finite number; export the mesh again")
    if up == "y":
        points = np.stack([points[:, 0], -points[:, 2], points[:, 1]], axis=1)
    lo, hi = points.min(axis=0), points.max(axis=0)
    extent = hi - lo
    if (extent <= 0).any():
        raise ObjectError(f"{file}: is flat (extent {extent.tolist()} in its own units); an object needs volume")
    scale = size / extent
    if scale.max() / scale.min() > 1.05:
        raise ObjectError(f"{file}: its proportions x:y:z are {_ratio(extent)} but size_m says {_ratio(size)}; "
                          f"give size_m in the mesh's x, y, z order (up: \"y\" for a mesh exported y-up)")
    points = (points - (lo + hi) / 2) * float(np.exp(np.log(scale).mean()))
    out = [f"# acch-servo object from {file.name}, centred, metres, z up"]
    out += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in points]
    out += [f"vt {u:.6f} {v:.6f}" for u, v in vts]
    out += ["f " + " ".join(f"{v}/{t}" for v, t in face) for face in faces]
    return "\n".join(out) + "\n"


def _parse_obj(text: str, file: Path) -> tuple[list, list, list]:
    """(vertices, texture coordinates, triangles of (vertex, texture coordinate) 1-based index
    pairs) of an OBJ's text; ObjectError naming the line for anything it cannot use."""
    vs, vts, faces = [], [], []
    for number, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        try:
            if parts[0] == "v":
                vs.append([float(v) for v in parts[1:4]])
                if len(vs[-1]) != 3:
                    raise ValueError
            elif parts[0] == "vt":
                vts.append([float(v) for v in parts[1:3]])
                if len(vts[-1]) != 2:
                    raise ValueError
            elif parts[0] == "f":
                faces += _triangles(parts[1:], len(vs), len(vts), file, number)
        except ValueError:
            raise ObjectError(f"{file}: line {number} ({line.strip()[:40]!r}) is not a valid OBJ line; "
                              f"export the mesh as Wavefront OBJ") from None
    if not faces:
        raise ObjectError(f"{file}: holds no faces; export the mesh with its faces (f v/vt ...)")
    if not vts:
        raise ObjectError(f"{file}: has no texture coordinates (vt); export the mesh with its UVs")
    for face in faces:
        for v, t in face:
            if not (1 <= v <= len(vs) and 1 <= t <= len(vts)):
                raise ObjectError(f"{file}: a face refers to vertex {v} or texture coordinate {t}, which the "
                                  f"file does not have; export the mesh again")
    return vs, vts, faces


def _triangles(corners_text: list[str], n_vs: int, n_vts: int, file: Path, number: int) -> list:
    """One ``f`` line's polygon as a fan of triangles (negative indices counted from the end);
    ValueError for a malformed corner, ObjectError for one without texture coordinates."""
    corners = []
    for corner in corners_text:
        fields = corner.split("/")
        if len(fields) < 2 or not fields[1]:
            raise ObjectError(f"{file}: line {number}: a face without texture coordinates "
                              f"({corner!r}, not v/vt); export the mesh with its UVs")
        v, t = int(fields[0]), int(fields[1])
        corners.append((v if v > 0 else n_vs + v + 1, t if t > 0 else n_vts + t + 1))
    if len(corners) < 3:
        raise ValueError
    return [(corners[0], corners[k], corners[k + 1]) for k in range(1, len(corners) - 1)]


def _ratio(extent) -> str:
    extent = np.asarray(extent, float)
    return ":".join(f"{v / extent.min():.2f}" for v in extent)
