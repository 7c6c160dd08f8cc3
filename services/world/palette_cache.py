"""The scene's palette: fitted once from renders spread over the pose space, cached on disk.

Every process (actors, learner, evaluation) must label pixels alike, so the palette is keyed by
the scene's content (``scene_digest``: XML, the object's mesh and texture, where it stands) and the fit parameters, and written
atomically to the cache folder: ``$ACCH_SERVO_CACHE``, else ``$XDG_CACHE_HOME/acch-servo``,
else ``~/.cache/acch-servo``. Two processes that fit at once write the same file.
"""

from __future__ import annotations

import hashlib
import os
import uuid
from pathlib import Path

import numpy as np

from services.acch import Palette, PaletteError

from .light import DEFAULT_LIGHT
from .physics import KatanaPhysics, scene_digest

FIT_ELEVATIONS_DEG = tuple(range(0, 91, 15))
FIT_GRIPPER_ROLLS_DEG = tuple(range(0, 180, 30))
FIT_OBJECT_ROLLS_DEG = tuple(range(0, 360, 45))
FIT_SEED = 0


def _unique() -> str:
    return f"{os.getpid()}-{uuid.uuid4().hex[:12]}"


def cache_dir() -> Path:
    if os.environ.get("ACCH_SERVO_CACHE"):
        return Path(os.environ["ACCH_SERVO_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "acch-servo"


def palette_key(n_colors: int, physics: KatanaPhysics) -> str:
    spec = (f"{scene_digest(physics.object, physics.layout)}|{n_colors}|{physics.image_size}|{physics.camera_distance_m}|"
            f"{FIT_ELEVATIONS_DEG}|{FIT_GRIPPER_ROLLS_DEG}|{FIT_OBJECT_ROLLS_DEG}|{FIT_SEED}")
    return hashlib.sha256(spec.encode()).hexdigest()[:16]


def fit_scene_palette(physics: KatanaPhysics, n_colors: int) -> Palette:
    """k-means over noise-free renders of every (elevation, gripper roll, object roll) of the
    grid, under the scene's own light."""
    images = []
    light = physics.light
    physics.set_light(DEFAULT_LIGHT)
    for object_roll in FIT_OBJECT_ROLLS_DEG:
        physics.set_object_roll(object_roll)
        for elevation in FIT_ELEVATIONS_DEG:
            for roll in FIT_GRIPPER_ROLLS_DEG:
                physics.set_joints(physics.inverse_kinematics(elevation, roll))
                images.append(physics.render())
    physics.set_light(light)
    return Palette.fit(images, n_colors=n_colors, seed=FIT_SEED)


def scene_palette(physics: KatanaPhysics, n_colors: int = 20) -> tuple[Palette, Path]:
    """The cached palette for this scene (fitted and saved on first use) and its file."""
    path = cache_dir() / f"palette-{palette_key(n_colors, physics)}.npz"
    table_path = path.with_suffix(".labels.npy")
    palette = None
    if path.is_file():
        try:
            palette = Palette.load(path)
        except PaletteError:
            palette = None  # damaged cache: fit again and replace it
    if palette is None:
        palette = fit_scene_palette(physics, n_colors)
        path.parent.mkdir(parents=True, exist_ok=True)
        # a private temporary name, so concurrent fits never write the same temporary file (not
        # the pid alone: every container's first process is pid 1)
        tmp = path.with_name(f"{path.stem}.{_unique()}.npz")
        palette.save(tmp)
        os.replace(tmp, path)
        table_path.unlink(missing_ok=True)
        path.with_suffix(".constancy.npy").unlink(missing_ok=True)
    try:
        palette.install_label_table(np.load(table_path, allow_pickle=False))
    except (OSError, ValueError, PaletteError):
        _save(table_path, palette.label_table())
    return palette, path


def _save(path: Path, array: np.ndarray) -> None:
    """Write an array atomically under a private temporary name (see scene_palette)."""
    tmp = path.with_name(f"{path.stem}.{_unique()}.npy")
    np.save(tmp, array)
    os.replace(tmp, path)


def install_constancy_table(constancy, palette_path: Path) -> None:
    """The colour-constancy table of the palette in ``palette_path``, cached beside it (about
    0.4 s to build, which an actor would otherwise spend on its first episode)."""
    if constancy.method != "palette":
        return
    path = palette_path.with_suffix(".constancy.npy")
    try:
        constancy.install_table(np.load(path, allow_pickle=False))
    except (OSError, ValueError):
        _save(path, constancy.table)
