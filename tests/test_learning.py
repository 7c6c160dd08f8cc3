"""Learning quality, a regression test that can fail: the default recipe (``acch-servo
train``'s algo, exploration, training light and camera, and view, services/recipes.py) trained
in process (the services' own code, no network) on a short budget, then its greedy controller
on held-out object rolls. In process a seed gives the same Q-table every time (batches end on counts), so the
figures below are this code's, not a lucky run's; a broken update rule misses them
(test_a_broken_rule_fails: the reward's sign flipped in what is learned)."""

import numpy as np
import pytest

from services.evaluation.policy import GreedyPolicy, rollout
from services.in_process import connected_actor, evaluation_env, train_steps
from services.learner.core import LearnerSettings, TabularLearner

STEPS = 3_000      # a short budget: mean 1.83, max 4.12 deg on the held-out rolls (measured; the paper task)
HELD_OUT = [15.0 * k + 0.5 + (k % 5) for k in range(24)]    # never trained on (actors take whole degrees)
MEAN_BOUND_DEG, MAX_BOUND_DEG = 2.5, 10.0


def train(seed: int, learner: TabularLearner | None = None, steps: int = STEPS, **actor_settings):
    """The default rule (or ``learner``) in process on exactly ``steps`` env steps: the learner
    and the actor that fed it. On the paper's task: what the rule learned is the approach, which
    the precise task's fine phase would turn right at the top (a broken rule too)."""
    actor_settings.setdefault("task", "paper")
    learner = learner or TabularLearner(LearnerSettings(seed=seed))
    actor = connected_actor(learner, "learning-test", seed, **actor_settings)
    train_steps(actor, steps, seed)
    actor.env.close()
    return learner, actor


def held_out_errors(learner: TabularLearner, actor) -> list[float]:
    env = evaluation_env(actor)          # labelling as the actor did
    policy = GreedyPolicy(learner.trained())
    errors = [rollout(env, policy, roll, 1000 + i)["error_deg"] for i, roll in enumerate(HELD_OUT)]
    env.close()
    return errors


@pytest.mark.timeout(600)
def test_the_default_recipe_learns_to_grasp():
    learner, actor = train(seed=0)
    errors = held_out_errors(learner, actor)
    print(f"\nlearning: {learner.settings.algo}, {STEPS} env steps in process, {len(HELD_OUT)} held-out rolls: "
          f"mean {np.mean(errors):.2f} max {np.max(errors):.2f} deg")
    assert learner.settings.algo == "hindsight"
    assert np.mean(errors) <= MEAN_BOUND_DEG and np.max(errors) <= MAX_BOUND_DEG


def test_in_process_training_is_bit_reproducible():
    """The same seed twice: the same codebook and Q-table, bit for bit (different seeds differ)."""
    (a, _), (b, _), (c, _) = train(seed=3, steps=250), train(seed=3, steps=250), train(seed=4, steps=250)
    assert a.n_states == b.n_states and np.array_equal(a.codebook.acchs, b.codebook.acchs)
    assert a.q.tobytes() == b.q.tobytes()
    assert a.counters.transitions_applied == b.counters.transitions_applied == 250
    assert a.n_states != c.n_states or a.q.tobytes() != c.q.tobytes()


class SignFlipped(TabularLearner):
    """A broken update rule: the reward's sign flipped in what is learned (update and model)."""

    def learn(self, actor, episode_ids, states, actions, rewards, next_states, terminated, truncated, *rest):
        super().learn(actor, episode_ids, states, actions, -rewards, next_states, terminated, truncated, *rest)


@pytest.mark.timeout(600)
def test_a_broken_rule_fails():
    """The bounds above are ones a broken rule misses (so the regression test can fail), even
    on the easier task of the ideal camera (half the time of the random one) and a quarter of the steps."""
    errors = held_out_errors(*train(seed=0, learner=SignFlipped(LearnerSettings(seed=0)), steps=STEPS // 4,
                                    camera_randomize=None))
    print(f"\nlearning: the reward's sign flipped in the update: mean {np.mean(errors):.2f} "
          f"max {np.max(errors):.2f} deg")
    assert np.mean(errors) > MEAN_BOUND_DEG or np.max(errors) > MAX_BOUND_DEG
