"""The real-cell loop's speed: a trained controller driving the simulated robot through Zenoh.

    python bench/servo_loop.py [--checkpoint runs/train/checkpoint.msgpack] [--episodes 15] [--out runs/servo-loop]

Three processes on loopback: a router, ``acch-servo sim-robot`` (following each command at
once: ``--time-scale 0``, so the loop runs as fast as the controller and the wire allow; the
arm model's velocity limits would set a real arm's pace, stated below) and ``acch-servo servo``
(ROS 2 messages: 200x200 rgb8 images, joint states, joint trajectories). For the precise task
the empty cell and the goal image are recorded first (``servo --record-empty``, ``--record-goal``). Image-to-command latency: from the
sim-robot stamping an image (its rmw_zenoh attachment's source timestamp) to the servo
publishing the command it decided from it, every command but each episode's first (which reads
a new episode's light and tone); the loop's rate: commands per second. Prints one line; target
p99 <= 10 ms and the loop at 30 Hz or more. OUT/servo_loop.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cli(*argv) -> list[str]:
    return [sys.executable, "-m", "services.cli", *map(str, argv)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "runs" / "train" / "checkpoint.msgpack")
    parser.add_argument("--episodes", type=int, default=15,
                        help="episodes (default 15: some 330 commands, so the p99 is not one command's)")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "servo-loop")
    args = parser.parse_args(argv)
    if not args.checkpoint.is_file():
        parser.error(f"--checkpoint {args.checkpoint} does not exist: train one first (acch-servo train)")
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    sys.path.insert(0, str(ROOT))
    from services.learner import load_trained
    from services.processes import free_port
    trained = load_trained(args.checkpoint)
    args.out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logs = [open(args.out / f"{name}.log", "w") for name in ("router", "sim-robot")]
    router = subprocess.Popen(cli("router", "-l", endpoint), cwd=ROOT, stdout=logs[0], stderr=subprocess.STDOUT)
    robot_flags = ["-e", endpoint, "--task", trained.task, "--time-scale", "0", "--object", trained.object["name"]]
    robot = None
    try:
        time.sleep(1.0)
        goal = []
        if trained.task == "precise":
            for flags, record in ((["--empty"], "--record-empty"), ([], "--record-goal")):   # what a cell records once
                robot = subprocess.Popen(cli("sim-robot", *robot_flags, "--object-roll", "0", *flags), cwd=ROOT,
                                         stdout=logs[1], stderr=subprocess.STDOUT)
                subprocess.run(cli("servo", "-e", endpoint, "--checkpoint", args.checkpoint, record, args.out / "goal"),
                               cwd=ROOT, check=True, capture_output=True, timeout=300)
                robot.terminate()
                robot.wait(30)
            goal = ["--goal", args.out / "goal"]
        robot = subprocess.Popen(cli("sim-robot", *robot_flags, "--seed", "1"), cwd=ROOT, stdout=logs[1],
                                 stderr=subprocess.STDOUT)
        report = args.out / "servo.json"
        subprocess.run(cli("servo", "-e", endpoint, "--checkpoint", args.checkpoint, *goal, "--episodes", args.episodes,
                           "--report", report), cwd=ROOT, check=True, capture_output=True, timeout=900)
    finally:
        for process in (robot, router):
            if process is not None:
                process.terminate()
                process.wait(30)
    result = json.loads(report.read_text())
    timing = result["timing"]
    from services.world.arm_limits import MODEL_LIMITS
    step_s = MODEL_LIMITS.command_duration([0.0] * 5, [0.0, 0.0, 0.0, 0.0, 0.0872665])   # a 5-deg wrist turn
    line = (f"servo loop ({args.episodes} episodes, {trained.task} task, sim-robot through a router): image to command "
            f"p50 {timing['latency_p50_ms']:.1f} ms, p99 {timing['latency_p99_ms']:.1f} ms (target <= 10), an "
            f"episode's first {timing['first_latency_median_ms']:.0f} ms; loop {timing['loop_hz']:.0f} Hz (target >= 30); "
            f"{timing['commands']} commands, {result['holds']} holds, refused {result['refused'] or 'nothing'}; a real "
            f"arm at the model's velocity limits: a 5-deg turn takes {step_s * 1000:.0f} ms")
    (args.out / "servo_loop.json").write_text(json.dumps({"line": line, **result}, indent=1))
    print(line)
    ok = timing["latency_p99_ms"] <= 10.0 and timing["loop_hz"] >= 30.0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
