"""The simulated world and the AcchServo-v0 environment (real MuJoCo rendering, EGL)."""

import json
import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import services.env  # noqa: F401  (registers AcchServo-v0)
from services.acch import distance
from services.env.acch_servo import ACTIONS_DEG, AcchServoEnv, roll_error_deg
from services.world.physics import KatanaPhysics


@pytest.fixture(scope="module")
def env():
    e = AcchServoEnv(joint_noise_deg=0.0)
    yield e
    e.close()


@pytest.fixture(scope="module")
def noisy_env():
    e = AcchServoEnv()
    yield e
    e.close()


def oracle_action(commanded_roll_deg, object_roll_deg):
    """Turn in place (the short way, modulo 180) toward the object roll, then rise."""
    target = 5 * round(object_roll_deg / 5)
    d = (target - commanded_roll_deg) % 180
    if d == 0:
        return 2
    return 0 if d < 90 else 1


def run_episode(env, object_roll, policy, seed=0):
    obs, info = env.reset(seed=seed, options={"object_roll_deg": object_roll})
    for _ in range(env.max_steps):
        obs, reward, terminated, truncated, info = env.step(policy(info))
        if terminated or truncated:
            return reward, info
    raise AssertionError("episode did not end")


def test_gymnasium_check_env():
    e = gym.make("AcchServo-v0")
    check_env(e.unwrapped, skip_render_check=True)
    e.close()


def test_noise_free_ik_reaches_every_grid_pose():
    physics = KatanaPhysics()
    worst_angle, worst_pos = 0.0, 0.0
    for elevation in range(0, 91, 5):
        for roll in range(0, 360, 5):
            physics.set_joints(physics.inverse_kinematics(elevation, roll))
            pose = physics.achieved_pose()
            worst_angle = max(worst_angle, abs(pose.gripper_elevation_deg - elevation),
                              roll_error_deg(pose.gripper_roll_deg, roll, 360.0))
            e = math.radians(elevation)
            want = physics.pack_centre + physics.camera_distance_m * np.array(
                [-math.cos(e), 0.0, math.sin(e)])
            got = physics.data.cam_xpos[physics._cam_id]
            worst_pos = max(worst_pos, float(np.linalg.norm(got - want)), pose.off_axis_m)
    assert worst_angle <= 0.01, f"worst angle error {worst_angle} deg"
    assert worst_pos <= 1e-3, f"worst position error {worst_pos} m"


def test_registered_env_has_the_training_rewards_and_noise():
    """gymnasium.make gives what training uses: the step cost in every reward, 0.5 deg of noise."""
    from services.task import DEFAULT_JOINT_NOISE_DEG, DEFAULT_STEP_COST, PAPER_REWARDS
    env = gym.make("AcchServo-v0")
    try:
        base = env.unwrapped
        assert base.rewards.step_cost == DEFAULT_STEP_COST == 0.03
        assert base.joint_noise_deg == DEFAULT_JOINT_NOISE_DEG == 0.5
        env.reset(seed=0, options={"object_roll_deg": 10.0})
        _, reward, terminated, truncated, _ = env.step(0)
        assert not (terminated or truncated) and reward == pytest.approx(-0.03)
    finally:
        env.close()
    paper = AcchServoEnv(rewards=PAPER_REWARDS)
    try:
        paper.reset(seed=0, options={"object_roll_deg": 10.0})
        assert paper.step(0)[1] == 0.0
    finally:
        paper.close()


@pytest.mark.parametrize("object_roll", [0, 45, 135, 270, 355])
def test_oracle_reaches_goal(env, object_roll):
    reward, info = run_episode(env, object_roll,
                               lambda i: oracle_action(i["commanded_roll_deg"], object_roll))
    assert info["outcome"] == "goal" and reward == pytest.approx(1.0 - env.rewards.step_cost)
    assert info["roll_error_deg"] < 2.5


def test_rising_straight_at_roll_90_crashes(env):
    reward, info = run_episode(env, 90.0, lambda i: 2)
    assert info["outcome"] == "crash" and reward == pytest.approx(-1.0 - env.rewards.step_cost)
    assert info["roll_error_deg"] == pytest.approx(90.0, abs=0.01)
    assert info["roll_error_360_deg"] == pytest.approx(90.0, abs=0.01)


def test_rising_straight_at_roll_180_is_a_goal_by_symmetry(env):
    reward, info = run_episode(env, 180.0, lambda i: 2)
    assert info["outcome"] == "goal" and reward == pytest.approx(1.0 - env.rewards.step_cost)
    assert info["roll_error_deg"] == pytest.approx(0.0, abs=0.01)
    assert info["roll_error_360_deg"] == pytest.approx(180.0, abs=0.01)


@pytest.mark.parametrize("object_roll,outcome", [(1.0, "goal"), (2.0, "goal"), (3.0, "crash"), (4.0, "crash"),
                                                  (181.0, "goal"), (356.0, "crash")])
def test_goal_check_tells_the_nearest_roll_step(env, object_roll, outcome):
    """Rising straight from roll 0 ends at grasp error 1, 2, 3, 4 deg: only up to 2.5 is a goal."""
    reward, info = run_episode(env, object_roll, lambda i: 2)
    assert info["outcome"] == outcome, info["goal_rotation_deg"]
    assert abs(abs(info["goal_rotation_deg"]) - info["roll_error_deg"]) < 0.3


def test_oracle_with_joint_noise_mostly_reaches_goal(noisy_env):
    rolls = [12, 58, 101, 166, 203, 247, 290, 338]
    outcomes = [run_episode(noisy_env, r, lambda i, r=r: oracle_action(i["commanded_roll_deg"], r),
                            seed=k)[1] for k, r in enumerate(rolls)]
    goals = sum(o["outcome"] == "goal" for o in outcomes)
    assert goals >= 6, [(o["object_roll_deg"], o["roll_error_deg"], o["goal_rotation_deg"]) for o in outcomes]
    assert all(o["roll_error_deg"] < 5 for o in outcomes)


def test_half_turn_views_have_equal_acch(env):
    physics = env.physics
    physics.set_object_roll(30.0)
    states = []
    for roll in (40.0, 220.0):
        physics.set_joints(physics.inverse_kinematics(90.0, roll))
        states.append(env.observe(physics.render()))
    assert distance(states[0], states[1], "l1") < 1e-3


def test_same_seed_same_episode(noisy_env):
    def episode(seed):
        obs, _ = noisy_env.reset(seed=seed, options={"object_roll_deg": 77.0})
        trace = [obs]
        for a in [0, 0, 3, 2, 4, 2, 2, 1]:
            trace.append(noisy_env.step(a)[0])
        return np.stack(trace)
    a, b, c = episode(5), episode(5), episode(6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_random_roll_when_not_given_and_info_fields(noisy_env):
    obs, info = noisy_env.reset(seed=3)
    assert obs.shape == (2100,) and obs.dtype == np.float32 and noisy_env.observation_space.contains(obs)
    assert 0 <= info["object_roll_deg"] < 360
    for key in ("gripper_elevation_deg", "gripper_roll_deg", "object_roll_deg", "roll_error_deg",
                "roll_error_360_deg", "outcome"):
        assert key in info
    assert 0 <= info["roll_error_deg"] <= 90 and 0 <= info["roll_error_360_deg"] <= 180


def test_actions_match_the_paper():
    assert ACTIONS_DEG == ((0, 5), (0, -5), (5, 0), (5, 5), (5, -5))


def test_truncation_after_max_steps():
    e = AcchServoEnv(max_steps=3)
    e.reset(seed=0, options={"object_roll_deg": 10})
    results = [e.step(0) for _ in range(3)]
    assert [r[3] for r in results] == [False, False, True]
    assert results[-1][4]["outcome"] == "timeout" and not results[-1][2]
    e.close()


def test_render_mode_rgb_array():
    e = AcchServoEnv(render_mode="rgb_array")
    e.reset(seed=0)
    frame = e.render()
    assert frame.shape == (200, 200, 3) and frame.dtype == np.uint8 and frame.std() > 10
    e.close()


@pytest.mark.parametrize("action", [5, -1, 2.5, "a", None])
def test_bad_action_is_one_clear_sentence(noisy_env, action):
    noisy_env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be an integer in 0..4"):
        noisy_env.step(action)


@pytest.mark.parametrize("roll", [float("nan"), float("inf"), "north"])
def test_bad_object_roll_is_refused(noisy_env, roll):
    with pytest.raises(ValueError, match="object_roll_deg must be"):
        noisy_env.reset(options={"object_roll_deg": roll})


def test_unknown_reset_option_is_refused(noisy_env):
    with pytest.raises(ValueError, match="unknown reset option"):
        noisy_env.reset(options={"object_rol_deg": 3})


def test_scene_palette_is_cached_on_disk(env):
    # every process loads the same palette file, keyed by the scene's content
    again = AcchServoEnv()
    assert again.palette_path == env.palette_path and again.palette.digest == env.palette.digest
    assert env.palette_path.is_file() and env.palette.n_colors == 20
    again.close()


def test_bad_gl_backend_is_one_sentence(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "render", "--out", str(tmp_path / "v.png")],
                          capture_output=True, text=True, env={"MUJOCO_GL": "bogus", "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 2
    assert "MUJOCO_GL='bogus'" in proc.stderr and "Traceback" not in proc.stderr


def test_render_command_writes_png(tmp_path):
    out = tmp_path / "view.png"
    subprocess.run([sys.executable, "-m", "services.cli", "render", "--object-roll", "30",
                    "--elevation", "45", "--out", str(out)], check=True, capture_output=True)
    import cv2
    assert cv2.imread(str(out)).shape == (200, 200, 3)


def after(*actions):
    """The controller's record of its turns in place after ``actions``."""
    from services.task.actions import InPlace

    in_place = InPlace()
    for action in actions:
        in_place = in_place.after(action)
    return in_place


def test_greedy_controller_rules():
    from services.task.actions import MAX_TURNS_IN_PLACE, InPlace, greedy_action, must_rise

    q = [1.0, 0.9, 0.1, 0.0, 0.2]
    assert greedy_action(q) == 0
    assert greedy_action(q, after(*[0] * MAX_TURNS_IN_PLACE)) == 4   # enough turning in place: rise
    assert greedy_action(q, rise=True) == 4              # the steps left are needed for rising
    assert must_rise(82, 100, 0.0) and not must_rise(81, 100, 0.0) and must_rise(99, 100, 85.0)
    assert after(0, 0, 3, 1) == InPlace(1, -1, False, offset=-1)    # a rise starts a new count
    # turning back once is allowed (an overshoot's correction), a second time is not
    assert greedy_action(q, after(0, 0)) == 0 and greedy_action([0.9, 1.0, 0, 0, 0], after(0, 0)) == 1
    assert after(0, 1).turned_back and greedy_action(q, after(0, 1)) == 4   # not back to +5 again: rise
    assert greedy_action([1.0, 0.5, 0.1, 0.0, 0.2], after(1, 0)) == 0      # on in the corrected way
    assert greedy_action([0.1, 1.0, 0.1, 0.3, 0.2], after(1, 0)) == 3      # never -5 again: the best rise
    assert after(0, 1, 2) == InPlace()                   # each elevation may correct once
    # a rise does not turn back the way the rise before it turned: the next best action instead
    assert greedy_action([0.1, 0.0, 0.3, 0.2, 1.0], after(3)) == 2
    assert greedy_action([0.1, 0.0, 0.3, 0.2, 1.0], after(4)) == 4 == greedy_action([0.1, 0.0, 0.3, 0.2, 1.0], after(3, 2))
    assert greedy_action([0.9, 0.0, 0.3, 0.2, 1.0], after(3)) == 0    # turning on in place is allowed
    # ... but the rise that ends at the top is the table's best: no rise follows it to alternate with
    assert greedy_action([0.9, 0.0, 0.3, 0.2, 1.0], after(3), last_rise=True) == 4


def test_the_trained_controllers_last_rise_is_its_tables_best():
    """The tea box's held-out roll 11.5 (paper task, seed 0), as its table had it at elevation 85
    after rising with a turn of -5: rise+5 (the goal) was refused as undoing the last rise; the
    controller turned in place until the loop rule made it rise, and crashed 11.1 deg off."""
    from services.evaluation.policy import GreedyPolicy
    from services.learner import Trained
    from services.task.actions import InPlace

    class Table:           # one state, its row at elevation 85
        def match(self, acch, among=None):
            return 0, 0.0

        def row(self, state, elevation_deg):
            return 0

    policy = GreedyPolicy(Trained(Table(), np.array([[0.92, 0.87, -1.03, 0.97, -1.03]]), {}))
    after_a_turning_rise = InPlace(rose_turning=-1)
    assert policy.decide(None, after_a_turning_rise, elevation_deg=85.0)["action"] == 3
    assert policy.decide(None, after_a_turning_rise, elevation_deg=80.0)["action"] == 0   # a rise follows: as before


def test_the_trained_controller_goes_back_to_the_best_rise_rather_than_rise_where_it_stands():
    """The tea box's held-out roll 169.5 (paper task, seed 4) at elevation 85, as its table had
    each pose: rise+5 valued 0.57 at the first; the views after it valued rising less; wanting to
    turn back a second time, the loop rule rose from the last pose (10.3 deg off). The trained
    controller goes back to the first pose and takes its rise+5 (the goal, 0.65 deg)."""
    from services.task.actions import InPlace, greedy_action

    rows = {0: [0.9202, 0.8783, -0.63, 0.57, -1.03], 1: [0.908, 0.9191, 0.5489, -1.03, -0.6089],
            -1: [0.9102, 0.8108, -1.03, -1.03, -1.03]}
    second_view_of_0 = [0.9078, 0.9158, 0.4048, -0.8996, -0.5952]

    def run(remember: bool):
        in_place, offset, seen, taken = InPlace(), 0, set(), []
        for _ in range(12):
            q = rows[offset] if offset not in seen or offset != 0 else (rows[0] if taken[-1:] == [0] else second_view_of_0)
            seen.add(offset)
            action = greedy_action(q, in_place, no_rise_into_crash=True, last_rise=True)
            taken.append(action)
            in_place = in_place.after(action, q, last_rise=True) if remember else in_place.after(action)
            if action not in (0, 1):
                return taken
            offset += 1 if action == 0 else -1
        raise AssertionError(f"no rise after {taken}")

    assert run(remember=False) == [0, 1, 1, 2]         # the loop rule: rise where it stands
    assert run(remember=True) == [0, 1, 1, 0, 3]       # back to the first pose, and its rise+5
    # nothing better behind it: the loop rule's rise stands
    assert greedy_action(rows[0], InPlace(2, -1, True, best=(-2.0, 0, 2)), no_rise_into_crash=True) == 3


@pytest.mark.parametrize("seed", [0, 1])
def test_the_trained_controllers_way_back_ends_every_elevation(seed):
    """Whatever the Q-values say, with the trained controller's record (the Q-values it acted on)
    no pose of an elevation is visited a fourth time, two rises in a row never turn opposite
    ways, and every episode reaches the top within the step limit."""
    from services.task.actions import ACTIONS_DEG, InPlace, greedy_action, must_rise

    rng = np.random.default_rng(seed)
    for _ in range(300):
        q_by_pose, in_place, elevation, roll, visits, previous = {}, InPlace(), 0.0, 0.0, {(0.0, 0.0): 1}, None
        for step in range(60):
            q = q_by_pose.setdefault((elevation, roll, visits[(elevation, roll)]), rng.normal(size=5))   # a new view each visit
            last = elevation + 5.0 >= 90.0
            action = greedy_action(q, in_place, must_rise(step, 60, elevation), no_rise_into_crash=True, last_rise=last)
            assert (previous, action) not in ((3, 4), (4, 3)) or last
            in_place, previous = in_place.after(action, q, last), action
            elevation, roll = elevation + ACTIONS_DEG[action][0], roll + ACTIONS_DEG[action][1]
            visits[(elevation, roll)] = visits.get((elevation, roll), 0) + 1
            assert visits[(elevation, roll)] <= 3
            if elevation >= 90.0:
                break
        assert elevation >= 90.0


def test_the_trained_controller_turns_rather_than_rise_into_an_expected_crash():
    from services.task.actions import MAX_TURNS_IN_PLACE, greedy_action

    crash = [-1.1, -1.2, -1.0, -1.05, -1.3]     # every action expects a crash; the rise least
    assert greedy_action(crash) == 2 and greedy_action(crash, no_rise_into_crash=True) == 0
    assert greedy_action([0.2, 0.1, 0.5, 0.3, 0.0], no_rise_into_crash=True) == 2   # a rise expecting a goal
    assert greedy_action(crash, rise=True, no_rise_into_crash=True) == 2     # the steps left are for rising
    assert greedy_action(crash, after(*[0] * MAX_TURNS_IN_PLACE), no_rise_into_crash=True) == 2
    # the turn in place obeys the turning rules: not back a second time, on the corrected way yes
    assert greedy_action(crash, after(1, 0, 0), no_rise_into_crash=True) == 0
    assert greedy_action([-1.2, -1.1, -1.0, -1.3, -1.3], after(0, 1), no_rise_into_crash=True) == 1
    # wanting to turn back a second time: that rule's rise stands
    assert greedy_action([-1.0, -1.2, -1.1, -1.3, -1.3], after(0, 1), no_rise_into_crash=True) == 2


@pytest.mark.parametrize("no_rise_into_crash", [False, True])
def test_the_greedy_controller_visits_no_pose_three_times(no_rise_into_crash):
    """Whatever the Q-values say, at one elevation no commanded roll is visited a third time."""
    from services.task.actions import ACTIONS_DEG, InPlace, greedy_action

    rng = np.random.default_rng(0)
    for _ in range(300):
        q_by_roll = {}
        in_place, elevation, roll, visits = InPlace(), 0.0, 0.0, {(0.0, 0.0): 1}
        for _ in range(60):
            q = q_by_roll.setdefault((elevation, roll), rng.normal(size=5))   # one view per pose
            action = greedy_action(q, in_place, no_rise_into_crash=no_rise_into_crash)
            in_place = in_place.after(action)
            elevation, roll = elevation + ACTIONS_DEG[action][0], roll + ACTIONS_DEG[action][1]
            visits[(elevation, roll)] = visits.get((elevation, roll), 0) + 1
            assert visits[(elevation, roll)] <= 2


def test_the_greedy_controller_never_undoes_a_rising_turn():
    """Whatever the Q-values say, two rises in a row never turn opposite ways (3 then 4 or 4 then
    3): rising, the arm's roll never dithers."""
    from services.task.actions import InPlace, greedy_action

    rng = np.random.default_rng(1)
    for _ in range(300):
        in_place, previous = InPlace(), None
        for _ in range(40):
            action = greedy_action(rng.normal(size=5), in_place)
            assert (previous, action) not in ((3, 4), (4, 3))
            in_place, previous = in_place.after(action), action


VECTOR_ROLLOUT = """
import json, sys
import gymnasium as gym, numpy as np
import services.env  # registers AcchServo-v0

def rollout(mode):
    envs = gym.make_vec("AcchServo-v0", num_envs=2, vectorization_mode=mode)
    try:
        obs, info = envs.reset(seed=7, options={"object_roll_deg": 30.0})
        frames = [obs]
        for _ in range(3):
            obs, reward, terminated, truncated, info = envs.step(np.array([2, 0]))
            frames.append(obs)
        assert obs.shape == (2, 2100) and reward.shape == (2,) and np.allclose(obs.sum(axis=1), 1, atol=1e-4)
        return np.stack(frames), info["gripper_roll_deg"]
    finally:
        envs.close()

first, rolls = rollout(sys.argv[1])
again, rolls_again = rollout(sys.argv[1])
print(json.dumps({"same": bool(np.array_equal(first, again) and np.array_equal(rolls, rolls_again)),
                  "envs_differ": bool(not np.array_equal(first[:, 0], first[:, 1]))}))
"""


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_vector_envs_run_and_seeding_reproduces(mode):
    """gymnasium.make_vec, both modes, in a fresh interpreter as a user's program would be (the
    async workers fork it): two envs, and the same seed gives the same episodes."""
    proc = subprocess.run([sys.executable, "-c", VECTOR_ROLLOUT, mode], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.splitlines()[-1])
    assert result == {"same": True, "envs_differ": True}
