"""Illumination: the light option, the colour constancy's invariance, and a trained
controller evaluated under other lights."""

import json
import subprocess
import sys

import numpy as np
import pytest

from services.acch.constancy import IDENTITY
from services.processes import ROOT
from services.env.acch_servo import AcchServoEnv

# (object roll, elevation, gripper roll): views spread over the pose space
POSES = [(0, 0, 0), (50, 20, 10), (113, 45, 80), (200, 60, 150), (290, 75, 30), (340, 85, 170), (30, 90, 30),
         (160, 35, 120)]
# inside the ranges a controller is held to (each multiplier 0.35..1.6, channel ratios up to 1.8)
CASTS = {"warm": (1.1, 0.85, 0.6), "cool": (0.7, 0.9, 1.26), "greenish": (0.8, 1.3, 0.8),
         "dim": (0.35, 0.35, 0.35), "bright": (1.6, 1.6, 1.6), "cool and dim": (0.35, 0.45, 0.63)}
MAX_CHANGED = 0.03        # the share of the disk's pixels whose label may differ from the default light's
MAX_CHANGED_BRIGHTER = 0.15   # brighter neutral light: lit faces clamp, so it is often left uncorrected
                              # (the damped intensity absorbs most of it, as before)


@pytest.fixture(scope="module")
def envs():
    default, lit = AcchServoEnv(joint_noise_deg=0.0), AcchServoEnv(joint_noise_deg=0.0)
    yield default, lit
    default.close()
    lit.close()


def _view(env, pose):
    roll, elevation, gripper = pose
    env.physics.set_object_roll(roll)
    env.physics.set_joints(env.physics.inverse_kinematics(elevation, gripper))
    return env.physics.render()


def test_the_default_light_is_left_exactly_as_it_was(envs):
    default, _ = envs
    for pose in POSES:
        image = _view(default, pose)
        assert np.array_equal(default.constancy.estimate(image), IDENTITY)
        assert np.array_equal(default.labels(image), default.palette.labels(image))


@pytest.mark.parametrize("name", list(CASTS))
def test_a_view_under_a_cast_keeps_its_labels(envs, name):
    default, lit = envs
    lit.set_light(CASTS[name])
    mask = default.mask
    changed, uncorrected = [], []
    for pose in POSES:
        reference = default.palette.labels(_view(default, pose))[mask]
        image = _view(lit, pose)
        changed.append(np.mean(lit.labels(image)[mask] != reference))
        uncorrected.append(np.mean(lit.palette.labels(image)[mask] != reference))
    assert max(changed) <= (MAX_CHANGED_BRIGHTER if name == "bright" else MAX_CHANGED), (name, np.round(changed, 3))
    assert np.mean(changed) <= MAX_CHANGED, (name, np.round(changed, 3))
    if name not in ("dim", "bright"):    # brightness alone was mostly absorbed before, casts were not
        assert np.mean(uncorrected) > 0.3, (name, np.round(uncorrected, 3))


def test_light_option_errors_are_one_sentence(tmp_path):
    for argv in (["render", "--light", "1,x,1", "--out", str(tmp_path / "v.png")],
                 ["render", "--light", "1,1", "--out", str(tmp_path / "v.png")],
                 ["eval", "--checkpoint", str(tmp_path / "none.msgpack"), "--out", str(tmp_path / "o"),
                  "--light", "0,1,1"]):
        proc = subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=ROOT, capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert "--light" in proc.stderr and "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1


def test_render_writes_the_view_under_a_light(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "render", "--elevation", "60", "--light",
                           "1.1,0.85,0.6", "--out", str(tmp_path / "warm.png")], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0 and "light 1.1,0.85,0.6" in proc.stdout
    import cv2
    warm = cv2.imread(str(tmp_path / "warm.png"))[..., ::-1].reshape(-1, 3).mean(axis=0)
    assert warm[0] > warm[2]          # red over blue: the cast is in the picture


@pytest.fixture(scope="module")
def trained_under_one_light(tmp_path_factory):
    """A controller trained in process under the scene's light alone and the ideal camera, raw
    images (so colour constancy is what carries it to other lights), 1,500 env steps of the
    default rule on the paper's task (its episodes end on the 5-deg grid, so two that end alike end
    exactly alike), seed 0: bit-reproducible, so the figures below are this code's every time."""
    from services.in_process import connected_actor, train_steps
    from services.learner import checkpoint
    from services.learner.core import LearnerSettings, TabularLearner
    learner = TabularLearner(LearnerSettings(seed=0))
    actor = connected_actor(learner, "t-one-light", 0, light_randomize=None, camera_randomize=None,
                            smoothing_px=0.0, tone_correction=False, task="paper")   # ends on the paper's grid
    train_steps(actor, 1500, 0)
    actor.env.close()
    arrays, meta = learner.state_dict()
    path = tmp_path_factory.mktemp("one-light") / checkpoint.CHECKPOINT_NAME
    checkpoint.save(path, arrays, {**meta, "version": 1})
    return path


def _eval(checkpoint_path, tmp_path, light, constancy="palette"):
    out = tmp_path / f"{constancy}-{light}"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "eval", "--checkpoint",
                           str(checkpoint_path), "--out", str(out), "--rolls", "0:360:15",
                           "--light", light, "--color-constancy", constancy, "--no-figures"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "eval.json").read_text())
    assert report["config"]["light"] == [float(v) for v in light.split(",")]
    assert report["config"]["color_constancy"] == constancy
    assert report["reached_top_rate"] == 1.0
    return [r["final_roll_deg"] for r in report["per_roll"]]


def test_a_trained_controller_under_a_warm_and_a_dim_light(trained_under_one_light, tmp_path):
    """Same noise seeds: under a warm cast the controller's episodes end where they end under
    the default light far more often with colour constancy than without; under a dim light at
    least as often. (A short-trained controller has few, far-apart states, so a label here and
    there still moves some episodes: the full check is bench/illumination.py's.)"""
    default = _eval(trained_under_one_light, tmp_path, "1,1,1")

    def same(light, constancy):
        return sum(abs(a - b) < 1e-6 for a, b in zip(default, _eval(trained_under_one_light, tmp_path, light,
                                                                    constancy)))
    warm_cc, warm_none = same("1.1,0.85,0.6", "palette"), same("1.1,0.85,0.6", "none")
    assert warm_cc >= warm_none + 3, (warm_cc, warm_none)      # measured: 3 vs 0 of 12, 6 vs 0
    assert same("0.35,0.35,0.35", "palette") >= same("0.35,0.35,0.35", "none")
