"""A real camera and a real placement: a controller under each condition a real cell adds.

    python bench/reality.py --checkpoint CKPT [--checkpoint CKPT2 ...] [--label NAME ...]
                            [--rolls 0:360:1] [--workers 2] [--out runs/reality]

For each condition (each at two levels: sensor noise, shot noise, defocus and motion blur,
JPEG, gamma both ways, exposure, white balance, vignetting, a tilted and a shifted mount, the
pack off its place; and all of them together at half the higher level) and each checkpoint,
``acch-servo eval`` over the rolls with that camera (services/world/camera.py), and with the
image smoothing and tone correction its states were labelled with (eval finds them:
``run_eval.checkpoint_view``). One line per condition, the checkpoints side by side (mean / p95 / max deg,
% at the top), a summary line (how many conditions each checkpoint meets: mean <= 2.5, p95 <=
5, max <= 10, every episode at the top), OUT/reality.json and OUT/conditions.png (one view under
each condition).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.evaluation import targets  # noqa: E402

TARGETS = {**targets.QUALITY, "mean_error_deg": 2.5}
CONDITIONS = {
    "ideal": {},
    "read noise 4/255": {"read_noise": 4.0}, "read noise 10/255": {"read_noise": 10.0},
    "shot noise 4000 e-": {"shot_noise_e": 4000.0}, "shot noise 1000 e-": {"shot_noise_e": 1000.0},
    "defocus 0.75 px": {"defocus_px": 0.75}, "defocus 1.5 px": {"defocus_px": 1.5},
    "motion blur 2 px": {"motion_blur_px": 2.0}, "motion blur 4 px": {"motion_blur_px": 4.0},
    "JPEG 70": {"jpeg_quality": 70}, "JPEG 50": {"jpeg_quality": 50},
    "gamma 0.8": {"gamma": 0.8}, "gamma 0.7": {"gamma": 0.7},
    "gamma 1.2": {"gamma": 1.2}, "gamma 1.4": {"gamma": 1.4},
    "exposure 0.8": {"exposure": 0.8}, "exposure 1.25": {"exposure": 1.25},
    "white balance 1.1,0.9": {"white_balance": (1.1, 0.9)}, "white balance 0.85,1.15": {"white_balance": (0.85, 1.15)},
    "vignetting 0.15": {"vignetting": 0.15}, "vignetting 0.3": {"vignetting": 0.3},
    "mount tilted 1 deg": {"mount_tilt_deg": 1.0}, "mount tilted 2 deg": {"mount_tilt_deg": 2.0},
    "mount shifted 2 mm": {"mount_offset_mm": 2.0}, "mount shifted 5 mm": {"mount_offset_mm": 5.0},
    "pack 10 mm off (x)": {"placement": (10.0, 0.0)}, "pack 20 mm off (diagonal)": {"placement": (14.14, 14.14)},
    "all at half": {"read_noise": 5.0, "shot_noise_e": 2000.0, "defocus_px": 0.75, "motion_blur_px": 2.0,
                    "jpeg_quality": 75, "gamma": 0.85, "exposure": 0.9, "white_balance": (1.05, 0.95),
                    "vignetting": 0.15, "mount_tilt_deg": 1.0, "mount_offset_mm": 2.5, "placement": (7.07, 7.07)},
}


def split(condition: dict):
    from services.world.camera import CameraSettings
    fields = dict(condition)
    placement = fields.pop("placement", (0.0, 0.0))
    return CameraSettings(**fields), placement


def picture(path: Path, task_object=None) -> Path:
    """One view of ``task_object`` (object roll 30, elevation 60, gripper roll 20) under each
    condition."""
    import numpy as np

    from services.plotting import pyplot, save
    from services.world.camera import apply
    from services.world.physics import KatanaPhysics

    plt = pyplot()
    physics = KatanaPhysics(object=task_object)
    cols = 7
    rows = (len(CONDITIONS) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(2.0 * cols, 2.2 * rows), dpi=90)
    for ax, (name, condition) in zip(axes.ravel(), CONDITIONS.items()):
        camera, placement = split(condition)
        physics.set_mount(camera.mount_tilt_deg, camera.mount_offset_mm)
        physics.set_placement(placement)
        physics.set_object_roll(30.0)
        physics.set_joints(physics.inverse_kinematics(60.0, 20.0))
        ax.imshow(apply(physics.render(), camera, np.random.default_rng(0)))
        ax.set_title(name, fontsize=7)
    for ax in axes.ravel():
        ax.axis("off")
    physics.close()
    return save(fig, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, action="append", required=True,
                        help="a controller (repeatable: before and after, side by side)")
    parser.add_argument("--label", action="append", default=[], help="a name for each checkpoint")
    parser.add_argument("--rolls", default="0:360:1")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--conditions", default=None, help="comma-separated names to run (default all)")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "reality")
    args = parser.parse_args(argv)
    labels = args.label or [p.parent.name for p in args.checkpoint]
    if len(labels) != len(args.checkpoint):
        parser.error(f"give one --label per --checkpoint ({len(args.checkpoint)}), got {len(labels)}")
    for path in args.checkpoint:
        if not path.is_file():
            parser.error(f"--checkpoint {path} is not a file")
    names = list(CONDITIONS) if args.conditions is None else [n.strip() for n in args.conditions.split(",")]
    unknown = [n for n in names if n not in CONDITIONS]
    if unknown:
        parser.error(f"unknown conditions {unknown}; known: {', '.join(CONDITIONS)}")
    from services.errors import UsageError
    from services.evaluation.run_eval import evaluate_checkpoint
    args.out.mkdir(parents=True, exist_ok=True)
    rows, started = [], time.time()
    for name in names:
        camera, placement = split(CONDITIONS[name])
        row = {"condition": name, "camera": camera.changed(), "placement_mm": list(placement)}
        for label, path in zip(labels, args.checkpoint):
            try:
                report = evaluate_checkpoint(path, args.out / "evals" / label / name.replace(" ", "_").replace("/", "-"),
                                             args.rolls, args.workers, figures=False, camera=camera,
                                             placement=placement)
            except UsageError as exc:
                parser.exit(2, f"reality.py: error: {exc}\n")
            row[label] = {k: report[k] for k in ("mean_error_deg", "p95_error_deg", "max_error_deg",
                                                 "reached_top_rate")}
        rows.append(row)
        print(f"{name:26s} " + " | ".join(
            f"{label}: {row[label]['mean_error_deg']:5.2f} / {row[label]['p95_error_deg']:5.2f} / "
            f"{row[label]['max_error_deg']:5.2f} top {row[label]['reached_top_rate']:.0%}" for label in labels),
            flush=True)
        (args.out / "reality.json").write_text(json.dumps({"rolls": args.rolls, "rows": rows}, indent=1))
    from services.evaluation.policy import GreedyPolicy
    from services.evaluation.run_eval import checkpoint_object
    figure = picture(args.out / "conditions.png", checkpoint_object(GreedyPolicy.load(args.checkpoint[0]),
                                                                      args.checkpoint[0]))
    parts = [f"{label}: {sum(targets.meets(r[label], TARGETS) for r in rows)}/{len(rows)} conditions meet the "
             f"targets, worst max {max(r[label]['max_error_deg'] for r in rows):.2f} deg "
             f"({max(rows, key=lambda r: r[label]['max_error_deg'])['condition']})" for label in labels]
    print(f"reality ({args.rolls} rolls, {len(rows)} conditions): " + "; ".join(parts)
          + f"; {time.time() - started:.0f} s; picture {figure}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
