"""The figures: roll errors (paper Figs. 4, 6), Q of action 3 (Figs. 5, 7), learning curves."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def roll_errors(results: list[dict], mean_error: float, path: Path) -> Path:
    plt = _pyplot()
    rolls = np.array([r["object_roll_deg"] for r in results])
    errors = np.array([r["error_deg"] for r in results])
    goal = np.array([r["outcome"] == "goal" for r in results])
    fig, ax = plt.subplots(figsize=(8, 3.6), dpi=100)
    ax.plot(rolls, errors, color="0.6", lw=0.8, zorder=1)
    ax.scatter(rolls[goal], errors[goal], s=8, color="tab:green", label="goal", zorder=2)
    ax.scatter(rolls[~goal], errors[~goal], s=8, color="tab:red", label="crash / timeout", zorder=2)
    ax.axhline(mean_error, color="tab:blue", ls="--", label=f"mean {mean_error:.2f} deg")
    ax.set_xlabel("object roll (deg)")
    ax.set_ylabel("final grasp error (deg, mod 180)")
    ax.set_xlim(0, 360)
    ax.set_ylim(bottom=0)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("Final roll error per object roll")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def q_grid(policy, object_roll_deg: float = 50.0, step_deg: float = 5.0, action: int = 2) -> np.ndarray:
    """Q of ``action`` at every (elevation, gripper roll) of 0..90 x 0..90, noise-free renders."""
    from services.sim_actor.env import AcchServoEnv

    env = AcchServoEnv(joint_noise_deg=0.0)
    physics = env.physics
    physics.set_object_roll(object_roll_deg)
    angles = np.arange(0.0, 90.0 + 1e-9, step_deg)
    grid = np.zeros((len(angles), len(angles)))
    for i, elevation in enumerate(angles):
        for j, roll in enumerate(angles):
            physics.set_joints(physics.inverse_kinematics(elevation, roll))
            grid[i, j] = policy.q_values(env.observe(physics.render()))[action]
    env.close()
    return grid


def q_values_action3(policy, path: Path, object_roll_deg: float = 50.0) -> Path:
    import cv2

    plt = _pyplot()
    grid = q_grid(policy, object_roll_deg)
    smooth = cv2.GaussianBlur(grid.astype(np.float32), (0, 0), sigmaX=1.0, borderType=cv2.BORDER_REPLICATE)
    angles = np.arange(0, 91, 5)
    fig, ax = plt.subplots(figsize=(5.6, 4.6), dpi=100)
    image = ax.imshow(smooth, origin="lower", extent=(-2.5, 92.5, -2.5, 92.5), cmap="viridis", aspect="equal")
    ax.contour(angles, angles, smooth, colors="white", linewidths=0.5, alpha=0.6)
    ax.axvline(object_roll_deg, color="tab:red", ls="--", lw=1, label=f"object roll {object_roll_deg:g} deg")
    ax.set_xlabel("gripper roll (deg)")
    ax.set_ylabel("gripper elevation (deg)")
    ax.set_title("Q of action 3 (dE +5, dR 0), Gaussian-smoothed")
    fig.colorbar(image, ax=ax, label="Q")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def learning_curve(run_dir: Path, window: int = 50) -> Path | None:
    """Success rate and mean grasp error against episodes, and the number of states."""
    episodes_file, status_file = run_dir / "episodes.jsonl", run_dir / "status.jsonl"
    if not episodes_file.is_file():
        return None
    episodes = [json.loads(line) for line in episodes_file.read_text().splitlines() if line.strip()]
    if not episodes:
        return None
    plt = _pyplot()
    episodes.sort(key=lambda e: e["wall_time"])
    goal = np.array([e["outcome"] == "goal" for e in episodes], float)
    error = np.array([e["roll_error_deg"] for e in episodes])
    w = max(1, min(window, len(episodes)))
    kernel = np.ones(w) / w
    x = np.arange(w, len(episodes) + 1)
    fig, (ax1, ax3) = plt.subplots(2, 1, figsize=(8, 5.5), dpi=100, sharex=True)
    marker = "o" if len(x) < 20 else None
    ax1.plot(x, np.convolve(goal, kernel, "valid"), color="tab:green", marker=marker,
             label=f"success rate ({w}-episode window)")
    ax1.set_ylabel("success rate")
    ax1.set_ylim(0, 1)
    ax2 = ax1.twinx()
    ax2.plot(x, np.convolve(error, kernel, "valid"), color="tab:blue", marker=marker, label="mean grasp error")
    ax2.set_ylabel("mean grasp error (deg)")
    ax2.set_ylim(bottom=0)
    lines = ax1.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    ax1.legend(lines, [line.get_label() for line in lines], loc="center right", fontsize=8)
    if status_file.is_file():
        statuses = [json.loads(line) for line in status_file.read_text().splitlines() if line.strip()]
        ax3.plot([s["episodes"] for s in statuses], [s["n_states"] for s in statuses], color="tab:purple")
    ax3.set_ylabel("states (codebook size)")
    ax3.set_xlabel("episodes")
    ax1.set_title(f"Learning curve: {run_dir.name}")
    fig.tight_layout()
    path = run_dir / "learning_curve.png"
    fig.savefig(path)
    plt.close(fig)
    return path
