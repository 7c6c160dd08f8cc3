"""TensorBoard event files of a run, written with tensorboardX (numpy and protobuf only: no
TensorFlow, no torch). ``tensorboard --logdir runs`` (the optional ``tensorboard`` extra) shows a
run live and afterwards: the monitor writes its scalars every 5 s, ``eval`` and ``train`` add
the figures at the end."""

from __future__ import annotations

from pathlib import Path

import numpy as np


class EventLog:
    """One run folder's event file; every method is a no-op once closed."""

    def __init__(self, folder: Path):
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(logdir=str(folder), flush_secs=5)

    def scalars(self, step: int, values: dict[str, float | None]) -> None:
        for tag, value in values.items():
            if value is not None and np.isfinite(value):
                self.writer.add_scalar(tag, float(value), step)

    def image(self, tag: str, png: Path, step: int = 0) -> None:
        import cv2

        bgr = cv2.imread(str(png), cv2.IMREAD_COLOR)
        if bgr is not None:
            self.writer.add_image(tag, bgr[..., ::-1].copy(), step, dataformats="HWC")

    def close(self) -> None:
        self.writer.close()


def monitor_scalars(status) -> dict[str, float | None]:
    """The scalars of one MonitorStatus, by TensorBoard tag."""
    values = {"train/success_rate": status.success_rate, "train/mean_grasp_error_deg": status.mean_roll_error_deg,
              "learner/states": status.n_states, "learner/q_version": status.q_version,
              "learner/max_abs_dq": status.max_abs_dq, "learner/transitions_applied": status.transitions_applied,
              "actors/env_steps_per_s": status.env_steps_per_s, "actors/alive": len(status.actors_alive),
              "monitor/rejected": sum(status.rejected.values())}
    for name, value in status.policy_lag.items():
        if name in ("p50", "p99", "max", "mean"):
            values[f"learner/policy_lag_{name}"] = value
    for actor, figures in status.per_actor.items():
        values[f"actors/{actor}/env_steps_per_s"] = figures.get("env_steps_per_s")
        values[f"actors/{actor}/received_bytes_per_s"] = figures.get("received_bytes_per_s")
    return values
