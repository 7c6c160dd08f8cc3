"""Few trials: env steps each learning rule needs to meet every quality target.

    python bench/few_trials.py [--algos dyna,hindsight] [--seeds 3] [--steps 5000]
                               [--every 1000] [--rolls 0.5:360:1] [--workers 2] [--out DIR]

Each (algo, seed) run is the actor's own episode loop with the learner in-process (no Zenoh:
the same code paths, ``services/in_process.py``), stopped at exactly ``--steps`` env steps
(every step it learned from counts; the evaluation's do not). At the first episode end past
every ``--every`` steps, and at the end, the
greedy controller is evaluated on the held-out rolls (``--rolls``, noise seed 1, as
``acch-servo eval --rolls 0.5:360:1 --seed 1``); at the end also on the 360 training rolls
(0:360:1, seed 0, as ``acch-servo eval``). Targets: mean <= 2 deg, p95 <= 5, max <= 10, every
episode at the top. Prints one line: per algo, the steps each seed needed to meet the targets on
the held-out rolls, first and for good (every later evaluation meets them too; - when it did
not), and the final figures on both roll sets (``--replot`` again from the JSON); writes
DIR/few_trials.json, DIR/few_trials.png and each run's checkpoint DIR/<algo>-seed<k>/.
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

from services.evaluation.targets import QUALITY as TARGETS, meets  # noqa: E402


def evaluate(env, learner, rolls: list[float], seed: int) -> dict:
    from services.evaluation.policy import GreedyPolicy

    return evaluate_policy(env, GreedyPolicy(learner.trained()), rolls, seed)


def evaluate_policy(env, policy, rolls: list[float], seed: int) -> dict:
    """The greedy controller's figures over ``rolls`` (joint noise seeded from ``seed``), with the
    precise task's floor as eval measures it, and its five worst rolls."""
    from services.evaluation.run_eval import episode_end, episode_seeds, summarise

    ends = [episode_end(env, policy, r, s) for r, s in zip(rolls, episode_seeds(seed, len(rolls)))]
    figures = {**summarise(ends), "task": getattr(env, "task", "paper")}    # whose targets it is held to
    figures["worst_rolls"] = [e["object_roll_deg"] for e in sorted(ends, key=lambda e: -e["error_deg"])[:5]]
    return figures


def run_one(job: tuple) -> dict:
    """One (algo, seed) run; ``job`` may end in the actor's settings (e.g. its object) and the
    name of its folder."""
    algo, seed, total_steps, every, held_out, out, *more = job
    settings = more[0] if more else {}
    name = more[1] if len(more) > 1 else None
    from services.evaluation.run_eval import parse_rolls
    from services.in_process import connected_actor, evaluation_env
    from services.learner import checkpoint
    from services.learner.core import LearnerSettings, TabularLearner

    learner = TabularLearner(LearnerSettings(algo=algo, seed=seed))
    actor = connected_actor(learner, f"few-{algo}-{seed}", seed, **settings)
    env = evaluation_env(actor)
    rolls = parse_rolls(held_out)
    rng = np.random.default_rng(seed)
    points, episodes, goals, first_goal, t0 = [], 0, 0, None, time.perf_counter()
    next_eval = every
    while actor.steps_done < total_steps:
        # the whole budget caps the steps (the last episode may be cut); the evaluations come at
        # the first episode end past each multiple of --every
        summary = actor.episode(episodes, float(rng.integers(360)), lambda: None, total_steps - actor.steps_done)
        episodes += 1
        goals += summary is not None and summary.outcome == "goal"
        if goals and first_goal is None:
            first_goal = {"episode": episodes, "env_steps": actor.steps_done}
        if actor.steps_done < next_eval:
            continue
        next_eval += every
        figures = evaluate(env, learner, rolls, 1)
        points.append({"env_steps": actor.steps_done, "episodes": episodes, "goals": goals,
                       "states": learner.n_states, **figures})
        print(f"  {name or algo} seed {seed}: {actor.steps_done} steps, {episodes} episodes ({goals} goals), held-out "
              f"mean {figures['mean_error_deg']:.2f} p95 {figures['p95_error_deg']:.2f} "
              f"max {figures['max_error_deg']:.2f} deg", file=sys.stderr, flush=True)
    train_rolls = evaluate(env, learner, parse_rolls("0:360:1"), 0)
    folder = Path(out) / f"{name or algo}-seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    arrays, meta = learner.state_dict()
    checkpoint.save(folder / checkpoint.CHECKPOINT_NAME, arrays,
                    {**meta, "version": actor.replica.version, "env_steps": actor.steps_done})
    env.close()
    actor.env.close()
    labels = learner.hindsight
    return {"algo": algo, "seed": seed, "name": name, "points": points, "train_rolls": train_rolls, "first_goal": first_goal,
            "goal_views": labels.n_goals if labels else None,
            "labelled_states": int(learner.labelled.sum()), "states": learner.n_states,
            "wall_s": time.perf_counter() - t0}


def steps_to_targets(run: dict) -> tuple[int | None, int | None]:
    """(steps at the first evaluation meeting every target, steps from which every later
    evaluation meets them); None where there is none."""
    points = run["points"]
    first = next((p["env_steps"] for p in points if meets(p)), None)
    stays = None
    for p in reversed(points):
        if not meets(p):
            break
        stays = p["env_steps"]
    return first, stays


def plot(results: list[dict], path: Path) -> None:
    from services.plotting import plot_runs, pyplot, save

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key in zip(axes, ("mean_error_deg", "max_error_deg")):
        plot_runs(ax, results, key)
    for ax, key, title in zip(axes, ("mean_error_deg", "max_error_deg"), ("mean", "max")):
        ax.axhline(TARGETS[key], color="black", ls="--", lw=1, label=f"target ({TARGETS[key]:g} deg)")
        ax.set_yscale("log")
        ax.set_xlabel("environment steps of training")
        ax.set_ylabel(f"{title} grasp error, held-out rolls (deg)")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7, ncol=2)
    fig.suptitle("Few trials: greedy controller on 360 held-out object rolls")
    save(fig, path, dpi=110)


def main() -> int:
    from services.in_process import sweep_arguments
    parser = sweep_arguments(__doc__.splitlines()[0], "runs/few_trials", "dyna,hindsight", 3, 5000, 1000,
                             "evaluate at the first episode end past each multiple of this many steps, "
                             "and at the end")
    parser.add_argument("--rolls", default="0.5:360:1", help="held-out rolls START:STOP:STEP")
    parser.add_argument("--replot", action="store_true", help="only print the line and redraw the plot "
                        "from DIR/few_trials.json")
    args = parser.parse_args()
    algos = [a for a in args.algos.split(",") if a]
    args.out.mkdir(parents=True, exist_ok=True)
    if args.replot:
        results = [r for r in json.loads((args.out / "few_trials.json").read_text()) if r["algo"] in algos]
        args.seeds, args.steps = len({r["seed"] for r in results}), max(r["points"][-1]["env_steps"] for r in results)
    else:
        jobs = [(a, s, args.steps, args.every, args.rolls, str(args.out)) for a in algos for s in range(args.seeds)]
        with mp.get_context("spawn").Pool(args.workers) as pool:
            results = list(pool.imap_unordered(run_one, jobs))
        results.sort(key=lambda r: (algos.index(r["algo"]), r["seed"]))
        (args.out / "few_trials.json").write_text(json.dumps(results, indent=1))
    plot(results, args.out / "few_trials.png")
    parts = []
    for a in algos:
        runs = [r for r in results if r["algo"] == a]
        needed = [steps_to_targets(r) for r in runs]
        held = [r["points"][-1] for r in runs]
        train = [r["train_rolls"] for r in runs]
        all_met = all(n[1] is not None for n in needed) and all(meets(t) for t in train)

        def fig(rows, key):
            return "/".join(f"{r[key]:.2f}" for r in rows)
        shown = ", ".join("/".join("-" if v is None else str(v) for v in n) for n in needed)
        parts.append(f"{a}: steps to targets (first/for good) [{shown}], at {args.steps} "
                     f"held-out mean {fig(held, 'mean_error_deg')} max {fig(held, 'max_error_deg')}, 0:360:1 "
                     f"mean {fig(train, 'mean_error_deg')} max {fig(train, 'max_error_deg')} deg"
                     f"{' (all targets, every seed)' if all_met else ''}")
    median_wall = statistics.median(r["wall_s"] for r in results)
    print(f"few trials ({args.seeds} seeds, {args.steps} env steps, held-out {args.rolls}): " + "; ".join(parts)
          + f"; median run {median_wall:.0f} s; plot {args.out / 'few_trials.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
