"""ACCH speed on one core: ours vs the plain-loop reference vs scikit-image graycomatrix.

    python bench/acch.py [--reps 200]

Prints one line: median ms per 200x200 label image (20 colours, 10 angle bins, default
radius) for a scene-like label image (the camera image of the simulated scene when MuJoCo
can render here, otherwise a synthetic picture of rotated rectangles) and for uniformly random
labels, which defeat the kernel's uniform-window shortcut. graycomatrix gets the same offsets,
one call each (the fastest way to give it an arbitrary offset set).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.acch import DEFAULT_RADIUS, Palette, acch, acch_reference  # noqa: E402
from services.acch.histogram import half_offsets  # noqa: E402
from timing import median_ms, pin_one_core  # noqa: E402  (bench/timing.py)


def scene_labels() -> tuple[str, np.ndarray]:
    """A camera image of the simulated scene (elevation 45, gripper roll 20, object roll 30),
    labelled with the scene palette; a synthetic picture where MuJoCo cannot render."""
    try:
        from services.env.acch_servo import AcchServoEnv

        env = AcchServoEnv()
        env.physics.set_object_roll(30.0)
        env.physics.set_joints(env.physics.inverse_kinematics(45.0, 20.0))
        labels = env.palette.labels(env.physics.render())
        env.close()
        return "render", labels
    except Exception as exc:  # noqa: BLE001 - report and fall back
        print(f"(no render: {exc}; using a synthetic picture)", file=sys.stderr)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_acch import synthetic_rgb

    rgb = synthetic_rgb(0)
    return "synthetic", Palette.fit([rgb], n_colors=20, seed=0).labels(rgb)


def graycomatrix_same_offsets(labels: np.ndarray, radius: float):
    from skimage.feature import graycomatrix

    dys, dxs, _ = half_offsets(radius, 10)
    params = [(math.hypot(dy, dx), math.atan2(dy, dx)) for dy, dx in zip(dys, dxs)]

    def run():
        return [graycomatrix(labels, [d], [a], levels=20) for d, a in params]
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=200)
    args = parser.parse_args()
    pin_one_core()
    cv2.setNumThreads(1)
    kind, labels = scene_labels()
    rand = np.random.default_rng(0).integers(0, 20, labels.shape).astype(np.uint8)
    assert np.array_equal(acch(labels), acch_reference(labels)), "acch disagrees with the reference"
    radius = DEFAULT_RADIUS
    ours = median_ms(lambda: acch(labels), args.reps)
    ours_rand = median_ms(lambda: acch(rand), args.reps)
    ref = median_ms(lambda: acch_reference(labels), 3)
    glcm = median_ms(graycomatrix_same_offsets(labels, radius), max(10, args.reps // 10))
    glcm_rand = median_ms(graycomatrix_same_offsets(rand, radius), max(10, args.reps // 10))
    n_off = len(half_offsets(radius, 10)[0])
    print(f"acch 200x200 20c 10b r={radius:g} ({n_off} offsets, 1 core): "
          f"{kind} labels acch {ours:.3f} ms, reference {ref:.0f} ms, graycomatrix {glcm:.3f} ms "
          f"({glcm / ours:.1f}x ours); random labels acch {ours_rand:.3f} ms, "
          f"graycomatrix {glcm_rand:.3f} ms ({glcm_rand / ours_rand:.1f}x ours)")


if __name__ == "__main__":
    main()
