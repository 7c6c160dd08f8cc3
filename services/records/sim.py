"""A simulated episode recorded as a cell's is: before each step the image the env saw, the
joints it stands at and the decision, after it the joints commanded (``eval --record``, the
actors' ``--record``)."""

from __future__ import annotations

import time

from services.world.arm_limits import JOINT_NAMES


def before_step(listeners, env, decided: dict, step: int, episode: int, info: dict) -> None:
    ns = time.time_ns()
    record = {"step": step, "phase": "approach", "episode": episode, "elevation_deg": info["commanded_elevation_deg"],
              "roll_deg": info["commanded_roll_deg"], "aim_mm": list(info.get("aim_mm", (0.0, 0.0))),
              "roll_error_deg": info["roll_error_deg"], "position_error_mm": info.get("position_error_mm", float("nan")),
              **decided}
    for listener in listeners:
        listener.on_image(env.raw_image, ns)        # as the camera gave it (before the tone correction)
        listener.on_joints(JOINT_NAMES, env.physics.joints(), ns)
        if hasattr(listener, "on_learning"):
            listener.on_step(record, ns, labels=env._labels, acch=decided.get("acch"))
        else:
            listener.on_step(record, ns)


def after_step(listeners, env) -> None:
    ns = time.time_ns()
    aim = (0.0, 0.0) if env.servo is None else env.servo.aim_mm
    command = env.physics.inverse_kinematics(env.elevation_deg, env.roll_deg, aim)
    for listener in listeners:
        listener.on_command(JOINT_NAMES, command, 0.0, ns)
