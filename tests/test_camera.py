"""The camera model (services/world/camera.py), the mount and the placement: each effect
seeded and reproducible, with the statistics it claims, and every flag's one-sentence error."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from services.world.camera import CameraRandomizer, CameraSettings, apply, to_flags

GREY = np.full((200, 200, 3), 128, np.uint8)


def test_the_ideal_camera_is_the_render_itself():
    rng = np.random.default_rng(0)
    assert apply(GREY, CameraSettings(), rng) is GREY
    assert CameraSettings().is_ideal and not CameraSettings(read_noise=1).is_ideal


def test_noise_is_seeded_and_reproducible():
    camera = CameraSettings(read_noise=6, shot_noise_e=2000, motion_blur_px=4)
    a = apply(GREY, camera, np.random.default_rng(5))
    assert np.array_equal(a, apply(GREY, camera, np.random.default_rng(5)))
    assert not np.array_equal(a, apply(GREY, camera, np.random.default_rng(6)))


@pytest.mark.parametrize("sigma", [2.0, 4.0, 10.0])
def test_read_noise_has_its_sigma(sigma):
    out = apply(GREY, CameraSettings(read_noise=sigma), np.random.default_rng(1)).astype(float)
    assert out.std() == pytest.approx(math.sqrt(sigma ** 2 + 1 / 12), rel=0.03)   # + rounding to 8 bits
    assert abs(out.mean() - 128) < 0.1


def test_shot_noise_grows_with_the_signal():
    """Poisson: variance = mean electrons, so sigma (in 1/255) = 255 sqrt(level / full well)."""
    for level in (64, 192):
        image = np.full((200, 200, 3), level, np.uint8)
        out = apply(image, CameraSettings(shot_noise_e=1000), np.random.default_rng(2)).astype(float)
        assert out.std() == pytest.approx(255 * math.sqrt(level / 255 / 1000), rel=0.05)


def test_shot_and_read_noise_add_as_one_gaussian():
    """Drawn as one normal of variance shot^2 + read^2 (services/world/sensor.py): the same
    distribution as two independent draws."""
    image = np.full((200, 200, 3), 128, np.uint8)
    out = apply(image, CameraSettings(shot_noise_e=1000, read_noise=6), np.random.default_rng(3)).astype(float)
    expected = math.sqrt(255 ** 2 * (128 / 255) / 1000 + 6 ** 2 + 1 / 12)
    assert out.std() == pytest.approx(expected, rel=0.03) and abs(out.mean() - 128) < 0.15


def test_the_sensors_normals_are_standard_normal():
    """The ziggurat's draws: moments, tail shares and a Kolmogorov-Smirnov distance against the
    normal CDF, over 2 million of them."""
    from services.world.sensor import normals

    z = normals(12345, 2_000_000)
    assert abs(z.mean()) < 0.003 and abs(z.std() - 1.0) < 0.002
    assert abs((z ** 4).mean() - 3.0) < 0.03
    for k in (1, 2, 3, 4):
        assert (np.abs(z) > k).mean() == pytest.approx(math.erfc(k / math.sqrt(2)), rel=0.05 if k < 4 else 0.3)
    zs = np.sort(z[::4])
    cdf = 0.5 * (1 + np.array([math.erf(v / math.sqrt(2)) for v in zs[::50]]))
    empirical = (np.arange(len(zs))[::50] + 0.5) / len(zs)
    assert np.abs(cdf - empirical).max() < 1.63 / math.sqrt(len(zs))
    assert not np.array_equal(normals(1, 100), normals(2, 100))


@pytest.mark.parametrize("gamma", [0.7, 1.4, 2.2])
def test_the_tone_curve_is_the_rounded_power(gamma):
    """Read off thresholds, the level is rint(255 v ^ (1 / gamma)) for every level in."""
    levels = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, axis=2)
    out = apply(levels, CameraSettings(gamma=gamma), np.random.default_rng(0))[..., 0].ravel().astype(int)
    exact = np.rint(255 * (np.arange(256) / 255.0) ** (1 / gamma)).astype(int)
    assert np.abs(out - exact).max() <= 1 and (out == exact).mean() > 0.99


def test_defocus_blur_has_its_sigma():
    """A step edge blurred: its derivative is the Gaussian, whose spread is the sigma."""
    image = np.zeros((61, 61, 3), np.uint8)
    image[:, 30:] = 255
    row = apply(image, CameraSettings(defocus_px=2.0), np.random.default_rng(0))[30, :, 0].astype(float)
    weights = np.diff(row) / np.diff(row).sum()
    centre = (weights * np.arange(60)).sum()
    assert math.sqrt((weights * (np.arange(60) - centre) ** 2).sum()) == pytest.approx(2.0, rel=0.1)


def test_motion_blur_draws_a_streak_of_its_length():
    image = np.zeros((61, 61, 3), np.uint8)
    image[30, 30] = 255
    out = apply(image, CameraSettings(motion_blur_px=9), np.random.default_rng(3))[..., 0]
    ys, xs = np.nonzero(out)
    assert math.hypot(xs.max() - xs.min(), ys.max() - ys.min()) == pytest.approx(9, abs=2.5)


def test_jpeg_costs_what_its_quality_says():
    from services.world.physics import KatanaPhysics
    physics = KatanaPhysics()
    physics.set_joints(physics.inverse_kinematics(60.0, 20.0))
    view = physics.render()
    physics.close()
    errors = {q: np.abs(apply(view, CameraSettings(jpeg_quality=q), np.random.default_rng(0)).astype(float)
                        - view).mean() for q in (30, 70, 95)}
    assert errors[30] > errors[70] > errors[95] > 0


def test_tone_exposure_white_balance_and_vignetting():
    rng = np.random.default_rng(0)
    out = apply(GREY, CameraSettings(gamma=2.0), rng)
    assert abs(int(out[0, 0, 0]) - round(255 * (128 / 255) ** 0.5)) <= 1
    assert apply(GREY, CameraSettings(exposure=1.5), rng)[0, 0, 0] == 192
    wb = apply(GREY, CameraSettings(white_balance=(1.25, 0.75)), rng)[0, 0]
    assert tuple(wb) == (160, 128, 96)
    vig = apply(np.full((201, 201, 3), 200, np.uint8), CameraSettings(vignetting=0.5), rng)[..., 1]
    assert vig[100, 100] == 200 and vig[0, 0] == 100


def test_the_mount_moves_the_view_not_the_gripper():
    from services.world.physics import KatanaPhysics
    physics = KatanaPhysics()
    physics.set_joints(physics.inverse_kinematics(60.0, 20.0))
    before, pose = physics.render(), physics.achieved_pose()
    physics.set_mount(2.0, 3.0)
    after = physics.render()
    assert physics.achieved_pose() == pose                 # the grasp is the gripper's, not the camera's
    assert np.abs(after.astype(int) - before).mean() > 1.0
    physics.set_mount(0.0, 0.0)
    assert np.array_equal(physics.render(), before)
    physics.close()


def test_a_misplaced_pack_is_off_the_optical_axis():
    from services.world.physics import KatanaPhysics
    physics = KatanaPhysics()
    physics.set_joints(physics.inverse_kinematics(60.0, 20.0))
    physics.set_placement((15.0, -8.0))
    assert physics.achieved_pose().off_axis_m == pytest.approx(math.hypot(15, 8) / 1000, rel=0.2)
    assert physics.achieved_pose().gripper_roll_deg == pytest.approx(20.0)
    physics.close()


def test_the_env_takes_a_camera_and_keeps_its_goal_image_nominal():
    from services.env.acch_servo import AcchServoEnv
    env = AcchServoEnv(camera={"read_noise": 4, "mount_tilt_deg": 1}, placement_offset_mm=(10, 0))
    ideal = AcchServoEnv()
    assert np.array_equal(env.goal_image(30.0), ideal.goal_image(30.0))
    obs, _ = env.reset(seed=1, options={"object_roll_deg": 30.0})
    assert np.abs(obs - ideal.reset(seed=1, options={"object_roll_deg": 30.0})[0]).sum() > 0.01
    with pytest.raises(ValueError):
        AcchServoEnv(camera={"jpeg_quality": 101})
    with pytest.raises(ValueError):
        AcchServoEnv(placement_offset_mm=(200, 0))
    env.close()
    ideal.close()


def test_the_randomizer_stays_within_a_real_cells_levels():
    rng = np.random.default_rng(0)
    randomizer = CameraRandomizer.parse("real")
    seen = [randomizer.sample(rng) for _ in range(300)]
    assert all(c.read_noise <= 10 and c.defocus_px <= 1.5 and (c.jpeg_quality == 0 or c.jpeg_quality >= 50)
               and 0.7 <= c.gamma <= 1.4 and c.mount_tilt_deg <= 2 and math.hypot(*p) <= 20 for c, p in seen)
    assert sum(c.is_ideal for c, _ in seen) < 10
    with pytest.raises(ValueError):
        CameraRandomizer.parse("sometimes")


def test_train_passes_the_camera_on_as_flags():
    camera = CameraSettings(read_noise=4, white_balance=(1.1, 0.9), jpeg_quality=70)
    assert to_flags(camera, (20, 0)) == ["--read-noise", "4", "--jpeg-quality", "70", "--white-balance", "1.1,0.9",
                                         "--placement-offset-mm", "20,0"]


BAD_CAMERA_FLAGS = [
    (["--read-noise", "-1"], "--read-noise"),
    (["--jpeg-quality", "101"], "--jpeg-quality"),
    (["--gamma", "0"], "--gamma"),
    (["--white-balance", "3,1"], "--white-balance: the red and blue gains must each lie in 0.5..2"),
    (["--placement-offset-mm", "150,0"], "--placement-offset-mm must be X,Y in mm within 100 mm"),
    (["--mount-tilt-deg", "20"], "--mount-tilt-deg"),
]


@pytest.mark.parametrize("command,argv,message",
                         [("eval", *case) for case in BAD_CAMERA_FLAGS]      # every flag on one command,
                         + [(c, *BAD_CAMERA_FLAGS[k]) for c in ("render", "train", "actor") for k in (1, 4)])  # the others share it
def test_camera_flags_are_one_sentence(command, argv, message, tmp_path):
    extra = {"eval": ["--checkpoint", str(tmp_path / "none"), "--out", str(tmp_path / "o")],
             "render": ["--out", str(tmp_path / "v.png")], "train": ["--out", str(tmp_path / "r")],
             "actor": ["--run-id", "x"]}[command]
    proc = subprocess.run([sys.executable, "-m", "services.cli", command, *extra, *argv], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_the_tone_curve_is_read_from_the_image():
    """The env's tone read recovers a camera's gamma within one step of its grid, and leaves the
    ideal camera's images exactly as they were."""
    from services.env.acch_servo import AcchServoEnv
    env, plain = AcchServoEnv(tone_correction=True), AcchServoEnv()
    obs, _ = env.reset(seed=1, options={"object_roll_deg": 100.0})
    assert env._tone == 1.0 and np.array_equal(obs, plain.reset(seed=1, options={"object_roll_deg": 100.0})[0])
    for gamma in (0.7, 1.4):
        env.set_camera(CameraSettings(gamma=gamma))
        env.reset(seed=1, options={"object_roll_deg": 100.0})
        assert abs(math.log(env._tone / gamma)) < 0.1, (gamma, env._tone)
    env.close()
    plain.close()


def test_an_unsure_tone_curve_is_read_again_from_later_views():
    """One view can fit a brighter curve with one cast as well as a darker one with another:
    the decision waits for more views, and of near-equal fits takes the gentlest. Under gamma 1.4
    the pack's blue face at elevation 0, roll 167, fits 0.66 (and a warm cast) best; the views
    read after settle on the truth, and the ideal camera's first view settles at once."""
    from services.acch.constancy import PaletteConstancy
    decide = PaletteConstancy.decide_tone
    assert decide({0.6: 0.80, 1.0: 2.0, 1.3: 0.86}, 2) == (0.6, False)        # a rival bends the other way
    assert decide({0.6: 0.80, 0.9: 0.82, 1.0: 2.0, 1.3: 1.8}, 2) == (0.9, True)  # near-equal: the gentlest
    assert decide({0.6: 0.40, 1.0: 1.0, 1.3: 0.9}) == (0.6, False)           # a curve: from two views
    assert decide({0.6: 0.95, 1.0: 1.0, 1.3: 0.97}) == (1.0, True)           # none clearly better
    from services.env.acch_servo import AcchServoEnv
    env = AcchServoEnv(camera=CameraSettings(gamma=1.4), smoothing_px=1.5, tone_correction=True, joint_noise_deg=0.0)
    env.reset(seed=0, options={"object_roll_deg": 167.0})
    assert not env._tone_settled and env._tone < 1.0, env._tone
    for _ in range(12):
        env.step(2)      # rise straight
    assert env._tone_settled and env._tone_reads > 1 and abs(math.log(env._tone / 1.4)) < 0.1, env._tone
    env.set_camera(None)
    env.reset(seed=0, options={"object_roll_deg": 167.0})
    assert env._tone_settled and env._tone == 1.0 and env._tone_reads == 1
    env.close()


def test_the_view_settings_are_part_of_what_states_are_labelled_with(short_run, tmp_path):
    """Smoothing and tone correction change every label: a checkpoint trained with the default's
    (1.5 px, tone corrected) is refused by an eval told to use raw images, in one sentence naming
    the flags; without the flags eval finds the view itself."""
    from services.env.acch_servo import AcchServoEnv
    plain, smoothed = AcchServoEnv(), AcchServoEnv(smoothing_px=1.5, tone_correction=True)
    assert plain.view_digest == plain.palette.digest != smoothed.view_digest
    plain.close()
    smoothed.close()
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--checkpoint",
                           str(short_run / "checkpoint.msgpack"), "--out", str(tmp_path / "e"), "--smoothing-px", "0"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--smoothing-px and --tone-correction it was trained with" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert json.loads((short_run / "eval" / "eval.json").read_text())["config"]["smoothing_px"] == 1.5
    bad = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--checkpoint", str(short_run / "checkpoint.msgpack"),
                          "--out", str(tmp_path / "e2"), "--smoothing-px", "9"], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 2 and "--smoothing-px" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("camera", [dict(read_noise=8.0), dict(jpeg_quality=60), dict(gamma=0.8, read_noise=4.0),
                                    dict(defocus_px=1.2, motion_blur_px=2.0)])
def test_the_goal_check_sees_the_right_view_through_a_real_camera(camera):
    """The right roll through a noisy, compressed or toned camera is still judged a goal (its
    coherence with the goal image stays high although its L1 distance grows), one roll step
    off is not, and neither is another face."""
    from services.env.acch_servo import AcchServoEnv
    env = AcchServoEnv(camera=CameraSettings(**camera), smoothing_px=1.5, tone_correction=True, joint_noise_deg=0.0)
    judged = {}
    for offset, elevation in ((0.0, 90.0), (5.0, 90.0), (90.0, 90.0), (0.0, 50.0)):
        env.reset(seed=1, options={"object_roll_deg": 33.0})
        env.elevation_deg, env.roll_deg = elevation, 33.0 + offset
        env._move()
        rotation, _, coherence = env.goal_comparison(env._image, 33.0)
        judged[(offset, elevation)] = (env.goal_check.is_goal(rotation, coherence), round(coherence, 3))
    env.close()
    assert [v[0] for v in judged.values()] == [True, False, False, False], judged


@pytest.mark.parametrize("camera", [dict(gamma=0.76, exposure=0.87, motion_blur_px=1.2),
                                    dict(white_balance=(1.07, 1.03), exposure=1.1, vignetting=0.22, shot_noise_e=9000.0),
                                    dict(exposure=0.85, gamma=1.11, white_balance=(1.05, 0.89), defocus_px=0.2,
                                         shot_noise_e=2000.0)])
def test_the_goal_image_is_seen_through_the_episodes_camera(camera):
    """The tea box's mostly white top, through a camera that tones, tints or blurs: the goal
    check compares with the reference this camera records (its lens, response and stream, no
    noise), read with the episode's own correction, so the right roll is judged a goal (against
    the render read on its own it was not, in each of these cameras), one roll step off is not,
    nor half its symmetry (45 deg) off."""
    from services.env.acch_servo import AcchServoEnv
    env = AcchServoEnv(object="tea-box", camera=CameraSettings(**camera), smoothing_px=1.5, tone_correction=True,
                       joint_noise_deg=0.0)
    judged = {}
    for roll in (10.0, 120.0):
        for offset in (0.0, 5.0, 45.0):
            env.reset(seed=1, options={"object_roll_deg": roll})
            env.elevation_deg, env.roll_deg = 90.0, env.goal_rolls(roll)[0] + offset
            env._move()
            rotation, _, coherence = env.goal_comparison(env._image, roll)
            judged[(roll, offset)] = (env.goal_check.is_goal(rotation, coherence), round(rotation, 2), round(coherence, 3))
    assert np.array_equal(env.reference_of(env.goal_image(10.0)),
                          env.reference_of(env.goal_image(10.0))), "a reference draws no noise"
    env.close()
    assert [v[0] for v in judged.values()] == [True, False, False] * 2, judged


def test_the_light_is_read_from_the_image_as_the_labels_see_it():
    """A sensor's read noise on the tea box's mostly white start views: read from the raw image
    the light came out about 2.8x too dark (median of 12 rolls, bench/objects.py); read from the
    smoothed image, as the labels see it, there is no light to correct."""
    from services.env.acch_servo import AcchServoEnv
    env = AcchServoEnv(object="tea-box", camera=CameraSettings(read_noise=6.0), smoothing_px=1.5, tone_correction=True)
    for roll in (0.0, 100.0, 230.0):
        env.reset(seed=int(roll), options={"object_roll_deg": roll})
        assert np.abs(np.asarray(env._gains)[:3] - 1.0).max() < 0.1, (roll, env._gains)
    env.close()


def test_the_nominal_cell_is_only_borrowed():
    """The goal image, the tone-trust check and the derived tolerance look at the nominal cell
    (``KatanaPhysics.nominal_cell``); the arm, the object's roll, the mount, the placement and
    the light are as they were afterwards, and so is the camera's image."""
    from services.env.acch_servo import AcchServoEnv
    env = AcchServoEnv(object="hex-tin", camera={"mount_tilt_deg": 1.5, "mount_offset_mm": 2.0},
                       placement_offset_mm=(8.0, -5.0), light=(0.7, 0.9, 1.2))
    env.reset(seed=3, options={"object_roll_deg": 47.0})
    env.elevation_deg, env.roll_deg = 40.0, 15.0
    env._move()
    physics = env.physics
    before = (physics.joints(), physics.mount, physics.placement_offset_mm, physics.light, physics.render())
    env.goal_image(130.0)
    with physics.nominal_cell(scene_light=True):
        assert physics.mount == (0.0, 0.0) and physics.placement_offset_mm == (0.0, 0.0)
        assert physics.light == (1.0, 1.0, 1.0)
        physics.set_object_roll(200.0)
    after = (physics.joints(), physics.mount, physics.placement_offset_mm, physics.light, physics.render())
    assert np.array_equal(before[0], after[0]) and before[1:4] == after[1:4]
    assert np.array_equal(before[4], after[4]), "the object is back at its roll, the camera sees what it saw"
    env.close()
