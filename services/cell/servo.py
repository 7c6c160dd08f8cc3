"""``acch-servo servo``: a trained checkpoint drives a cell live, in a closed loop: camera images
in, arm commands out.

    acch-servo servo --checkpoint CKPT --record-empty goal/       # once, the object taken away: the empty cell
    acch-servo servo --checkpoint CKPT --record-goal goal/        # once: the goal image, at the grasp pose
    acch-servo servo --checkpoint CKPT --goal goal/ [--episodes 3] [--record run.mcap] [--rerun]

Each episode starts the arm at elevation 0, gripper roll 0 and runs the controller the
checkpoint trained: the learned approach (and, for the precise task, the centring at every frame
and the fine phase against the goal image), each command through the arm's limits
(``services/cell/cells.py``). The cell: a ROS 2 robot over Zenoh (the default; topics and the
domain as flags, ``services/cell/topics.py``), or ``--camera DEVICE|VIDEO --arm module:Class``
(an ``ArmDriver``, ``services/cell/arm.py``). ``--record-goal DIR`` moves the arm to the grasp
pose over the object's place (the object put there, at roll 0) and records the goal image there:
the median of 9 frames, DIR/goal.png. Docs: docs/real-arm.md.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path

import numpy as np

from services.errors import ServiceError, UsageError

from .topics import add_topic_arguments, check_topics, topics_of


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from services.records import live_view
    from services.session import add_session_arguments

    parser.add_argument("--checkpoint", type=Path, required=True, help="a trained controller (acch-servo train's)")
    parser.add_argument("--goal", type=Path, default=None, metavar="DIR",
                        help="the goal image recorded at this cell (--record-goal); the precise task needs it")
    parser.add_argument("--record-goal", type=Path, default=None, metavar="DIR",
                        help="move the arm to the grasp pose over the object's place and record the goal image there")
    parser.add_argument("--record-empty", type=Path, default=None, metavar="DIR",
                        help="with the object taken away: record the empty cell's views (the precise task's centring "
                             "tells the object from them) into DIR, beside the goal image")
    parser.add_argument("--episodes", type=int, default=1, help="episodes to run (default 1)")
    parser.add_argument("--record", type=Path, default=None, metavar="FILE.mcap",
                        help="record images, joints, commands and each step's decision (MCAP, ROS 2 schemas)")
    parser.add_argument("--report", type=Path, default=None, metavar="FILE.json",
                        help="write each episode's end and the loop's timing as JSON")
    parser.add_argument("--camera", default=None, metavar="DEVICE|VIDEO",
                        help="a camera (/dev/video0, 0) or a video file through OpenCV, instead of ROS 2 (with --arm)")
    parser.add_argument("--arm", default=None, metavar="MODULE:CLASS",
                        help="an arm driver (a services.cell.arm.ArmDriver), instead of ROS 2 (with --camera)")
    parser.add_argument("--arm-arg", action="append", default=[], metavar="ARG", help="an argument of --arm's class")
    parser.add_argument("--joint-limits", type=Path, default=None, metavar="FILE.json",
                        help="the real arm's joint limits (default: the arm model's, services/world/arm_limits.py)")
    parser.add_argument("--image-timeout", type=float, default=10.0, metavar="S",
                        help="stop when no image comes for this long (default 10; the arm holds after 0.2)")
    live_view.add_arguments(parser)
    add_topic_arguments(parser)
    add_session_arguments(parser)


def _checked(args):
    """Every flag checked, before anything starts: (policy, env, limits, topics, the goal image and the
    empty views as a ``Cell`` holds them, or None)."""
    from services.env.acch_servo import AcchServoEnv
    from services.evaluation.policy import GreedyPolicy
    from services.evaluation.run_eval import check_palette, checkpoint_object, checkpoint_view
    from services.learner import CheckpointError
    from services.world.arm_limits import MODEL_LIMITS, load_limits

    if args.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
    if not (math.isfinite(args.image_timeout) and args.image_timeout > 0.2):
        raise UsageError(f"--image-timeout must be more than 0.2 s, got {args.image_timeout:g}")
    if (args.camera is None) != (args.arm is None):
        raise UsageError("--camera and --arm go together (a camera and an arm driver, instead of ROS 2)")
    topics = topics_of(args)
    check_topics(topics)
    try:
        limits = MODEL_LIMITS if args.joint_limits is None else load_limits(args.joint_limits, topics["joint_names"])
        policy = GreedyPolicy.load(args.checkpoint)
        task_object = checkpoint_object(policy, args.checkpoint)
    except (CheckpointError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    env = AcchServoEnv(object=task_object, task=policy.trained.task, joint_noise_deg=0.0)
    env.set_view(**checkpoint_view(policy, env.palette.digest, args.checkpoint))
    check_palette(policy, env)
    if args.record_goal is not None and args.record_empty is not None:
        raise UsageError("--record-goal and --record-empty are two runs: the goal with the object at its place, "
                         "the empty cell with it taken away")
    goal = None
    if args.record_goal is None and args.record_empty is None:
        precise = policy.trained.task == "precise"
        if args.goal is None and precise:
            raise UsageError("the precise task's fine phase compares each view with the goal image recorded at this "
                             "cell: record it once with --record-goal DIR (the object at its place, roll 0) and "
                             "--record-empty DIR (the object taken away), then give --goal DIR (docs/real-arm.md)")
        if args.goal is not None:
            from services.env.precise import EMPTY_VIEW_NAMES

            from .cells import Cell
            goal = Cell(topics["joint_names"], limits)
            goal.load_goal(args.goal, env.physics.image_size, EMPTY_VIEW_NAMES if precise else ())
    return policy, env, limits, topics, goal


def _cell(args, env, limits, topics):
    """(the cell, what to close after it)."""
    from .cells import DriverCell, OpenCvCamera, RosCell

    size = env.physics.image_size
    if args.camera is not None:
        from .arm import load_driver
        driver = load_driver(args.arm, args.arm_arg)
        if tuple(driver.joint_names) != tuple(topics["joint_names"]) and args.joint_names != ",".join(driver.joint_names):
            topics["joint_names"] = tuple(driver.joint_names)
        camera = OpenCvCamera(args.camera, size)
        return DriverCell(camera, driver, limits, image_timeout_s=args.image_timeout), [camera, driver]
    from services.ros2.rmw_zenoh import RosNode
    from services.session import open_session
    session = open_session(args, "servo")
    node = RosNode(session, "acch_servo", args.domain_id)
    cell = RosCell(node, topics, topics["joint_names"], limits, size, image_timeout_s=args.image_timeout)
    cell.reset_pub = node.publisher(topics["reset"], "std_msgs/msg/Empty")
    cell.wait_for_arm(args.image_timeout)
    return cell, [node, session]


def episode(env, policy, cell, listeners: list, index: int) -> dict:
    """One episode on the cell, from elevation 0, roll 0: its end, with each step recorded."""
    from services.task.actions import InPlace, must_rise
    cell.counting = False          # the move to the start pose decides nothing
    obs, info = env.reset(options={"object_roll_deg": 0.0})
    cell.counting = True
    steps, in_place, t0 = 0, InPlace(), time.perf_counter()
    while True:
        elevation = info["commanded_elevation_deg"]
        decided = policy.decide(obs, in_place, must_rise(steps, env.max_steps, elevation), elevation)
        truth = getattr(cell, "truth", None)
        known = truth.value if truth is not None and truth.value is not None else (math.nan, math.nan, math.nan)
        record = {"step": steps, "phase": "approach", "elevation_deg": elevation, "roll_deg": info["commanded_roll_deg"],
                  "aim_mm": list(info.get("aim_mm", (0.0, 0.0))), "roll_error_deg": known[1],
                  "position_error_mm": known[2], "episode": index, **decided}
        for listener in listeners:
            listener.on_step(record, time.time_ns(), **({"labels": env._labels, "acch": obs}
                                                           if hasattr(listener, "on_learning") else {}))
        in_place = policy.next_in_place(in_place, decided, elevation)
        obs, _, terminated, truncated, info = env.step(decided["action"])
        steps += 1
        if terminated or truncated:
            break
    known = cell.truth.value if getattr(cell, "truth", None) is not None and cell.truth.value is not None else None
    latencies, times = cell.latencies_ms, cell.command_times
    cell.latencies_ms, cell.command_times = [], []
    return {"episode": index, "latencies_ms": [round(v, 3) for v in latencies], "command_times": times, "steps": steps, "fine_steps": info.get("fine_steps", 0), "aligned": info.get("aligned"),
            "outcome": "top" if terminated else "timeout", "seconds": time.perf_counter() - t0,
            "final_elevation_deg": info["gripper_elevation_deg"], "final_roll_deg": info["gripper_roll_deg"],
            **({} if known is None else {"object_roll_deg": float(known[0]), "roll_error_deg": float(known[1]),
                                         "position_error_mm": float(known[2])})}


def back_to_start(env, cell) -> None:
    """Before an episode: from the pose the arm stands in (its measured joints), down the way an
    episode rises (5 deg at a time, at the roll it stands at), then the roll back to 0 (30 deg at
    a time), so no joint takes the long way round."""
    cell.counting = False
    physics = env.physics
    physics.set_joints(cell.joints())
    pose = physics.achieved_pose()
    aim, roll = (0.0, 0.0), pose.gripper_roll_deg
    for elevation in np.arange(5.0 * math.floor(pose.gripper_elevation_deg / 5.0 + 0.2), -1e-9, -5.0):
        cell.move_and_see(physics.inverse_kinematics(float(elevation), roll, aim), physics)
    turn = ((roll + 180.0) % 360.0) - 180.0
    for r in np.linspace(turn, 0.0, int(np.ceil(abs(turn) / 30.0)) + 1)[1:]:
        cell.move_and_see(physics.inverse_kinematics(0.0, float(r) % 360.0, aim), physics)


def record_goal(cell, env, folder: Path) -> int:
    roll = env.goal_rolls(0.0)[0]
    print(f"servo: moving the arm to the grasp pose over the object's place (elevation 90, gripper roll {roll:g}), "
          "the way an episode rises: keep clear; the object must stand at its place at roll 0", flush=True)
    cell.counting = False
    for elevation in [0.0] + list(np.arange(5.0, 90.0 + 1e-9, 5.0)):      # the joints' own path, as episodes take it
        cell.move_and_see(env.physics.inverse_kinematics(float(elevation), roll if elevation else 0.0), env.physics)
    cell.move_and_see(env.physics.inverse_kinematics(90.0, roll), env.physics)
    path = cell.record_goal(folder)
    print(f"servo: recorded the goal image {path}; servo with --goal {folder}", flush=True)
    return 0


def record_empty(cell, env, folder: Path) -> int:
    """The empty cell's views (``services/env/precise.py``'s ``EMPTY_VIEWS``), each reached the
    way an episode rises, at its roll."""
    from services.env.precise import EMPTY_VIEWS, empty_view_name

    print(f"servo: recording the empty cell at {len(EMPTY_VIEWS)} poses (elevations 0-90, two rolls): keep clear; "
          "the object must be taken away", flush=True)
    physics = env.physics
    for roll in sorted({r for _, r in EMPTY_VIEWS}):
        back_to_start(env, cell)
        for r in np.linspace(0.0, roll, int(np.ceil(roll / 30.0)) + 1)[1:]:
            cell.move_and_see(physics.inverse_kinematics(0.0, float(r)), physics)
        for elevation in np.arange(0.0, 90.0 + 1e-9, 5.0):
            cell.move_and_see(physics.inverse_kinematics(float(elevation), roll), physics)
            if (float(elevation), roll) in EMPTY_VIEWS:
                cell.record_empty(folder, empty_view_name(float(elevation), roll))
    back_to_start(env, cell)
    print(f"servo: recorded the empty cell in {folder}; put the object back and record the goal there "
          f"(--record-goal {folder})", flush=True)
    return 0


def _timing(cell, ends: list[dict]) -> dict:
    """Image-to-command latency (each episode's first command apart: it reads the light and tone
    of a new episode), the loop's rate, over the episodes ``ends``."""
    later = [v for e in ends for v in e.get("latencies_ms", [])[1:]]
    first = [e["latencies_ms"][0] for e in ends if e.get("latencies_ms")]
    loops = [1.0 / v for e in ends for v in np.diff(e.get("command_times", []))]
    figure = (lambda values, q: float(np.percentile(values, q)) if values else math.nan)
    return {"latency_p50_ms": figure(later, 50), "latency_p99_ms": figure(later, 99),
            "first_latency_median_ms": figure(first, 50), "loop_hz": figure(loops, 50), "commands": len(later)}


def run(args: argparse.Namespace) -> int:
    from services.records import live_view
    from services.records.mcap import Recorder
    from services.ros2 import msgs

    policy, env, limits, topics, goal = _checked(args)
    recorder = Recorder(args.record) if args.record is not None else None
    viewer = live_view.from_args(args, "servo", env.palette.rgb_means)
    cell, to_close = _cell(args, env, limits, topics)
    listeners = [x for x in (recorder, viewer) if x is not None]
    cell.listeners = listeners
    previous = signal.signal(signal.SIGTERM, lambda *_: setattr(cell, "stop_requested", True))
    ends = []
    try:
        if args.record_goal is not None:
            return record_goal(cell, env, args.record_goal)
        if args.record_empty is not None:
            return record_empty(cell, env, args.record_empty)
        if goal is not None:
            cell.goal_image, cell.empty_images = goal.goal_image, goal.empty_images
        env.set_cell(cell)
        for k in range(args.episodes):
            if hasattr(cell, "reset_pub"):     # a simulated cell places its object anew (a real one: nobody listens)
                cell.reset_pub.put(msgs.new("std_msgs/msg/Empty"))
            back_to_start(env, cell)
            ends.append(episode(env, policy, cell, listeners, k))
            end = ends[-1]
            errors = "" if "roll_error_deg" not in end else \
                f", roll error {end['roll_error_deg']:.2f} deg, position error {end['position_error_mm']:.1f} mm"
            print(f"servo: episode {k}: {end['outcome']} in {end['steps']} steps (+{end['fine_steps']} fine){errors}",
                  flush=True)
    except ServiceError as exc:
        print(f"servo: stopped: {exc}", file=sys.stderr, flush=True)
        return 1
    except KeyboardInterrupt:
        cell.hold("interrupted")
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
        for item in listeners:
            item.close()
        try:
            timing = _timing(cell, ends)
            refused = getattr(getattr(cell, "node", None), "refused", {})
            if args.report is not None:
                args.report.write_text(json.dumps({"episodes": ends, "timing": timing, "holds": cell.holds,
                                                   "refused": refused}, indent=1, default=_plain))
            print(f"servo: {len(ends)} episodes; image to command p50 {timing['latency_p50_ms']:.1f} ms, p99 "
                  f"{timing['latency_p99_ms']:.1f} ms; {cell.holds} holds; refused {refused or 'nothing'}", flush=True)
        finally:                 # the session and the arm are let go whatever the report met
            for item in reversed(to_close):
                item.close()
            env.close()
    return 0


def _plain(value):
    """A numpy scalar or array as JSON takes it."""
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")
