"""The precise task (``AcchServoPrecise-v0``): the object anywhere within the arm's room around its
place, centred from the image on the way up, the grasp pose to a fraction of a roll step at the
top; the pose figures the field reports; the flags' errors. The paper's task keeps its contract."""

import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import services.env  # noqa: F401  (registers the two envs)
from conftest import ROOT
from services.env.acch_servo import AcchServoEnv
from services.env.precise import FINE_TRIES
from services.evaluation.grasp import pose_figures


def rise_at(env, roll_deg: float):
    """An approach a perfect coarse controller would make: turn to ``roll_deg`` (a grid roll),
    then rise straight to the top; the last step's info."""
    while True:
        d = ((roll_deg - env.roll_deg + 90.0) % 180.0) - 90.0
        action = 0 if d > 2.5 else (1 if d < -2.5 else 2)
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info


@pytest.fixture(scope="module")
def precise():
    env = AcchServoEnv(task="precise", joint_noise_deg=0.0)
    yield env
    env.close()


def test_the_two_tasks_have_their_own_ids_and_the_papers_keeps_its_contract():
    paper, anywhere = gym.make("AcchServo-v0"), gym.make("AcchServoPrecise-v0")
    _, info = paper.reset(seed=0, options={"object_roll_deg": 10.0})
    assert paper.unwrapped.task == "paper" and "position_error_mm" not in info
    assert paper.unwrapped.physics.layout.placement_radius_m == 0.0
    _, info = anywhere.reset(seed=0)
    assert anywhere.unwrapped.task == "precise" and anywhere.unwrapped.placement_radius_mm == 40.0
    assert math.hypot(*info["placement_offset_mm"]) <= 40.0 and "position_error_mm" in info
    paper.close()
    anywhere.close()


@pytest.mark.parametrize("offset", [(30.0, 0.0), (0.0, -30.0), (-21.2, 21.2)])
def test_the_arm_centres_on_an_object_30_mm_off_its_place_from_the_image(precise, offset):
    """Seeded, noise-free: the object 30 mm off; after the approach the arm aims within a few mm
    of where it stands, from the images alone (its aim starts at the object's place)."""
    _, info = precise.reset(seed=3, options={"object_roll_deg": 40.0, "placement_offset_mm": offset})
    assert info["placement_offset_mm"] == offset
    info = rise_at(precise, 40.0)
    assert math.dist(info["aim_mm"], offset) < 1.5, (info["aim_mm"], offset)
    assert info["position_error_mm"] < 1.5 and info["aligned"]


@pytest.mark.parametrize("object_roll", [32.5, 123.7, 271.2])
def test_the_fine_phase_turns_the_fraction_of_a_roll_step_the_grid_leaves(precise, object_roll):
    """Object rolls between the grid's steps: the approach ends at the nearest grid roll (up to
    2.5 deg off); the fine phase, reading the view against the goal image, ends within a tenth of
    a degree and a millimetre (no joint noise), in a command or two."""
    precise.reset(seed=5, options={"object_roll_deg": object_roll, "placement_offset_mm": (12.0, -9.0)})
    info = rise_at(precise, round(object_roll / 5.0) * 5.0)
    assert info["roll_error_deg"] < 0.15 and info["position_error_mm"] < 1.0, info
    assert 1 <= info["fine_steps"] <= 2 and info["aligned"]


def test_with_joint_noise_the_fine_phase_corrects_until_the_image_says_the_pose_is_right():
    """Each command draws its own joint noise; the fine phase stops when the view is within
    0.5 deg and 2.5 mm of the goal: every episode that says it is aligned ends near it."""
    env = AcchServoEnv(task="precise")
    rows = []
    for seed in range(6):
        env.reset(seed=seed, options={"object_roll_deg": 17.0 + 53.0 * seed})
        info = rise_at(env, round((17.0 + 53.0 * seed) / 5.0) * 5.0)
        rows.append(info)
    env.close()
    aligned = [r for r in rows if r["aligned"]]
    assert aligned and all(r["roll_error_deg"] < 1.0 and r["position_error_mm"] < 4.0 for r in aligned), rows
    assert all(r["fine_steps"] <= FINE_TRIES for r in rows)


def test_the_pose_figures_of_known_final_poses():
    rows = [{"error_deg": 0.2, "position_error_mm": 1.0}, {"error_deg": 0.9, "position_error_mm": 6.0},
            {"error_deg": 1.5, "position_error_mm": 2.0}, {"error_deg": 0.5, "position_error_mm": 12.0}]
    figures = pose_figures(rows)
    assert figures["converged"] == {"1deg_5mm": 0.25, "1deg_10mm": 0.5}
    assert figures["max_position_mm"] == 12.0 and figures["mean_position_mm"] == pytest.approx(5.25)


def test_the_position_error_of_a_known_pose(precise):
    """Straight above, aimed exactly at the object 20 mm off its place: 0 mm; aimed 5 mm beside
    it: 5 mm."""
    physics = precise.physics
    physics.set_placement((20.0, 0.0))
    physics.move_to(90.0, 0.0, aim_mm=(20.0, 0.0))
    assert physics.grasp_offset_m() * 1000 < 0.01
    physics.move_to(90.0, 0.0, aim_mm=(20.0, 5.0))
    assert physics.grasp_offset_m() * 1000 == pytest.approx(5.0, abs=0.05)


@pytest.mark.parametrize("kwargs,message", [
    ({"task": "precise", "placement_radius_mm": 55.0}, "placement_radius_mm must be a number of mm in 0..40"),
    ({"task": "precise", "placement_radius_mm": float("nan")}, "placement_radius_mm"),
    ({"task": "paper", "placement_radius_mm": 10.0}, "in the paper task: none"),
    ({"task": "sideways"}, "task must be one of paper, precise"),
])
def test_the_envs_bad_settings_are_one_sentence(kwargs, message):
    with pytest.raises(ValueError, match=message):
        AcchServoEnv(**kwargs)


def test_a_placement_beyond_the_arms_room_is_refused_by_the_env(precise):
    with pytest.raises(ValueError, match="beyond the 40 mm the arm can aim within"):
        precise.reset(seed=0, options={"placement_offset_mm": (35.0, 30.0)})


@pytest.mark.parametrize("argv,message", [
    (["train", "--placement-radius-mm", "55"], "--placement-radius-mm 55 is beyond the 40 mm the arm can aim within"),
    (["train", "--placement-radius-mm", "wide"], "--placement-radius-mm: invalid"),
    (["train", "--task", "paper", "--placement-radius-mm", "10"], "is for --task precise"),
    (["train", "--task", "sideways"], "--task: invalid choice"),
    (["actor", "--placement-radius-mm", "-3"], "--placement-radius-mm"),
])
def test_the_flags_bad_values_are_one_sentence(argv, message, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_the_precise_targets_follow_the_floor_eval_reports():
    """Where the floor (the true pose, one noisy command) lies above a roll target the bound is
    1.2x the floor's; position p95 and max within 1.3x the floor's; the converged share at least
    0.95x the floor's where that is below 95%. Without a floor, the fixed targets."""
    from services.evaluation.targets import meets, missed
    floor = {"mean_error_deg": 0.6, "p95_error_deg": 1.28, "max_error_deg": 1.8, "p95_position_mm": 6.5,
             "max_position_mm": 8.2, "converged": {"1deg_10mm": 0.92, "1deg_5mm": 0.8}}
    report = {"task": "precise", "mean_error_deg": 0.6, "p95_error_deg": 1.3, "max_error_deg": 2.0,
              "p95_position_mm": 8.0, "max_position_mm": 10.0, "converged": {"1deg_10mm": 0.9, "1deg_5mm": 0.8},
              "reached_top_rate": 1.0, "floor": floor}
    assert meets(report), missed(report)
    worse = {**report, "max_position_mm": 11.0, "converged": {"1deg_10mm": 0.85, "1deg_5mm": 0.8}}
    assert missed(worse) == ["position max 11.00 > 10.66 mm", "converged within 1 cm and 1 deg 85.0% < 87.4%"]
    alone = {k: v for k, v in report.items() if k != "floor"}
    assert missed(alone) == ["mean 0.60 > 0.5 deg", "p95 1.30 > 1.2 deg", "converged within 1 cm and 1 deg 90.0% < 95.0%"]


def test_a_top_of_stripes_fixes_no_shift_along_them_and_a_textured_top_every_shift(precise):
    """The fine phase corrects a shift only where the goal image can see one: along stripes that
    run out of view it says nothing (the cereal box's top), a printed top fixes both directions."""
    from services.servo.alignment import unseen_shift
    mask = precise.mask
    stripes = np.zeros((200, 200, 3), np.uint8)
    stripes[:, :] = np.where((np.arange(200) // 12) % 2 == 0, 200, 40)[None, :, None]   # vertical stripes
    direction = unseen_shift(stripes, mask)
    assert direction is not None and abs(direction[1]) > 0.99, direction    # down the image: along them
    turned = np.ascontiguousarray(np.transpose(stripes, (1, 0, 2)))
    assert abs(unseen_shift(turned, mask)[0]) > 0.99
    assert unseen_shift(precise.goal_image(30.0), mask) is None              # the milk pack's top


def test_the_first_alignment_is_not_fooled_by_a_top_that_looks_alike_half_a_turn():
    """A narrow box's outline looks alike turned half a turn, and the photometric ranking of the
    start turns puts that turn first for many views (the spice box, seeded joint noise): ECC from
    there settles at a shift that is not the object's (p95 4.0 mm off the truth's, here). From the
    best start and the best one far from it, the better correlation wins."""
    env = AcchServoEnv(object="spice-box", task="precise")
    rng = np.random.default_rng(0)
    errors = []
    for seed, (roll, x, y) in enumerate([(252.5, -21.5, 18.2), (60.5, -17.7, 31.2), (84.5, -12.8, -27.9),
                                         (10.0, 0.0, 0.0), (140.0, 25.0, 5.0)]):
        env.reset(seed=seed, options={"object_roll_deg": roll, "placement_offset_mm": (x, y)})
        goal, goal_roll = env.servo.goal_image(), env.goal_rolls(roll)[0]
        for _ in range(30):
            env.roll_deg, env.elevation_deg = goal_roll + rng.uniform(-2, 2), 90.0
            env.servo.aim_mm = np.array([x, y]) + rng.uniform(-4, 4, 2)
            image = env.read_as_the_episode(env._command_and_see())
            read = env.servo._residual(image, goal, env.object.symmetry_deg)
            errors.append(np.inf if read is None else abs(read[1] - env.physics.grasp_offset_m() * 1000.0))
    env.close()
    assert np.percentile(errors, 95) < 1.5, np.round(sorted(errors)[-10:], 2)


def test_the_middle_of_an_object_is_read_between_its_two_ends_or_bounded_where_the_edge_cuts_one():
    """``middle_along``: halfway between the object's two ends along a direction, over the whole
    image; where the image's edge cuts one end, halfway between the other and the edge, and the
    way the middle may lie farther; None where the edge cuts both; a stray patch away from the
    centre is not it."""
    import cv2

    from services.servo.centring import Background, middle_along
    background = Background(np.array([True, False]))       # label 0: the empty cell, 1: the object
    labels = np.zeros((200, 200), np.uint8)
    diagonal = (1 / math.sqrt(2), 1 / math.sqrt(2))
    box = cv2.boxPoints(((99.5 + 14.0, 99.5 + 14.0), (220.0, 60.0), 45.0)).astype(np.int32)   # 220 x 60, 20 px along off
    cv2.fillPoly(labels, [box], 1)
    labels = labels.astype(np.intp)
    labels[5:15, 170:190] = 1                                # a stray patch
    middle, beyond = middle_along(labels, background, diagonal)
    assert middle == pytest.approx(math.hypot(14.0, 14.0), abs=1.5) and beyond == 0
    cut = np.zeros_like(labels)
    cut[70:130, :] = 1                                       # a strip across the whole image
    assert middle_along(cut, background, (1.0, 0.0)) is None
    middle, beyond = middle_along(cut, background, (0.0, 1.0))
    assert middle == pytest.approx(0.0, abs=1.0) and beyond == 0
    one = np.zeros_like(labels)
    one[70:130, 40:] = 1                                     # its right end runs past the image's edge
    middle, beyond = middle_along(one, background, (1.0, 0.0))
    assert middle == pytest.approx((40.0 + 199.0) / 2.0 - 99.5, abs=1.0) and beyond == 1
    middle, beyond = middle_along(one, background, (-1.0, 0.0))
    assert middle == pytest.approx(-((40.0 + 199.0) / 2.0 - 99.5), abs=1.0) and beyond == -1


def test_a_top_that_runs_out_of_view_is_centred_along_it_from_the_images_diagonal():
    """The cereal box's top of two stripes is longer than the camera's disk at the grasp pose, so
    its view there fixes no shift along it; the fine phase turns the camera until that direction
    lies along the image's diagonal, reads the top's two ends there, and aims at their middle.
    Seeded joint noise, a perfect coarse approach: every episode within 8 mm and 1 deg (before:
    up to 10.7 mm, the approach's centring left as it was along the stripes)."""
    env = AcchServoEnv(object="cereal-box", task="precise")
    rows = []
    for seed, (roll, x, y) in enumerate([(4.2, 3.6, 37.3), (21.3, -21.1, 2.4), (181.6, -22.7, -13.5),
                                         (95.0, 10.0, -30.0), (300.0, 0.0, 0.0), (140.0, 30.0, 20.0)]):
        env.reset(seed=seed, options={"object_roll_deg": roll, "placement_offset_mm": (x, y)})
        rows.append(rise_at(env, round(env.goal_rolls(roll)[0] / 5.0) * 5.0))
    env.close()
    positions = [r["position_error_mm"] for r in rows]
    assert max(positions) < 8.0 and np.mean(positions) < 5.0, np.round(positions, 1)
    assert all(r["roll_error_deg"] < 1.0 and 2 <= r["fine_steps"] <= FINE_TRIES + 2 for r in rows), rows


def test_a_top_whose_end_runs_past_the_images_corner_is_still_centred_along_it():
    """The cereal box's precise seed 4, held-out roll 17.5, replayed command by command (its
    episode seed, its approach's actions): the approach left the top 7 mm off along its stripes;
    at the image's diagonal one end ran past the image's edge, and the aim stayed: 12.9 mm off at
    the end. The end in view and the edge bound the middle: the aim moves at least that far."""
    from services.recipes import DEFAULT_ALGO, RECIPES
    env = AcchServoEnv(object="cereal-box", task="precise", **RECIPES[DEFAULT_ALGO].view())
    env.reset(seed=534095829, options={"object_roll_deg": 17.5})
    for action in [3, 3, 3, 3, 2, 4, 2, 3, 2, 2, 4, 2, 3, 2, 2, 4, 2, 0, 1, 0, 2]:
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    env.close()
    assert terminated and info["commanded_elevation_deg"] == 90.0, info
    assert info["position_error_mm"] < 8.0 and info["roll_error_deg"] < 1.5, info


def test_ecc_failing_from_a_start_on_a_top_of_stripes_tries_again_turned():
    """On a top of stripes running out of view ECC's Hessian is near singular: from some start
    turns it meets NaN (here the cereal box's first view at the top of a seeded episode, from
    turns of 0, 0.05 and 0.5 deg). A start it fails from is tried again slightly turned."""
    from services.servo.alignment import align
    env = AcchServoEnv(object="cereal-box", task="precise")
    env.reset(seed=1032, options={"object_roll_deg": 4.245849195302109})      # placed (3.6, 37.3) mm off
    env.roll_deg = 5.0
    for _ in range(17):
        env.step(2)
    seen = []
    env.servo.fine = lambda image: seen.append(image.copy()) or image          # the view the phase starts from
    env.step(2)
    found = [align(seen[0], env.servo.goal_image(), env.mask, [start]) for start in (0.0, 0.05, 0.5)]
    env.close()
    assert all(f is not None and f.score > 0.95 for f in found), found
    assert max(f.rotation_deg for f in found) - min(f.rotation_deg for f in found) < 0.2, found


@pytest.mark.parametrize("view_file, expected_deg, gains", [
    ("cereal-box-fine-view.png", 0.0, (1.0, 1.0, 1.0, 0.0)),
    ("cereal-box-fine-view-turned.png", 180.0, (0.95887, 0.85044, 0.58743, 0.95525))])
def test_an_alignment_that_runs_off_is_no_alignment(view_file, expected_deg, gains):
    """On a top of stripes ECC can run off and still report a high correlation. Two views of the
    cereal box at its goal pose, each the fine phase's third (its precise seed 2; saved as
    rendered, with the goal image and the light's gains the episode read them with):

    * 0.2 deg and 6 mm off (training roll 87): from the turn the last command left (none) ECC
      ran to 159 deg, the goal's centre 867 px away (the disk's radius: 100), correlation 0.999,
      and the phase turned the arm 21 deg off. A shift that puts the two disks apart, where the
      goal fixes one, is no alignment (``FAR_SHIFT``).
    * 0.25 deg and 0.7 mm off (held-out roll 166.5): ECC ran 35 deg from 180, correlation 0.997,
      and the phase ended 14.7 mm off. A turn farther from what the last command left than its
      noise can make is no alignment (``SLIP_DEG``).

    Either way the phase centres on the object and reads the next view afresh. Along the stripes
    any shift stays allowed (the goal fixes none there: ``test_a_top_that_runs_out_of_view_...``)."""
    import cv2

    from services.recipes import DEFAULT_ALGO, RECIPES
    view, goal = (np.ascontiguousarray(cv2.imread(str(ROOT / "tests" / "data" / name))[..., ::-1])
                  for name in (view_file, "cereal-box-goal.png"))
    env = AcchServoEnv(object="cereal-box", task="precise", **RECIPES[DEFAULT_ALGO].view())   # as it trained
    env.reset(seed=0, options={"object_roll_deg": 0.0, "placement_offset_mm": (0.0, 0.0)})
    env.roll_deg, env.elevation_deg = env.goal_rolls(0.0)[0], 90.0       # the arm at the top
    env._command_and_see()
    env._gains = np.array(gains)
    read = env.servo._residual(view, goal, env.object.symmetry_deg, expected_deg=expected_deg)
    env.close()
    assert read is None or (abs(read[0]) < 2.0 and read[1] < 15.0), read


def test_a_view_that_aligns_poorly_is_read_for_neither_turn_nor_shift(monkeypatch):
    """Below ``TRUST_SCORE`` the fine phase makes no turn and aims from the object's pixels, not
    from the warp: here every alignment's correlation is taken as poor and its shift as 10 px off
    (a poor alignment's shift led a pose 1.3 mm off to 25 mm off, the cereal box's seed 3); the
    pose the approach left stays within a few millimetres and its roll unturned."""
    from dataclasses import replace

    from services.env import precise as module
    real = module.align

    def poor(*args, **kwargs):
        found = real(*args, **kwargs)
        return None if found is None else replace(found, score=module.TRUST_SCORE - 0.1,
                                                  offset_px=(found.offset_px[0] + 10.0, found.offset_px[1]))
    monkeypatch.setattr(module, "align", poor)
    env = AcchServoEnv(task="precise", joint_noise_deg=0.0)
    env.reset(seed=3, options={"object_roll_deg": 42.0, "placement_offset_mm": (10.0, -5.0)})
    info = rise_at(env, 40.0)
    env.close()
    assert info["position_error_mm"] < 3.0 and not info["aligned"], info
    assert abs(info["roll_error_deg"] - 2.0) < 0.2, info          # the grid's roll, unturned
