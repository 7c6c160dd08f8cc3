"""A trained controller under other lights, with and without colour constancy.

    python bench/illumination.py --checkpoint runs/<run>/checkpoint.msgpack [--rolls 0:360:1]
                                 [--methods none,palette] [--out runs/illumination]

For each light (multipliers of the scene light's R, G, B; five named ones and six more
inside 0.35..1.6 with channel ratios up to 1.8), the greedy controller over the object rolls
(``acch-servo eval``, joint noise 0.5 deg) once per colour-constancy method: ``none`` is the
normalisation as it was (chromaticity and damped intensity), ``palette`` the correction of
``services/acch/constancy.py``, ``grey-world`` the alternative. Prints one line per light,
mean / p95 / max grasp error and the share reaching the top per method, and a last line with
the worst light per method against the targets (mean <= 2.5, p95 <= 5, max <= 10, all at the
top); writes OUT/illumination.json and OUT/lights.png (one view under each light).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.evaluation import targets  # noqa: E402
from services.evaluation.run_eval import evaluate_checkpoint  # noqa: E402

LIGHTS = {
    "as trained": (1.0, 1.0, 1.0),
    "brighter x1.4": (1.4, 1.4, 1.4),
    "dimmer x0.6": (0.6, 0.6, 0.6),
    "dimmer x0.35": (0.35, 0.35, 0.35),
    "warm cast": (1.1, 0.85, 0.6),
    "brighter x1.6": (1.6, 1.6, 1.6),
    "cool cast": (0.7, 0.9, 1.26),
    "greenish": (0.8, 1.3, 0.8),
    "magenta": (1.3, 0.75, 1.3),
    "warm and bright": (1.6, 1.2, 0.9),
    "cool and dim": (0.35, 0.45, 0.63),
}


def meets(report: dict) -> bool:
    return targets.meets(report, targets.UNDER_LIGHT)


def picture(path: Path, task_object=None) -> None:
    """One view of ``task_object`` (object roll 30, elevation 60, gripper roll 20) under each
    light."""
    from services.plotting import pyplot
    from services.world.physics import KatanaPhysics

    plt = pyplot()
    physics = KatanaPhysics(object=task_object)
    physics.set_object_roll(30.0)
    physics.set_joints(physics.inverse_kinematics(60.0, 20.0))
    fig, axes = plt.subplots(2, (len(LIGHTS) + 1) // 2, figsize=(2.0 * ((len(LIGHTS) + 1) // 2), 4.4), dpi=90)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (name, light) in zip(axes.ravel(), LIGHTS.items()):
        physics.set_light(light)
        ax.imshow(physics.render())
        ax.set_title(f"{name}\n{','.join(f'{v:g}' for v in light)}", fontsize=7)
    physics.close()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--rolls", default="0:360:1")
    parser.add_argument("--methods", default="none,palette")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/illumination"))
    args = parser.parse_args()
    methods = [m for m in args.methods.split(",") if m]
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, light in LIGHTS.items():
        row = {"light": name, "rgb": light}
        for method in methods:
            started = time.time()
            report = evaluate_checkpoint(args.checkpoint, args.out / "evals" / f"{method}-{'-'.join(map(str, light))}",
                                         args.rolls, args.workers, seed=0, figures=False, light=",".join(map(str, light)),
                                         color_constancy=method)
            row[method] = {k: report[k] for k in ("mean_error_deg", "p95_error_deg", "max_error_deg",
                                                  "reached_top_rate", "success_rate")}
            row[method]["seconds"] = time.time() - started
        rows.append(row)
        print(f"{name:16s} {','.join(f'{v:g}' for v in light):14s} " + " | ".join(
            f"{m}: {row[m]['mean_error_deg']:5.2f} / {row[m]['p95_error_deg']:5.2f} / {row[m]['max_error_deg']:5.2f}"
            f" top {row[m]['reached_top_rate']:.0%}" for m in methods), flush=True)
    (args.out / "illumination.json").write_text(json.dumps({"checkpoint": str(args.checkpoint), "rolls": args.rolls,
                                                            "rows": rows}, indent=1))
    from services.evaluation.policy import GreedyPolicy
    from services.evaluation.run_eval import checkpoint_object
    picture(args.out / "lights.png", checkpoint_object(GreedyPolicy.load(args.checkpoint), args.checkpoint))
    parts = []
    for m in methods:
        worst = max(rows, key=lambda r: r[m]["max_error_deg"])
        ok = sum(meets(r[m]) for r in rows)
        parts.append(f"{m}: {ok}/{len(rows)} lights meet the targets, worst max {worst[m]['max_error_deg']:.2f} deg "
                     f"({worst['light']}), worst mean {max(r[m]['mean_error_deg'] for r in rows):.2f} deg")
    print(f"illumination ({args.rolls} rolls, {len(rows)} lights): " + "; ".join(parts)
          + f"; picture {args.out / 'lights.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
