"""``acch-servo replay FILE.mcap --checkpoint CKPT``: the controller again on a recording's
images, step by step, and where its decisions differ from the recorded ones.

Each recorded step (``/acch_servo/step``) is paired with the last camera image recorded before it
(``/camera/image_raw``): the image that step decided from. Each episode (its steps from 0) is
read as the controller reads an episode, from a fresh light and tone read, every image of its
approach in order. Exit 0 when every decision is the same, 1 when some differ (they are listed).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from services.errors import UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="a recording of servo, eval or an actor")
    parser.add_argument("--checkpoint", type=Path, required=True, help="the controller to run on it")
    parser.add_argument("--show", type=int, default=10, help="differences to list (default 10)")


def steps_with_images(messages) -> list[tuple[object, object]]:
    """(step message, the image message before it), in log order."""
    from services.records.mcap import IMAGE_TOPIC, STEP_TOPIC
    out, image = [], None
    for topic, _ns, message in messages:
        if topic == IMAGE_TOPIC:
            image = message
        elif topic == STEP_TOPIC and image is not None:
            out.append((message, image))
    return out


def run(args: argparse.Namespace) -> int:
    from services.env.acch_servo import AcchServoEnv
    from services.evaluation.policy import GreedyPolicy
    from services.evaluation.run_eval import check_palette, checkpoint_object, checkpoint_view
    from services.learner import CheckpointError
    from services.records.mcap import read
    from services.ros2 import msgs
    from services.task.actions import InPlace, must_rise

    if args.show < 0:
        raise UsageError(f"--show must be >= 0, got {args.show}")
    pairs = steps_with_images(read(args.recording))
    if not pairs:
        raise UsageError(f"recording {args.recording} holds no step with an image before it; record with "
                         "servo, eval or an actor's --record")
    try:
        policy = GreedyPolicy.load(args.checkpoint)
        task_object = checkpoint_object(policy, args.checkpoint)
    except CheckpointError as exc:
        raise UsageError(str(exc)) from None
    env = AcchServoEnv(object=task_object, task=policy.trained.task)
    env.set_view(**checkpoint_view(policy, env.palette.digest, args.checkpoint))
    check_palette(policy, env)
    size = env.physics.image_size
    differ, in_place = [], InPlace()
    for step, image in pairs:
        if step.step == 0:
            env.new_view()
            in_place = InPlace()
        obs = env.perceive(msgs.image_of(image, msgs.IMAGE, size))
        now = policy.decide(obs, in_place, must_rise(int(step.step), env.max_steps, step.commanded_elevation_deg),
                            step.commanded_elevation_deg)
        if now["action"] != step.action or now["state"] != step.state:
            differ.append(f"step {step.step} at elevation {step.commanded_elevation_deg:g}, roll "
                          f"{step.commanded_roll_deg:g}: recorded action {step.action} (state {step.state}), "
                          f"now {now['action']} (state {now['state']})")
        # as the recorded run went on
        in_place = policy.next_in_place(in_place, {**now, "action": int(step.action)}, step.commanded_elevation_deg)
    env.close()
    for line in differ[:args.show]:
        print(f"replay: {line}")
    print(f"replay: {len(pairs)} steps of {args.recording}; {len(differ)} decisions differ"
          + (f" (the first {min(len(differ), args.show)} above)" if differ else ": every one the same"))
    return 1 if differ else 0
