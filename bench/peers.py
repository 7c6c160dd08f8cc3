"""What a user would pick instead: Stable-Baselines3 DQN and PPO on ``AcchServo-v0``.

    pip install -e '.[peers]'        # Stable-Baselines3 and PyTorch (CPU); not in the default install
    python bench/peers.py [--methods dqn,ppo] [--budgets 20000,200000,600000]
                          [--rolls 0.5:360:1] [--seed 1] [--workers 2] [--out runs/peers]

Each (method, budget) trains in its own process (one core, ``torch.set_num_threads(1)``) with
SB3's default hyperparameters and its ``MlpPolicy`` on the ACCH observation (2100 bins), in the
Gymnasium environment as it is (the scene's light, the env's own rewards, step cost 0.03, a
random object roll each episode), for BUDGET env steps (PPO rounds up to whole rollouts of
2,048): the project's default trains on 20,000, so the budgets are 1x, 10x and 30x that. Then the greedy policy (``deterministic=True``,
none of the project controller's rules) over the same rolls and noise seeds as ``acch-servo eval
--rolls ROLLS --seed SEED``. One line per method and budget: steps, wall time, mean / p95 / max
grasp error, % at the top; OUT/peers.json holds them all.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

METHODS = ("dqn", "ppo")


class Greedy:
    """An SB3 model as the evaluation's policy: its deterministic action, nothing else."""

    def __init__(self, model):
        self.model = model

    def action(self, acch, in_place=None, rise: bool = False) -> int:
        return int(self.model.predict(acch, deterministic=True)[0])


def run_one(job: tuple) -> dict:
    method, budget, rolls_spec, seed, out = job
    import torch
    from stable_baselines3 import DQN, PPO

    from services.evaluation.policy import rollout
    from services.evaluation.run_eval import episode_seeds, parse_rolls, summarise
    from services.env.acch_servo import AcchServoEnv

    torch.set_num_threads(1)
    env = AcchServoEnv()
    model = {"dqn": DQN, "ppo": PPO}[method]("MlpPolicy", env, seed=0, verbose=0, device="cpu")
    started = time.perf_counter()
    model.learn(total_timesteps=budget)
    train_s = time.perf_counter() - started
    model.save(out / f"{method}-{budget}")
    rolls = parse_rolls(rolls_spec)
    eval_env = AcchServoEnv()
    policy = Greedy(model)
    ends = [rollout(eval_env, policy, r, s) for r, s in zip(rolls, episode_seeds(seed, len(rolls)))]
    env.close()
    eval_env.close()
    return {"method": method, "steps": budget, "steps_taken": int(model.num_timesteps), "train_s": train_s, "rolls": rolls_spec, "seed": seed,
            **{k: v for k, v in summarise(ends).items() if k != "by_turning"}}


def line(row: dict) -> str:
    return (f"{row['method']} {row['steps']} steps ({row['steps_taken']} taken): train {row['train_s']:.0f} s, mean {row['mean_error_deg']:.2f} "
            f"/ p95 {row['p95_error_deg']:.2f} / max {row['max_error_deg']:.2f} deg, at the top "
            f"{row['reached_top_rate']:.0%}, goal {row['success_rate']:.0%}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--methods", default="dqn,ppo", help="comma-separated: dqn, ppo (default both)")
    parser.add_argument("--budgets", default="20000,200000,600000", help="env steps, comma-separated")
    parser.add_argument("--rolls", default="0.5:360:1", help="evaluation rolls (default the held-out 0.5:360:1)")
    parser.add_argument("--seed", type=int, default=1, help="evaluation noise seed (default 1, as held-out)")
    parser.add_argument("--workers", type=int, default=2, help="runs at once, one core each (default 2)")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "peers")
    args = parser.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not methods or any(m not in METHODS for m in methods):
        parser.error(f"--methods must name some of {', '.join(METHODS)}, got {args.methods!r}")
    try:
        budgets = [int(b) for b in args.budgets.split(",")]
    except ValueError:
        parser.error(f"--budgets must be env-step counts, comma-separated, got {args.budgets!r}")
    if any(not 1 <= b <= 10**8 for b in budgets):
        parser.error(f"--budgets must each lie in 1..100000000, got {args.budgets!r}")
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        parser.error("Stable-Baselines3 is not installed: pip install -e '.[peers]' (PyTorch and SB3; not in "
                     "the default install)")
    from services.evaluation.run_eval import parse_rolls
    from services.errors import UsageError
    try:
        parse_rolls(args.rolls)
    except UsageError as exc:
        parser.error(str(exc))
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = [(m, b, args.rolls, args.seed, args.out) for b in budgets for m in methods]
    rows = []
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for row in pool.imap_unordered(run_one, jobs):
            rows.append(row)
            print(line(row), flush=True)
            (args.out / "peers.json").write_text(json.dumps(rows, indent=1))
    best = min(rows, key=lambda r: r["mean_error_deg"])
    print(f"peers ({args.rolls} rolls, seed {args.seed}): {len(rows)} runs; best {best['method']} at "
          f"{best['steps']} steps, mean {best['mean_error_deg']:.2f} / max {best['max_error_deg']:.2f} deg; "
          f"{args.out / 'peers.json'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
