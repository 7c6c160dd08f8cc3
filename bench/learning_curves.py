"""Learning curves of the learning rules, with seeds: greedy grasp error against env steps.

    python bench/learning_curves.py [--algos dyna,q,mc] [--seeds 2] [--steps 40000]
                                    [--every 5000] [--rolls 36] [--workers 2] [--out DIR]

Each (algo, seed) run is the actor's own episode loop with the learner called in-process (no
Zenoh, so runs are comparable and cheap), on a fresh learner. Every ``--every`` env steps the
greedy controller is evaluated on ``--rolls`` held-out object rolls (0.5, 11.5, 22.5, ... deg:
never trained on, spread over the offsets from the 5-deg roll grid) with a fixed noise seed. Writes DIR/learning_curves.json, DIR/learning_curves.png and
each run's final checkpoint, DIR/<algo>-seed<k>/checkpoint.msgpack (for ``acch-servo eval``),
and prints one line: per algo, the final mean error (median over seeds) and how many env steps
each algo needed to first reach the error plain Q-learning ends with (the sample-efficiency
ratio).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run_one(job: tuple[str, int, int, int, int]) -> dict:
    algo, seed, total_steps, every, n_rolls, extra, actor_extra, out = job
    from services.in_process import connected_actor, evaluation_env
    from services.evaluation.policy import GreedyPolicy, rollout
    from services.evaluation.run_eval import by_turning
    from services.learner.core import LearnerSettings, TabularLearner

    learner = TabularLearner(LearnerSettings(algo=algo, seed=seed, **extra))
    actor = connected_actor(learner, f"curve-{algo}-{seed}", seed, **actor_extra)
    replica = actor.replica

    eval_env = evaluation_env(actor)
    # held out (never trained on: actors train on whole degrees), spread over 0..360 and over
    # the five offsets from the 5-deg roll grid, so their floor is the grid's 1.3 deg
    rolls = [(360.0 / n_rolls) * k // 1 + 0.5 + (k % 5) for k in range(n_rolls)]
    points = []

    def evaluate(steps: int) -> None:
        if learner.n_states == 0:
            return
        policy = GreedyPolicy(learner.trained())
        ends = [rollout(eval_env, policy, r, 1000 + i) for i, r in enumerate(rolls)]
        errors = [e["error_deg"] for e in ends]
        points.append({"env_steps": steps, "mean_error_deg": float(np.mean(errors)),
                       "p95_error_deg": float(np.percentile(errors, 95)),
                       "timeouts": sum(e["outcome"] == "timeout" for e in ends),
                       "by_turning": by_turning(ends), "states": learner.n_states, "episodes": episode})
        print(f"  {algo} seed {seed}: {steps} steps, {episode} episodes, mean {points[-1]['mean_error_deg']:.2f} "
              f"p95 {points[-1]['p95_error_deg']:.2f} deg, {learner.n_states} states", file=sys.stderr, flush=True)

    rng = np.random.default_rng(seed)
    steps, episode, next_eval = 0, 0, every
    t0 = time.perf_counter()
    while steps < total_steps:
        summary = actor.episode(episode, float(rng.integers(360)), lambda: None)
        steps += summary.steps
        episode += 1
        if steps >= next_eval:
            evaluate(steps)
            next_eval += every
    from services.learner import checkpoint
    folder = Path(out) / f"{algo}-seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    arrays, meta = learner.state_dict()
    checkpoint.save(folder / checkpoint.CHECKPOINT_NAME, arrays,
                    {**meta, "version": replica.version, "env_steps": steps})
    return {"algo": algo, "seed": seed, "points": points, "wall_s": time.perf_counter() - t0}


def steps_to_reach(points: list[dict], error: float) -> float:
    for p in points:
        if p["mean_error_deg"] <= error:
            return p["env_steps"]
    return float("inf")


def plot(results: list[dict], path: Path) -> None:
    from services.plotting import plot_runs, pyplot, save

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    plot_runs(ax, results, "mean_error_deg")
    ax.axhline(7.86, color="grey", ls="--", lw=1, label="paper, Q-learning (7.86)")
    ax.axhline(1.2, color="black", ls=":", lw=1, label="floor of 5-deg steps (1.2)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("greedy mean grasp error (deg)")
    ax.set_title("Learning curves (held-out object rolls)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    save(fig, path, dpi=110)


def main() -> int:
    from services.in_process import sweep_arguments
    parser = sweep_arguments(__doc__.splitlines()[0], "runs/learning_curves", "dyna,q", 2, 40000, 5000)
    parser.add_argument("--rolls", type=int, default=36, help="held-out rolls evaluated (default 36)")
    parser.add_argument("--settings", default="{}", help='learner settings as JSON, e.g. \'{"alpha": 0.3}\'')
    parser.add_argument("--actor-settings", default="{}", help='actor settings as JSON, e.g. \'{"epsilon_episodes": 1000}\'')
    args = parser.parse_args()
    algos = [a for a in args.algos.split(",") if a]
    extra = json.loads(args.settings)
    actor_extra = json.loads(args.actor_settings)
    jobs = [(a, s, args.steps, args.every, args.rolls, extra, actor_extra, str(args.out)) for a in algos for s in range(args.seeds)]
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for r in pool.imap_unordered(run_one, jobs):
            results.append(r)
            last = r["points"][-1] if r["points"] else {}
            print(f"  {r['algo']} seed {r['seed']}: {last.get('mean_error_deg', float('nan')):.2f} deg after "
                  f"{last.get('env_steps', 0)} steps ({r['wall_s']:.0f} s)", file=sys.stderr, flush=True)
    results.sort(key=lambda r: (algos.index(r["algo"]), r["seed"]))
    (args.out / "learning_curves.json").write_text(json.dumps(results, indent=1))
    plot(results, args.out / "learning_curves.png")
    final = {a: statistics.median(r["points"][-1]["mean_error_deg"] for r in results if r["algo"] == a)
             for a in algos}
    parts = [f"{a} final {final[a]:.2f} deg" for a in algos]
    if "q" in final:
        target = final["q"]   # plain Q-learning's error after all its steps
        for a in algos:
            if a == "q":
                continue
            need = statistics.median(steps_to_reach(r["points"], target) for r in results if r["algo"] == a)
            parts.append(f"{a} reaches q's final {target:.2f} deg in {need:.0f} steps "
                         f"({args.steps / need:.1f}x fewer than q's {args.steps})")
    print(f"learning curves ({args.seeds} seeds, {args.steps} env steps, {args.rolls} held-out rolls): "
          + "; ".join(parts) + f"; plot {args.out / 'learning_curves.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
