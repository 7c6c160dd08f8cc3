"""bench/control_rate.py: the controller's time from a camera image to an action, timed on the
env's own per-frame path (``AcchServoEnv.perceive``), with the codebook filled to a budget."""

import re
import subprocess
import sys

import numpy as np

from conftest import ROOT


def test_perceive_is_the_env_s_own_path_from_image_to_state():
    """Frames recorded from an episode and replayed through ``perceive`` after ``new_view``
    give the states the episode saw, bit for bit (the tone and light read from its first)."""
    from services.world.camera import CameraSettings
    from services.env.acch_servo import AcchServoEnv
    env = AcchServoEnv(camera=CameraSettings(read_noise=4.0, gamma=1.2), tone_correction=True, smoothing_px=1.0,
                       light=(1.3, 1.0, 0.8))
    frames, seen = [], []
    perceive = env.perceive
    env.perceive = lambda image: (frames.append(image), perceive(image))[1]
    obs, _ = env.reset(seed=3, options={"object_roll_deg": 40.0})
    seen.append(obs)
    for action in (3, 1, 3, 0, 4):
        seen.append(env.step(action)[0])
    env.perceive = perceive
    env.new_view()
    replayed = [env.perceive(image) for image in frames]
    env.close()
    assert len(replayed) == len(seen) == 6
    assert all(np.array_equal(a, b) for a, b in zip(replayed, seen))


def test_the_bench_prints_its_line(short_run):
    proc = subprocess.run([sys.executable, "bench/control_rate.py", "--checkpoint", str(short_run / "checkpoint.msgpack"),
                           "--episodes", "1", "--states", "400"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    line = proc.stdout.strip().splitlines()[-1]
    assert re.search(r"\d+ states, camera ideal, 1 core of .*servo loop p50 [\d.]+ ms, p99 [\d.]+ ms = [\d.]+ of a "
                     r"50 Hz frame \(target < 0.2: (met|MISSED)\); an episode's first frame .* dominates$", line), line


def test_the_bench_says_what_is_wrong_in_one_sentence(tmp_path):
    for argv, message in ((["--checkpoint", str(tmp_path / "none.msgpack")], "does not exist"),
                          (["--episodes", "0"], "--episodes must lie in"),
                          (["--states", "0"], "--states must lie in"),
                          (["--jpeg-quality", "500"], "jpeg")):
        proc = subprocess.run([sys.executable, "bench/control_rate.py", *argv], cwd=ROOT, capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 2 and message in proc.stderr.lower() and "Traceback" not in proc.stderr, proc.stderr
