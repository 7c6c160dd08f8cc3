"""Any textured object: the built-ins, a user's own folder, the goal modulo each grasp's
symmetry, the checkpoint's record of its object, and every bad folder as one sentence."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "objects"


def cli(*argv, timeout=120):
    return subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_the_milk_pack_scene_is_the_one_every_earlier_checkpoint_was_trained_in():
    """Objects are chosen now, but the default scene's files are byte for byte what they were
    (so its palette, and every checkpoint labelled with it, still match)."""
    from services.world.physics import KatanaPhysics, scene_digest
    assert scene_digest() == "1489af6aa5d5effe"
    physics = KatanaPhysics()
    assert physics.camera_distance_m == 0.20 and tuple(physics.pack_centre) == pytest.approx((0.31, 0.0, -0.11))
    physics.close()


def test_every_built_in_object_stands_in_view_and_within_reach():
    """Seven objects that differ in size, top, texture and footprint: each laid out so the arm
    reaches every elevation, filling a fair part of the view from the side and from above, its
    goal rolls spaced by its grasp's symmetry."""
    from services.world.builtin_objects import BUILT_IN, builtin
    from services.world.physics import ARM_GEOM_GROUP, KatanaPhysics
    assert len(BUILT_IN) >= 6
    symmetries = {builtin(name).symmetry_deg for name in BUILT_IN}
    assert {180.0, 90.0, 60.0} <= symmetries
    sizes = [builtin(name).size_m for name in BUILT_IN]
    assert max(s[2] for s in sizes) / min(s[2] for s in sizes) > 2.5          # small to large
    for name in BUILT_IN:
        physics = KatanaPhysics(object=name)
        for elevation in (0.0, 45.0, 90.0):
            physics.set_object_roll(30.0)
            physics.set_joints(physics.inverse_kinematics(elevation, 0.0))
            pose = physics.achieved_pose()
            assert pose.gripper_elevation_deg == pytest.approx(elevation, abs=1e-6)
            assert pose.camera_distance_m == pytest.approx(physics.camera_distance_m, abs=1e-6)
            assert pose.off_axis_m < 1e-6
            rgb = physics.render().astype(int)
            geom = physics.model.geom("pack").id          # the object's pixels: those it hides
            physics.model.geom_group[geom] = ARM_GEOM_GROUP
            unlike = np.abs(rgb - physics.render()).sum(axis=-1) > 30
            physics.model.geom_group[geom] = 0
            assert unlike.mean() > 0.12, (name, elevation, unlike.mean())
        physics.close()


def test_the_goal_and_the_error_follow_the_grasp_symmetry():
    """A hexagonal tin grasps across any pair of flats: three gripper rolls in a half turn are
    the goal, and the error is the distance to the nearest; the view at each is judged goal."""
    from services.env.acch_servo import AcchServoEnv
    env = AcchServoEnv(object="hex-tin", joint_noise_deg=0.0)
    assert env.goal_rolls(40.0) == [40.0, 100.0, 160.0]
    assert env.roll_error(100.0, 40.0) == (0.0, 60.0)
    assert env.roll_error(75.0, 40.0)[0] == pytest.approx(25.0)
    physics = env.physics
    for gripper_roll, goal in ((100.0, True), (160.0, True), (220.0, True), (130.0, False)):
        physics.set_object_roll(40.0)
        physics.set_joints(physics.inverse_kinematics(90.0, gripper_roll))
        rotation, _, coherence = env.goal_comparison(physics.render(), 40.0)
        assert env.goal_check.is_goal(rotation, coherence) == goal, (gripper_roll, rotation, coherence)
    env.close()


def test_hindsight_knows_the_goal_modulo_the_grasp_symmetry():
    """The relabelling counts turns to the nearest grasp; goal views of different grasps are
    turned into line before they are averaged into the reference, and a crash's final view is
    read against it modulo the symmetry."""
    from services.learner.hindsight import HindsightLabels, _turns
    from services.env.acch_servo import AcchServoEnv
    assert _turns(65.0, 0.0) == 13 and _turns(65.0, 0.0, 60.0) == 1
    env = AcchServoEnv(object="hex-tin", joint_noise_deg=0.0)
    labels = HindsightLabels(period=60.0)
    for gripper_roll in (40.0, 100.0, 160.0):        # goals at each of the three grasps
        labels.episode(np.zeros(18, np.int64), np.full(18, 2), True,
                       env.goal_features(env.goal_image(40.0, gripper_roll)), 0.03, 0.98)
    assert labels.n_goals == 3
    for gripper_roll, turned in ((50.0, 10.0), (95.0, -5.0), (170.0, 10.0), (105.0, 5.0), (135.0, -25.0)):
        view = env.goal_features(env.goal_image(40.0, gripper_roll))
        found = labels.goal_roll_of_crash(np.full(18, 2), view)     # a crash that rose straight to roll 0
        assert found == pytest.approx(-turned % 360.0, abs=1e-6), (gripper_roll, found)
    env.close()


@pytest.mark.parametrize("name", ["tea-box", "milk-pack"])
def test_a_built_in_objects_calibration_is_what_the_env_derives(name):
    """A built-in object carries its goal tolerance, whether the tone read is trusted on it and
    the codebook's harmonic, as the env derives them for a user's object (under the default
    view; the tea box is the one where the tone read is off and the codebook reads the second
    harmonic, the milk pack the one where all is as it always was)."""
    from services.world.builtin_objects import CALIBRATION, builtin
    from services.env.acch_servo import AcchServoEnv
    env = AcchServoEnv(object=builtin(name, calibrated=False), smoothing_px=1.5, tone_correction=True)
    assert (env.goal_check.tolerance_deg, env.tone_trusted(), env.state_harmonic()) == CALIBRATION[name]
    env.close()


@pytest.mark.parametrize("folder", ["flask"])
def test_a_users_own_object_renders_and_steps(folder, tmp_path):
    """The README's textured OBJ in mm with a flat label side: render draws it, and the Gymnasium
    env steps on it (the box by six face images is the README's commands', run by test_docs)."""
    import gymnasium as gym
    import services.env  # noqa: F401 - registers AcchServo-v0
    proc = cli("render", "--object", str(EXAMPLES / folder), "--elevation", "90", "--out", str(tmp_path / "v.png"))
    assert proc.returncode == 0 and folder in proc.stdout, proc.stderr
    env = gym.make("AcchServo-v0", object=str(EXAMPLES / folder))
    obs, info = env.reset(seed=0, options={"object_roll_deg": 20.0})
    assert obs.shape == (2100,) and abs(obs.sum() - 1) < 1e-4
    obs, reward, *_ = env.step(2)
    assert env.unwrapped.object.name == folder and env.unwrapped.object.source == str(EXAMPLES / folder)
    env.close()


def _folder(tmp_path: Path, spec: dict | str, copy: str = "flask") -> Path:
    folder = tmp_path / "obj"
    shutil.copytree(EXAMPLES / copy, folder)
    (folder / "object.json").write_text(spec if isinstance(spec, str) else json.dumps(spec))
    return folder


FLASK = {"name": "flask", "mesh": "flask.obj", "texture": "flask.png", "size_m": [0.09, 0.04, 0.14],
         "grasp_axis": [0, 1, 0]}


@pytest.mark.parametrize("change,message", [
    ("missing", "no such file"),
    ("{not json", "cannot be read as JSON"),
    ({**FLASK, "grasp_axis": [1, 1, 0]}, "is not a unit vector (its length is 1.414)"),
    ({**FLASK, "grasp_axis": [0, 0, 1]}, "must be horizontal"),
    ({**FLASK, "grasp_axis": "y"}, "grasp_axis must be a list of 3 numbers"),
    ({**FLASK, "symmetry_deg": 50}, "symmetry_deg must be one of"),
    ({**FLASK, "size_m": [90, 40, 140]}, "a size in mm? divide by 1000"),
    ({**FLASK, "size_m": [0.27, 0.12, 0.42]}, "is too large for the arm"),
    ({**FLASK, "size_m": [0.09, 0.09, 0.14]}, "its proportions x:y:z are"),
    ({**FLASK, "texture": "none.png"}, "none.png: no such file"),
    ({**FLASK, "texture": "object.json"}, "cannot be read as an image"),
    ({**FLASK, "mesh": "flat.obj"}, "a face without texture coordinates"),
    ({**FLASK, "mesh": "flask.stl"}, "must name a Wavefront OBJ file"),
    ({**FLASK, "colour": "red"}, "unknown field(s) colour"),
    ({"name": "b", "box_m": [0.1, 0.05, 0.1], "faces": {"front": "f.png"}, "grasp_axis": [0, 1, 0]},
     "faces must map each of front, back, left, right, top, bottom"),
])
def test_a_bad_object_folder_is_one_sentence_naming_the_file(change, message, tmp_path):
    """Each problem with an object folder: ObjectError (a UsageError: one sentence, exit 2 on
    the command line), naming the file."""
    from services.world.objects import ObjectError
    from services.world.physics import checked_object
    folder = _bad_folder(tmp_path, change)
    with pytest.raises(ObjectError) as caught:
        checked_object(str(folder))
    assert message in str(caught.value) and str(folder) in str(caught.value)
    assert len(str(caught.value).splitlines()) == 1


def _bad_folder(tmp_path: Path, change) -> Path:
    if change == "missing":
        return tmp_path / "nowhere"
    folder = _folder(tmp_path, change)
    (folder / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 1\nf 1 2 3\n")
    return folder


@pytest.mark.parametrize("command", ["train", "render", "actor", "eval"])
def test_every_command_refuses_a_bad_object_before_it_starts(command, tmp_path):
    """train, render, actor and eval: exit 2, one line naming the file, no traceback, and train
    makes no run folder (nothing started)."""
    folder = _bad_folder(tmp_path, {**FLASK, "grasp_axis": [1, 1, 0]})
    extra = {"train": ["--out", str(tmp_path / "run")], "render": ["--out", str(tmp_path / "v.png")],
             "actor": ["--run-id", "x"],
             "eval": ["--checkpoint", str(tmp_path / "none.msgpack"), "--out", str(tmp_path / "e")]}[command]
    proc = cli(command, *extra, "--object", str(folder))
    assert proc.returncode == 2 and "is not a unit vector" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "run").exists()


def test_a_checkpoint_records_its_object_and_eval_refuses_another(short_run, tmp_path):
    """The learner records the object its transitions were of (from the actors' batches); eval
    takes it by default and refuses another in one sentence, as it refuses another palette; a
    learner refuses a batch of another object."""
    from protocol.messages import ProtocolError, decode
    from services.in_process import connected_actor, train_steps
    from services.learner import checkpoint, load_trained
    from services.learner.core import LearnerSettings, TabularLearner
    from services.world.builtin_objects import builtin
    trained = load_trained(short_run / "checkpoint.msgpack")
    assert trained.object["name"] == "milk-pack" and trained.object["digest"] == builtin("milk-pack").digest
    refused = cli("eval", "--checkpoint", str(short_run / "checkpoint.msgpack"), "--out", str(tmp_path / "e"),
                  "--object", "tea-box")
    assert refused.returncode == 2 and "trained on object milk-pack" in refused.stderr, refused.stderr
    assert "--object milk-pack" in refused.stderr and len(refused.stderr.strip().splitlines()) == 1

    learner = TabularLearner(LearnerSettings(algo="hindsight", seed=0))
    actor = connected_actor(learner, "obj", 0, object="spice-box")
    train_steps(actor, 60, 0)
    assert learner.task_object["name"] == "spice-box" and learner.task_object["symmetry_deg"] == 180.0
    arrays, meta = learner.state_dict()
    run = tmp_path / "spice"
    run.mkdir()
    checkpoint.save(run / checkpoint.CHECKPOINT_NAME, arrays, {**meta, "version": 1})
    proc = cli("eval", "--checkpoint", str(run / checkpoint.CHECKPOINT_NAME), "--out", str(run / "eval"),
               "--rolls", "0:360:180", "--workers", "1", "--no-figures", timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert json.loads((run / "eval" / "eval.json").read_text())["config"]["object"]["name"] == "spice-box"

    other = connected_actor(TabularLearner(LearnerSettings(algo="hindsight", seed=0)), "obj", 1, object="milk-pack")
    sent = []
    other.publish = sent.append
    train_steps(other, 30, 0)
    with pytest.raises(ProtocolError, match="transitions of object milk-pack"):
        learner.apply(decode(sent[0]))


def test_the_codebook_reads_rotations_from_the_harmonic_the_objects_top_carries(tmp_path):
    """The tea box's square white top carries its rotation in the second angular harmonic: its
    actors say so in every batch, the learner takes it with the object, its codebook and every
    replica read with it, a checkpoint keeps it, and a batch read with another is refused."""
    from protocol.messages import ProtocolError, decode, encode
    from services.acch import Codebook
    from services.in_process import connected_actor, train_steps
    from services.learner import checkpoint, load_trained
    from services.learner.core import LearnerSettings, TabularLearner
    from services.learner.service import LearnerService
    from services.sim_actor.replica import Replica

    learner = TabularLearner(LearnerSettings(algo="hindsight", seed=0))
    actor = connected_actor(learner, "harm", 0, object="tea-box")
    assert actor.env.state_harmonic() == 2 and actor.replica.codebook.harmonic == 2
    sent = []
    publish = actor.publish
    actor.publish = lambda payload: (sent.append(payload), publish(payload))
    train_steps(actor, 60, 0)
    assert decode(sent[0]).state_harmonic == 2
    assert learner.task_object["state_harmonic"] == 2 and learner.codebook.harmonic == 2 and learner.codebook.size

    # every state matches as a codebook built with that harmonic matches it, not as the first's
    rows, probe = learner.codebook.acchs, learner.codebook.acchs[-1]
    fresh = Codebook(rows.shape[1], harmonic=2, acchs=rows[:-1])
    assert fresh.match(probe) != Codebook(rows.shape[1], harmonic=1, acchs=rows[:-1]).match(probe)
    changed = Codebook(rows.shape[1], harmonic=1, acchs=rows[:-1])
    changed.set_rule(changed.metric, changed.threshold, changed.budget, 2)     # the stored harmonics read afresh
    assert changed.match(probe) == fresh.match(probe)

    # a replica follows the learner's broadcast rule
    service = LearnerService.__new__(LearnerService)
    service.learner, service.run_id, service.incarnation = learner, "harm", "inc1"
    replica = Replica("harm", rows.shape[1])
    for message in service.codebook_messages():
        assert message.harmonic == 2
        replica.on_codebook(encode(message))
    assert replica.codebook.harmonic == 2 and replica.codebook.size == learner.codebook.size

    # a checkpoint keeps it
    arrays, meta = learner.state_dict()
    path = tmp_path / checkpoint.CHECKPOINT_NAME
    checkpoint.save(path, arrays, {**meta, "version": 1})
    assert load_trained(path).codebook.harmonic == 2
    resumed = TabularLearner(LearnerSettings(algo="hindsight", seed=0))
    resumed.load_state_dict(*checkpoint.load(path))
    assert resumed.codebook.harmonic == 2

    # the same object's transitions read with the first harmonic are not this learner's
    with pytest.raises(ProtocolError, match="codebook harmonic 1") as info:
        learner.apply(decode(sent[-1]).model_copy(update={"state_harmonic": 1, "first_seq": 10**6}))
    assert info.value.reason == "task_mismatch"
    with pytest.raises(ValueError, match="codebook harmonic"):
        Codebook(2100, harmonic=0)


def test_check_object_says_before_training_whether_an_object_can_be_learned():
    """``acch-servo check-object``: one sentence per finding of the task; exit 0 for an object it
    passes (the milk pack, the default's precise task), 1 for one it fails, with why and what
    would help: for the paper's task a plain top over textured sides (the views either side of
    the goal are one state), for the precise task a plain square box declared by half turns (its
    fine phase finds the goal half the time: nothing tells a quarter turn apart)."""
    passed = cli("check-object", "milk-pack", timeout=300)
    assert passed.returncode == 0, passed.stderr
    lines = passed.stdout.strip().splitlines()
    assert len(lines) == 4 and all(line.startswith("ok ") for line in lines[:3])
    assert lines[0].startswith("ok   the fine phase: after approaches that end within 10 deg of the goal")
    assert "milk-pack can be learned to every target of the precise task" in lines[-1]
    failed = cli("check-object", str(EXAMPLES / "blank-top"), "--task", "paper", "--json", timeout=300)
    assert failed.returncode == 1, failed.stderr
    assert "MISS which way to turn" in failed.stdout and "another grasp axis" in failed.stdout
    report = json.loads(failed.stdout.strip().splitlines()[-1])
    assert report["object"] == "blank-top" and report["task"] == "paper" and report["limits"]["goal_sides_apart"] < 1.0
    assert [f["ok"] for f in report["findings"]] == [False, True, False, True, True]   # its plain top: texture, which way
    cube = cli("check-object", str(EXAMPLES / "plain-cube"), "--json", timeout=300)
    assert cube.returncode == 1, cube.stderr
    assert "MISS the fine phase: after approaches that end anywhere" in cube.stdout
    report = json.loads(cube.stdout.strip().splitlines()[-1])
    assert report["limits"]["fine_converged"] < 0.85 and report["findings"][0]["ok"] is False


def test_check_objects_findings_follow_the_task():
    """The paper's task: five findings. The precise task: the fine phase after where the learned
    approach ends (near the goal when the texture, the turn read and the goal's two sides let the
    ACCH guide it; anywhere when not), one pose and the goal through a real camera."""
    from services.env.object_check import findings, guides_the_approach, verdict

    textured = {"one_colour_share": 0.6, "rotation_read_error_5deg": 0.3, "goal_tolerance_deg": 2.5,
                "goal_sides_apart": 5.0, "top_pose_spread": 0.3, "goal_seen_real_camera": 1.0,
                "fine_after_deg": 10.0, "fine_converged": 0.96, "fine_max_roll_deg": 0.9, "fine_max_position_mm": 5.0}
    plain = {**textured, "one_colour_share": 1.0, "goal_sides_apart": 0.5, "fine_after_deg": 90.0}
    assert guides_the_approach(textured) and not guides_the_approach(plain)
    assert [f.ok for f in findings(plain, "paper")] == [False, True, False, True, True]
    precise = findings(plain, "precise")
    assert [f.ok for f in precise] == [True, True, True]          # the fine phase finds the goal from anywhere
    assert "after approaches that end anywhere (the ACCH cannot guide the approach near the goal: texture, " \
           "which way to turn)" in precise[0].sentence
    assert "precise task" in verdict(precise, "precise") and "paper's task" in verdict(findings(textured, "paper"), "paper")
    lost = findings({**plain, "fine_converged": 0.5}, "precise")
    assert not lost[0].ok and "the grasp's true symmetry" in lost[0].sentence
    assert verdict(lost, "precise") == "may miss the targets: the fine phase"


def test_check_object_on_a_folder_it_cannot_read_is_one_sentence(tmp_path):
    folder = _bad_folder(tmp_path, {**FLASK, "grasp_axis": [1, 1, 0]})
    for spec in (str(folder), str(tmp_path / "nowhere"), "no-such-object"):
        proc = cli("check-object", spec)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_train_checks_the_object_for_the_task_it_trains(tmp_path, capsys):
    """``train --object``: check-object's findings for the task it trains, before it trains; the
    plain cube, on the default's precise task, misses the fine phase (nothing tells a quarter
    turn apart), and the run goes on."""
    import argparse

    from services.train import add_arguments, check_object, plan

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--object", str(EXAMPLES / "plain-cube"), "--out", str(tmp_path)])
    check_object(plan(args), args)
    said = capsys.readouterr().out
    assert "train: plain-cube: the fine phase: after approaches that end anywhere" in said
    assert "train: plain-cube may miss the targets: the fine phase" in said
