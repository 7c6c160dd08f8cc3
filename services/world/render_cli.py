"""``acch-servo render``: the gripper camera's view of one pose, as a PNG."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from services.errors import UsageError

from .camera import add_arguments as camera_flags


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--object", default=None, metavar="NAME|FOLDER",
                        help="the object on the turntable: a built-in one or a folder holding object.json "
                             "(default milk-pack)")
    parser.add_argument("--object-roll", type=float, default=0.0, metavar="DEG",
                        help="the object's roll on the turntable (deg, default 0)")
    parser.add_argument("--elevation", type=float, default=0.0, metavar="DEG",
                        help="gripper elevation, 0 (level) .. 90 (above), default 0")
    parser.add_argument("--roll", type=float, default=0.0, metavar="DEG", help="gripper roll (deg)")
    parser.add_argument("--light", default="1,1,1", metavar="R,G,B",
                        help="multipliers of the scene light's red, green, blue (default 1,1,1; "
                             "e.g. 1.1,0.85,0.6 for a warm cast)")
    parser.add_argument("--out", type=Path, default=Path("view.png"), help="PNG to write (default view.png)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the camera's noise (default 0)")
    camera_flags(parser)


def run(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from .camera import apply, describe, from_args
    from .light import parse_light
    from .physics import KatanaPhysics, checked_object

    for name in ("object_roll", "elevation", "roll"):
        if not math.isfinite(getattr(args, name)):
            raise UsageError(f"--{name.replace('_', '-')} must be a finite number of degrees")
    if not 0.0 <= args.elevation <= 90.0:
        raise UsageError(f"--elevation must lie in 0..90 deg, got {args.elevation:g}")
    if not args.out.parent.is_dir():
        raise UsageError(f"folder {args.out.parent} does not exist")
    light = parse_light(args.light)
    camera, placement = from_args(args)
    physics = KatanaPhysics(object=checked_object(args.object))
    try:
        physics.set_light(light)
        physics.set_mount(camera.mount_tilt_deg, camera.mount_offset_mm)
        physics.set_placement(placement)
        physics.set_object_roll(args.object_roll)
        physics.set_joints(physics.inverse_kinematics(args.elevation, args.roll))
        rgb = apply(physics.render(), camera, np.random.default_rng(args.seed))
    finally:
        physics.close()
    if not cv2.imwrite(str(args.out), rgb[..., ::-1]):
        raise UsageError(f"could not write {args.out}")
    print(f"wrote {args.out} ({rgb.shape[1]}x{rgb.shape[0]}): {physics.object.name}, object roll {args.object_roll:g}, "
          f"elevation {args.elevation:g}, roll {args.roll:g} deg, light {','.join(f'{v:g}' for v in light)}, "
          f"camera {describe(camera, placement)}")
    return 0
