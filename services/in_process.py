"""The whole system in one process, no Zenoh: a learner applying (and planning on) each batch
an actor flushes, and the actor's replica refreshed from it. For benchmarks, the learning
regression test and notebooks: the same code paths as the services, without the network."""

from __future__ import annotations

import time

import numpy as np

from protocol.messages import decode
from protocol.qtable import table_messages


def connect(learner, actor) -> None:
    """Make ``actor.publish`` feed ``learner`` directly and keep the actor's replica current.

    Batches end on counts, not on the actor's 50 ms clock (and each episode's end flushes), so
    the learner plans at the same points every time: a seed gives the same Q-table, bit for bit."""
    replica, book = actor.replica, learner.codebook
    actor.batches.flush_seconds = None
    replica.codebook.set_rule(book.metric, book.threshold, book.budget, replica.codebook.harmonic, book.elevations)
    replica.learner_incarnation = replica.table.incarnation = "in-process"

    def publish(payload: bytes) -> None:
        learner.apply(decode(payload))
        learner.plan()
        learner.changed = False
        replica.codebook.set_rule(book.metric, book.threshold, book.budget, book.harmonic)   # the object's, from the first batch
        replica.codebook.extend(replica.codebook.size, book.acchs[replica.codebook.size:])
        table = learner.q.astype(np.float32)
        for message in table_messages("in-process", "in-process", replica.version + 1, table,
                                      np.arange(table.shape[0]), -1, time.time(), table.shape[0] + 1):
            replica.table.offer(message)
    actor.publish = publish


def connected_actor(learner, run_id: str, seed: int, **settings):
    """An actor with what ``acch-servo train`` gives the learner's rule (its step cost,
    exploration, training light and camera, and view; ``settings`` override), connected to
    ``learner``."""
    from services.sim_actor.actor import Actor
    from services.recipes import RECIPES
    from services.sim_actor.config import ActorConfig
    from services.task import default_step_cost

    algo = learner.settings.algo
    recipe = RECIPES[algo]
    settings = {"step_cost": default_step_cost(algo), "epsilon_episodes": recipe.epsilon_episodes,
                "light_randomize": recipe.light_randomize, "camera_randomize": recipe.camera_randomize,
                **recipe.view(), **settings}
    actor = Actor(ActorConfig(seed=seed, **settings), run_id)
    connect(learner, actor)
    return actor


def train_steps(actor, steps: int, seed: int) -> int:
    """Episodes over random whole-degree object rolls (seeded) until the actor has taken
    exactly ``steps`` env steps (the last episode cut); returns the episodes run."""
    rng, episode = np.random.default_rng(seed), 0
    while actor.steps_done < steps:
        actor.episode(episode, float(rng.integers(360)), lambda: None, steps - actor.steps_done)
        episode += 1
    return episode


def evaluation_env(actor, **settings):
    """An env of ``actor``'s object and task that labels images as it does (its smoothing and tone
    correction), for evaluating what it trained: another view or cell would match other states."""
    from services.env.acch_servo import AcchServoEnv
    from services.env.view import VIEW_FLAGS
    settings.setdefault("object", actor.env.object)
    settings.setdefault("task", actor.env.task)
    return AcchServoEnv(**{name: getattr(actor.config, name) for name in VIEW_FLAGS}, **settings)


def sweep_arguments(description: str, out: str, algos: str, seeds: int, steps: int, every: int,
                    every_help: str | None = None):
    """The flags of a benchmark that trains (rule, seed) runs in process, side by side: --algos,
    --seeds, --steps, --every, --workers, --out (each bench adds its own after)."""
    import argparse
    from pathlib import Path

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--algos", default=algos, help=f"learning rules, comma-separated (default {algos})")
    parser.add_argument("--seeds", type=int, default=seeds, help=f"seeds per rule (default {seeds})")
    parser.add_argument("--steps", type=int, default=steps, help=f"env steps per run (default {steps})")
    parser.add_argument("--every", type=int, default=every,
                        help=every_help or f"evaluate every this many env steps (default {every})")
    parser.add_argument("--workers", type=int, default=2, help="runs at once (default 2)")
    parser.add_argument("--out", type=Path, default=Path(out))
    return parser
