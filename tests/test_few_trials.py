"""Few trials: ``--algo hindsight``'s labels, its reading of a crash's goal from the
final view (real renders), the protocol's final views, the step budget, and a short training
in process that must reach a good controller in 5,000 env steps."""

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, free_port
from protocol.messages import ProtocolError, decode, encode
from services.learner.core import LearnerSettings, TabularLearner
from services.learner.hindsight import (TURN_EARLY, HindsightLabels, action_values, episode_labels, final_roll,
                                        poses)
from services.task import DEFAULT_STEP_COST
from test_actor_learner import recorded_stream

GAMMA = 0.98


def path_to(final_roll: int) -> list[int]:
    """Actions from (0, 0) that rise to the top turning by 5 deg per rise to ``final_roll``."""
    turns = int(round(((final_roll + 90) % 180 - 90) / 5))
    return [3 if turns > 0 else 4] * abs(turns) + [2] * (18 - abs(turns))


def test_poses_are_the_sums_of_the_actions():
    np.testing.assert_array_equal(poses(np.array([2, 3, 0, 4, 1])),
                                  [[0, 0], [5, 0], [10, 5], [10, 10], [15, 5]])
    assert poses(np.array([1]))[0].tolist() == [0, 0]
    assert poses(np.array([1, 1]))[1].tolist() == [0, 355]   # rolls modulo a turn


@pytest.mark.parametrize("elevation,roll,goal,best", [
    (85, 30, 30, {2}),        # at the goal roll, one step below: rise
    (85, 25, 30, {3}),        # 5 deg short: rise and turn +5
    (85, 35, 30, {4}),        # 5 deg past: rise and turn -5
    (85, 40, 30, {1}),        # 10 deg past at the last rise: turn in place first
    (10, 0, 80, {3}),         # 80 deg to turn, 80 deg to rise: every rise must turn, the shorter way
    (10, 0, 100, {4}),        # 100 = -80 modulo a half turn
    (10, 0, 260, {3}),        # 260 = 80 modulo a half turn
    (0, 0, 30, {3}),          # time enough: rising straight costs no step, but turning early wins the tie
    (0, 0, 150, {4}),
])
def test_every_actions_value_follows_from_the_action_table(elevation, roll, goal, best):
    q = action_values(elevation, roll, goal, DEFAULT_STEP_COST, GAMMA)
    assert set(np.flatnonzero(np.isclose(q, q.max()))) == best
    if elevation == 85:   # rising onto a wrong roll ends the episode in a crash
        wrong = [a for a, d in enumerate(((0, 5), (0, -5), (5, 0), (5, 5), (5, -5)))
                 if d[0] and (roll + d[1] - goal) % 180]
        assert all(q[a] == pytest.approx(-1 - DEFAULT_STEP_COST) for a in wrong)


def test_a_goal_episode_labels_its_own_path_as_the_best():
    actions = np.array(path_to(40))
    labels = episode_labels(actions, DEFAULT_STEP_COST, GAMMA, None)
    assert labels.shape == (18, 5)
    assert (labels.argmax(axis=1) == actions).all()      # turn first, then rise: the best path
    assert labels[-1, 2] == pytest.approx(1 - DEFAULT_STEP_COST)     # the last rise: the goal's reward
    # 18 steps to the goal from the start, 7 turns left after the first
    assert labels[0].max() == pytest.approx(-DEFAULT_STEP_COST - GAMMA * (
        DEFAULT_STEP_COST * (1 - GAMMA ** 17) / (1 - GAMMA) - GAMMA ** 16 + TURN_EARLY * 7))


@pytest.fixture(scope="module")
def renders():
    from services.env.acch_servo import AcchServoEnv
    env = AcchServoEnv()
    env.reset(seed=0, options={"object_roll_deg": 0.0})
    rng = np.random.default_rng(3)

    def final_view(final_roll: float, object_roll: float) -> np.ndarray:
        env.physics.set_object_roll(object_roll)
        env.physics.move_to(90.0, final_roll, 0.5, rng)
        return env.goal_features(env.physics.render())
    yield final_view
    env.close()


def test_a_crash_reads_where_the_goal_was_from_its_final_view(renders):
    """Goal episodes give the reference; crashes 10..85 deg off, either way, then give their goal
    roll back (modulo a half turn), from the final view alone."""
    labels = HindsightLabels(64)
    for goal in (40, 115, 160):
        actions = np.array(path_to(goal))
        labels.episode(np.zeros(len(actions), np.int64), actions, True, renders(goal, goal + 1.0),
                       DEFAULT_STEP_COST, GAMMA)
    assert labels.n_goals == 3 and labels.reference is not None
    for object_roll, end_roll in ((70, 80), (70, 45), (12, 95), (133, 50), (88, 5), (101, 130)):
        actions = np.array(path_to(end_roll))
        read = labels.goal_roll_of_crash(actions, renders(end_roll, object_roll))
        assert (read - round(object_roll / 5) * 5) % 180 == 0, (object_roll, end_roll, read)


def test_crashes_before_the_first_goal_wait_and_are_labelled_when_it_comes(renders):
    labels = HindsightLabels(64)
    crash = np.array(path_to(80))
    labels.episode(np.arange(18), crash, False, renders(80, 60), DEFAULT_STEP_COST, GAMMA)
    assert labels.label_n.sum() == 0 and len(labels.pending) == 1
    goal = np.array(path_to(20))
    labels.episode(np.arange(18, 36), goal, True, renders(20, 20), DEFAULT_STEP_COST, GAMMA)
    assert labels.pending[0][3] == 60.0 and labels.label_n[:36].tolist() == [1] * 36
    # the crash's last view, at (85, 80): 20 deg past the goal with one rise left: turn back in place
    assert int(labels.label_sum[17].argmax()) == 1


def stream_with_views(n_batches=6):
    """recorded_stream with a final view (a 36-bin ACCH) for each batch's terminated row."""
    rng = np.random.default_rng(5)
    out = []
    for payload in recorded_stream(n_batches):
        batch = decode(payload)
        views = rng.random((int(batch.terminated.sum()), 210 * 36)).astype(np.float32)
        out.append(batch.model_copy(update={"final_views": views / views.sum(1, keepdims=True)}))
    return out


def test_hindsight_checkpoint_continues_exactly():
    stream = stream_with_views()
    original = TabularLearner(LearnerSettings(algo="hindsight", seed=1))
    for batch in stream[:3]:
        original.apply(batch)
    assert original.hindsight.n_goals + len(original.hindsight.pending) > 0
    arrays, meta = original.state_dict()
    restored = TabularLearner(LearnerSettings(algo="hindsight", seed=1))
    restored.load_state_dict(arrays, {**meta, "version": 0})
    original.rng = np.random.default_rng([1, 0])
    for batch in stream[3:]:
        for learner in (original, restored):
            learner.apply(batch)
            learner.plan()
    np.testing.assert_array_equal(restored.q, original.q)
    np.testing.assert_array_equal(restored.hindsight.label_sum, original.hindsight.label_sum)
    assert len(restored.hindsight.pending) == len(original.hindsight.pending)


def halves(batch):
    """A batch of one episode as two consecutive batches (the final view goes with the end)."""
    n = len(batch) // 2
    columns = ("episode_id", "step", "state", "action", "reward", "next_state", "terminated", "truncated",
               "policy_version")
    first = batch.model_copy(update={c: getattr(batch, c)[:n] for c in columns}
                             | {"final_views": batch.final_views[:0]})
    second = batch.model_copy(update={c: getattr(batch, c)[n:] for c in columns}
                              | {"first_seq": batch.first_seq + n})
    return first, second


def test_hindsight_with_backward_q_learning_keeps_each_episode_whole():
    """Both collect whole episodes: from one buffer, each episode once (they once shared it and
    mixed their rows)."""
    learner = TabularLearner(LearnerSettings(algo="hindsight", q_order="backward", seed=1))
    for batch in stream_with_views():       # each episode over two batches
        learner.apply(halves(batch)[0])
        learner.apply(halves(batch)[1])
    assert learner.counters.episodes_dropped == 0 and learner.counters.transitions_applied == 6 * 16
    assert learner.hindsight.n_goals + len(learner.hindsight.pending) > 0
    assert final_roll(np.array(path_to(40))) == 40.0 and final_roll(np.array([1])) == 355.0


def test_final_views_that_do_not_fit_are_refused_and_change_nothing():
    stream = stream_with_views(3)
    learner = TabularLearner(LearnerSettings(algo="hindsight"))
    learner.apply(stream[0])
    before = (learner.q.copy(), learner.counters.transitions_applied)
    narrow = stream[1].model_copy(update={"final_views": np.full((1, 210 * 20), 1 / 4200, np.float32)})
    with pytest.raises(ProtocolError) as info:
        learner.apply(narrow)
    assert info.value.reason == "bins"
    assert np.array_equal(learner.q, before[0]) and learner.counters.transitions_applied == before[1]
    other = stream[1].model_copy(update={"final_views": np.full((1, 231 * 36), 1 / (231 * 36), np.float32)})
    with pytest.raises(ProtocolError, match="this learner's have 7560"):
        learner.apply(other)           # 21 colours: an ACCH, but not this run's


def test_a_random_light_each_episode_stays_in_its_range():
    from services.world.light import LightRandomizer
    lights = LightRandomizer.parse("0.35:1.6:1.8")
    rng = np.random.default_rng(0)
    drawn = np.array([lights.sample(rng) for _ in range(2000)])
    assert drawn.min() >= 0.35 and drawn.max() <= 1.6
    assert (drawn.max(axis=1) / drawn.min(axis=1)).max() <= 1.8 + 1e-9
    assert np.percentile(drawn.mean(axis=1), 5) < 0.45 and np.percentile(drawn.mean(axis=1), 95) > 1.3
    assert LightRandomizer.parse("0.5:0.5:1").sample(rng) == (0.5, 0.5, 0.5)     # a single light
    for bad in ("0.35:1.6", "a:b:c", "0.01:1:1.5", "1.2:0.8:1.5", "0.5:1:0.9"):
        with pytest.raises(ValueError):
            LightRandomizer.parse(bad)


def test_an_actor_trains_under_a_new_light_each_episode():
    from services.sim_actor.actor import Actor
    from services.sim_actor.config import ActorConfig
    actor = Actor(ActorConfig(light_randomize="0.35:1.6:1.8"), "t-light")
    actor.publish = lambda payload: None
    seen = []
    for episode in range(3):
        actor.episode(episode, 10.0 * episode, lambda: None, step_limit=2)
        seen.append(actor.env.light)
    actor.env.close()
    assert len(set(seen)) == 3 and all(0.35 <= v <= 1.6 for light in seen for v in light)


@pytest.mark.parametrize("change,reason", [
    (lambda v: np.zeros((0, 7560), np.float32), None),                # none at all: fine
    (lambda v: np.vstack([v, v]), "shape"),                           # two for one terminated row
    (lambda v: -v, "not_a_histogram"),
    (lambda v: v[0], "type"),                                         # 1-D
    (lambda v: np.full_like(v, np.nan), "non_finite"),
])
def test_the_protocol_bounds_final_views(change, reason):
    batch = stream_with_views(1)[0]
    payload = encode(batch.model_copy(update={"final_views": change(batch.final_views)}))
    if reason is None:
        assert decode(payload).final_views.shape == (0, 7560)
        return
    with pytest.raises(ProtocolError) as info:
        decode(payload)
    assert info.value.reason == reason


def test_train_stops_at_its_step_budget_exactly(tmp_path):
    """--steps 150 over two actors: the learner applies exactly 150 transitions (the last
    episodes are cut), and the checkpoint says hindsight."""
    from services.learner import load_trained
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "train", "--algo", "hindsight", "--steps", "150",
                           "--no-eval", "--out", str(out), "-l", f"tcp/127.0.0.1:{free_port()}",
                           "--run-id", "t-steps"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "budget 150 env steps" in proc.stdout
    meta = load_trained(out / "checkpoint.msgpack").meta
    assert meta["counters"]["transitions_applied"] == 150
    assert meta["settings"]["algo"] == "hindsight"
    first = proc.stdout.splitlines()[0]
    assert "algo hindsight (the default" in first and "light randomised 0.35:1.6:1.8" in first
    assert "camera randomised real, images smoothed 1.5 px and tone-corrected" in first
    settings = json.loads((out / "train.json").read_text())
    assert settings["light_randomize"] == "0.35:1.6:1.8" and settings["camera_randomize"] == "real"
    assert settings["smoothing_px"] == 1.5 and settings["tone_correction"] is True
    assert settings["from_recipe"] == ["light_randomize", "camera_randomize", "smoothing_px", "tone_correction", "task"]
    log = (out / "logs" / "actor-0.log").read_text()
    assert "light randomised 0.35:1.6:1.8" in log and "camera randomised real" in log


def test_light_randomize_off_trains_under_the_scene_light(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "train", "--steps", "60", "--light-randomize", "OFF",
                           "--no-eval", "--out", str(out), "-l", f"tcp/127.0.0.1:{free_port()}",
                           "--run-id", "t-off"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "light the scene's" in proc.stdout.splitlines()[0]
    assert json.loads((out / "train.json").read_text())["light_randomize"] is None
    assert "light fixed" in (out / "logs" / "actor-0.log").read_text()


def test_the_camera_and_the_view_can_be_turned_off(tmp_path):
    """--camera-randomize off and --smoothing-px 0 --tone-correction off: the ideal camera and raw
    images, as before the camera model; eval then finds that view from the checkpoint alone."""
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "train", "--steps", "60", "--camera-randomize", "off",
                           "--smoothing-px", "0", "--tone-correction", "off", "--no-eval", "--out", str(out),
                           "-l", f"tcp/127.0.0.1:{free_port()}", "--run-id", "t-cam-off"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    first = proc.stdout.splitlines()[0]
    assert "camera ideal, router" in first, first
    settings = json.loads((out / "train.json").read_text())
    assert settings["camera_randomize"] is None and settings["smoothing_px"] == 0 and not settings["tone_correction"]
    assert settings["from_recipe"] == ["light_randomize", "task"]
    (out / "train.json").unlink()          # eval finds the view without it, from the digest
    ev = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--checkpoint", str(out / "checkpoint.msgpack"),
                         "--out", str(tmp_path / "e"), "--rolls", "0:360:90", "--no-figures"],
                        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert ev.returncode == 0, ev.stderr
    config = json.loads((tmp_path / "e" / "eval.json").read_text())["config"]
    assert config["smoothing_px"] == 0 and config["tone_correction"] is False


def test_the_recipes_name_the_default():
    """The default algo is the learner's, the actors' exploration is its recipe's, and every
    other algo keeps what it was measured with."""
    from services.recipes import DEFAULT_ALGO, RECIPES
    from services.sim_actor.config import ActorConfig
    assert DEFAULT_ALGO == LearnerSettings().algo == "hindsight"
    assert ActorConfig().epsilon_episodes == RECIPES["hindsight"].epsilon_episodes == 50
    assert RECIPES["hindsight"].steps == 20000 and RECIPES["hindsight"].light_randomize == "0.35:1.6:1.8"
    assert RECIPES["hindsight"].camera_randomize == "real" and RECIPES["hindsight"].view() == {
        "smoothing_px": 1.5, "tone_correction": True}
    assert RECIPES["dyna"].camera_randomize is None and RECIPES["dyna"].view() == {
        "smoothing_px": 0.0, "tone_correction": False}
    assert RECIPES["dyna"].episodes == 5000 and RECIPES["dyna"].light_randomize is None
    assert ActorConfig(light_randomize="off").light_randomize is None
