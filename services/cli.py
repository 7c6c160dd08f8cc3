"""``acch-servo``: one command, a subcommand per service or job."""

from __future__ import annotations

import argparse
import importlib
import os
import sys


from services.errors import ServiceError, UsageError, one_sentence
from services.lifecycle import die_with_parent

# subcommand -> (module with add_arguments/run, one-line help): the services, each its own process
SERVICE_COMMANDS = {
    "router": ("services.router", "run a zenoh router (tcp/127.0.0.1:7447 unless -l)"),
    "learner": ("services.learner.service", "run the learner service"),
    "actor": ("services.sim_actor.actor", "run one simulation actor"),
    "monitor": ("services.monitor.service", "run the convergence monitor"),
}
# ... and the jobs and tools around them
JOB_COMMANDS = {
    "train": ("services.train", "train: router, learner, N actors and the monitor on this machine"),
    "eval": ("services.evaluation.run_eval", "evaluate a checkpoint's greedy controller over object rolls"),
    "render": ("services.world.render_cli", "render the gripper camera's view of a pose to a PNG"),
    "check-object": ("services.env.object_check", "say, before training, whether an object can be learned to "
                     "every target, and why not"),
    "acch": ("services.acch.__main__", "print the ACCH summary of an image"),
    "watch": ("services.monitor.watch", "show the live status of a running system"),
    "sub": ("services.topics.sub", "print every sample on a key expression, one JSON line each"),
    "get": ("services.topics.get", "query a key expression (the Q-table, the codebook), one JSON line a reply"),
    "secrets": ("services.secrets", "make a run's keys, logins and access rules (train makes its own)"),
    "servo": ("services.cell.servo", "drive a cell live with a trained checkpoint: ROS 2 over Zenoh, or a camera "
              "and an arm driver"),
    "sim-robot": ("services.cell.sim_robot", "the simulated cell as a ROS 2 robot over Zenoh"),
    "replay": ("services.cell.replay", "run a checkpoint's controller on a recording and say where it decides otherwise"),
}
SUBCOMMANDS = {**SERVICE_COMMANDS, **JOB_COMMANDS}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="acch-servo", description=__doc__)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        module = importlib.import_module(module_name)
        module.add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: list[str] | None = None) -> int:
    die_with_parent()
    try:
        parser = build_parser()
    except UsageError as exc:  # e.g. a bad MUJOCO_GL, seen when the modules load
        print(f"acch-servo: error: {exc}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    module = importlib.import_module(SUBCOMMANDS[args.command][0])
    try:
        return int(module.run(args) or 0)
    except UsageError as exc:
        print(f"acch-servo {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ServiceError as exc:
        print(f"acch-servo {args.command}: stopped: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"acch-servo {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - a bug: one sentence (ACCH_SERVO_DEBUG=1 for the traceback)
        if os.environ.get("ACCH_SERVO_DEBUG") == "1":
            raise
        print(f"acch-servo {args.command}: unexpected error {one_sentence(exc)} "
              "(a bug: run again with ACCH_SERVO_DEBUG=1 for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
