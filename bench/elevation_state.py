"""An experiment, not a feature: a codebook state that knows the arm's commanded elevation.

    python bench/elevation_state.py --object spice-box --seed 0 [--steps 20000] [--weight 1]
                                    [--out runs/elevation-state]

Near the top, a small or squat object's views change little over 10 deg of elevation, and
one codebook state can hold a gripper roll's views at several elevations. Its values then
cannot say how many rises are left (docs/objects.md, "The misses"). This run is the default
recipe's (``bench/few_trials.py``'s ``run_one``), with one change, made in this process only.
The distance from a view to a stored state gets ``--weight`` thresholds added per 10 deg
between the arm's commanded elevation at the view and at the view the state was made from.
The arm knows that elevation as the hindsight labels know it, from its own commands.

How: ``AcchServoEnv._move`` records each observation's commanded elevation, keyed by its
bytes, and ``Codebook.add`` and ``Codebook.match`` are wrapped to use it. The first 300
matches are checked against the codebook's own search (the same nearest state and distance,
without the elevation term), and the run stops if one differs. The actor and the learner
share this one process (``services/in_process.py``), so both see the same records.

Prints one line: the held-out (0.5:360:1, seed 1) and the 360 training rolls' (0:360:1,
seed 0) mean / p95 / max, the states and the time. Writes DIR/NAME-seedK-wW.json and the
checkpoint. The checkpoint holds no elevations, so ``acch-servo eval`` reads it without them.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CHECKED = 300


def patch(weight: float) -> dict:
    """Wrap the env and the codebook as the module docstring says; returns the counts."""
    from services.acch import codebook as books
    from services.acch.rotation import part_harmonics
    from services.env import acch_servo as envs

    elevation_of, counts = {}, {"matched": 0, "unknown": 0, "checked": 0}

    def key(acch) -> bytes:
        return np.ascontiguousarray(acch, np.float32).tobytes()

    move, add, match = envs.AcchServoEnv._move, books.Codebook.add, books.Codebook.match

    def moved(self):
        obs = move(self)
        elevation_of[key(obs)] = float(self.elevation_deg)
        return obs

    def added(self, acch):
        index = add(self, acch)
        if not hasattr(self, "elevations"):
            self.elevations = []
        self.elevations.append(elevation_of.get(key(acch), math.nan))
        return index

    def matched(self, acch):
        elevation = elevation_of.get(key(acch))
        if self.size == 0 or elevation is None:
            counts["unknown"] += self.size > 0
            return match(self, acch)
        counts["matched"] += 1
        n, f = self.size, self.features(acch)
        idx = np.flatnonzero(f)
        overlap = np.minimum(self._features_t[idx, :n], f[idx][:, None]).sum(0, dtype=np.float64)
        d = np.maximum(float(f.sum(dtype=np.float64)) + self._sums[:n] - 2 * overlap, 0.0)
        if self.weight:
            h = part_harmonics(f, self.n_angle_bins, self.harmonic)
            re = self._h_re[:n] @ h.real + self._h_im[:n] @ h.imag
            im = self._h_re[:n] @ h.imag - self._h_im[:n] @ h.real
            d = d + self.weight * np.abs(np.degrees(np.arctan2(im, re)) / (2 * self.harmonic))
        if counts["checked"] < CHECKED:
            counts["checked"] += 1
            index, dist = match(self, acch)
            if abs(d[index] - dist) > 1e-3 or abs(d.min() - dist) > 1e-3:
                raise SystemExit(f"elevation_state: the codebook's search changed (distance {dist:.4f} against "
                                 f"{d.min():.4f} here); update this experiment's copy of it")
        d = d + np.nan_to_num(weight * self.threshold * np.abs(np.asarray(self.elevations[:n]) - elevation) / 10.0)
        index = int(np.argmin(d))
        return index, float(d[index])

    envs.AcchServoEnv._move, books.Codebook.add, books.Codebook.match = moved, added, matched
    return counts


def main(argv: list[str] | None = None) -> int:
    from services.world.builtin_objects import BUILT_IN

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--object", required=True, help=f"one of {', '.join(BUILT_IN)}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=20000, help="env steps (default 20000, the default recipe's)")
    parser.add_argument("--weight", type=float, default=1.0,
                        help="thresholds added per 10 deg of elevation between a view and a state (default 1; 0: none)")
    parser.add_argument("--out", type=Path, default=Path("runs/elevation-state"))
    args = parser.parse_args(argv)
    if args.object not in BUILT_IN:
        parser.error(f"--object: {args.object!r} is not a built-in object; give one of {', '.join(BUILT_IN)}")
    if args.steps < 1 or not (math.isfinite(args.weight) and args.weight >= 0):
        parser.error("--steps must be >= 1 and --weight a number >= 0")
    counts = patch(args.weight)
    from few_trials import run_one

    name = f"{args.object}-w{args.weight:g}"
    args.out.mkdir(parents=True, exist_ok=True)
    run = run_one(("hindsight", args.seed, args.steps, 10000, "0.5:360:1", str(args.out), {"object": args.object}, name))
    run.update(weight=args.weight, matches=counts)
    (args.out / f"{name}-seed{args.seed}.json").write_text(json.dumps(run, indent=1, default=str))
    held = run["points"][-1] if run["points"] else None    # none before the first 10,000 steps
    train = run["train_rolls"]

    def figs(r):
        return "-" if r is None else f"{r['mean_error_deg']:.2f}/{r['p95_error_deg']:.2f}/{r['max_error_deg']:.2f}"
    print(f"elevation_state {args.object} seed {args.seed} weight {args.weight:g}: held-out {figs(held)}, "
          f"0:360:1 {figs(train)} (mean/p95/max deg), top {train['reached_top_rate']:.0%}; {run['states']} states; "
          f"{counts['matched']} matches knew their elevation, {counts['unknown']} did not; {run['wall_s']:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
