"""Learning quality, a regression test that can fail: the default algorithm trained in process
(the services' own code, no network) on a short budget, then its greedy controller on held-out
object rolls. Today's code ends near 1.5 deg here (bound 10); a broken update rule does not
(test_a_broken_rule_fails: the reward's sign flipped in what is learned)."""

import numpy as np
import pytest

from services.evaluation.policy import GreedyPolicy, rollout
from services.in_process import connected_actor
from services.learner import Trained
from services.learner.core import LearnerSettings, TabularLearner
from services.sim_actor.env import AcchServoEnv

STEPS = 10_000
HELD_OUT = [15.0 * k + 0.5 + (k % 5) for k in range(24)]    # never trained on (actors take whole degrees)
BOUND_DEG = 10.0


def train_and_evaluate(seed: int, learner: TabularLearner | None = None, steps: int = STEPS,
                       every: bool = False):
    """Train on exactly ``steps`` env steps; the mean error on HELD_OUT (``every``: each one)."""
    learner = learner or TabularLearner(LearnerSettings(algo="dyna", seed=seed))
    actor = connected_actor(learner, "learning-test", seed)
    rng, episode = np.random.default_rng(seed), 0
    while actor.steps_done < steps:
        actor.episode(episode, float(rng.integers(360)), lambda: None, steps - actor.steps_done)
        episode += 1
    actor.env.close()
    env = AcchServoEnv()
    policy = GreedyPolicy(Trained(learner.codebook, learner.q, {}))
    errors = [rollout(env, policy, roll, 1000 + i)["error_deg"] for i, roll in enumerate(HELD_OUT)]
    env.close()
    return errors if every else float(np.mean(errors))


@pytest.mark.timeout(400)
def test_the_default_algorithm_learns_to_grasp():
    mean = train_and_evaluate(seed=0)
    print(f"\nlearning: dyna, {STEPS} env steps in process, {len(HELD_OUT)} held-out rolls: mean grasp error {mean:.2f} deg")
    assert mean <= BOUND_DEG


class SignFlipped(TabularLearner):
    """A broken update rule: the reward's sign flipped in what is learned (update and model)."""

    def learn(self, actor, episode_ids, states, actions, rewards, next_states, terminated, truncated, *rest):
        super().learn(actor, episode_ids, states, actions, -rewards, next_states, terminated, truncated, *rest)


@pytest.mark.timeout(400)
def test_a_broken_rule_fails():
    """The bound above is one a broken rule misses (so the regression test can fail); half the
    budget is enough to show it."""
    mean = train_and_evaluate(seed=0, learner=SignFlipped(LearnerSettings(algo="dyna", seed=0)), steps=STEPS // 2)
    print(f"\nlearning: the reward's sign flipped in the update: mean grasp error {mean:.2f} deg")
    assert mean > BOUND_DEG
