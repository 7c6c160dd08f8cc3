"""The evaluation's figures: roll errors (paper Figs. 4, 6), Q of action 3 (Figs. 5, 7) and, in the
precise task, every episode's final pose error (roll against position)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.plotting import pyplot as _pyplot
from services.plotting import save

from .grasp import CONVERGED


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


def grasp_errors(results: list[dict], path: Path) -> Path:
    """The final pose of every episode as a point: its roll error against its position error, the
    converged regions (within 1 deg and 5 mm, within 1 deg and 1 cm) drawn as boxes."""
    plt = _pyplot()
    position = np.array([r["position_error_mm"] for r in results])
    roll = np.array([r["error_deg"] for r in results])
    fig, ax = plt.subplots(figsize=(5.6, 4.2), dpi=100)
    for (name, deg, mm), colour in zip(CONVERGED, ("tab:green", "tab:olive")):
        share = np.mean((roll <= deg) & (position <= mm))
        ax.add_patch(plt.Rectangle((0, 0), mm, deg, fill=False, ec=colour, lw=1.2, ls="--",
                                   label=f"within {deg:g} deg and {mm:g} mm: {share:.0%}"))
    ax.scatter(position, roll, s=9, color="tab:blue", alpha=0.7, zorder=2)
    ax.set_xlabel("position error (mm, the gripper axis from the grasp centre)")
    ax.set_ylabel("roll error (deg)")
    ax.set_xlim(0, max(11.0, float(position.max()) * 1.05))
    ax.set_ylim(0, max(1.2, float(roll.max()) * 1.05))
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"Final pose error of {len(results)} episodes")
    return save(fig, path)


def q_grid(policy, object_roll_deg: float = 50.0, step_deg: float = 5.0,
           action: int = 2, task_object=None) -> tuple[np.ndarray, np.ndarray]:
    """(Q of ``action``, the matched state) at every (elevation, gripper roll) of 0..90 x 0..90,
    noise-free renders; rows are elevations, columns gripper rolls."""
    from services.env.acch_servo import AcchServoEnv

    env = AcchServoEnv(object=task_object, joint_noise_deg=0.0, task=policy.trained.task)
    physics = env.physics
    physics.set_object_roll(object_roll_deg)
    angles = np.arange(0.0, 90.0 + 1e-9, step_deg)
    grid = np.zeros((len(angles), len(angles)))
    states = np.zeros(grid.shape, dtype=np.int64)
    for i, elevation in enumerate(angles):
        for j, roll in enumerate(angles):
            physics.set_joints(physics.inverse_kinematics(elevation, roll))
            states[i, j] = policy.state(env.observe(physics.render()), elevation)
            grid[i, j] = policy.q[policy.codebook.row(int(states[i, j]), elevation), action]
    env.close()
    return grid, states


def q_values_action3(policy, path: Path, object_roll_deg: float = 50.0, task_object=None) -> Path:
    import cv2

    plt = _pyplot()
    grid, _ = q_grid(policy, object_roll_deg, task_object=task_object)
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
