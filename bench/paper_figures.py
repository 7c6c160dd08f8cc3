"""The paper's figures for several trained controllers side by side, and what their Q maps share.

    python bench/paper_figures.py --run LABEL CHECKPOINT EVAL_JSON [--run ...] [--out docs/figures]

For each run: its roll errors over the object rolls (paper Figs. 4 and 6, from the eval.json
that ``acch-servo eval`` wrote) and its Q-values of action 3 (rise, no turn) over the 19 x 19
grid of elevations and gripper rolls 0..90 at object roll 50 (Figs. 5 and 7, noise-free
renders, Gaussian-smoothed as the paper's). Writes OUT/roll_errors.png and
OUT/q_values_action3.png, one panel per run, and prints one line per run about the map: how
many distinct states the 361 views match, how many views share a state with a view at another
pose (by elevation row), and where the highest Q of action 3 lies against the goal (elevation
90, gripper roll 50).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.evaluation import plots  # noqa: E402
from services.evaluation.policy import GreedyPolicy  # noqa: E402
from services.plotting import pyplot  # noqa: E402

OBJECT_ROLL = 50.0
ANGLES = np.arange(0, 91, 5)


def describe(label: str, grid: np.ndarray, states: np.ndarray) -> str:
    """One line: how the views map onto states, and where the map peaks."""
    ids, counts = np.unique(states, return_counts=True)
    shared = np.isin(states, ids[counts > 1])
    per_row = [len(np.unique(row)) for row in states]
    goal_col = int(np.argmin(np.abs(ANGLES - OBJECT_ROLL)))
    column = states[:, goal_col]
    groups, start = [], 0                       # runs of elevations that share one state
    for k in range(1, len(column) + 1):
        if k == len(column) or column[k] != column[start]:
            groups.append(f"{ANGLES[start]}" if k - 1 == start else f"{ANGLES[start]}-{ANGLES[k - 1]}")
            start = k
    i, j = np.unravel_index(np.argmax(grid), grid.shape)
    return (f"{label}: {len(ids)} distinct states for 361 views, {int(shared.sum())} views share one; "
            f"distinct states per elevation row {min(per_row)}-{max(per_row)} of 19; goal column (roll "
            f"{int(OBJECT_ROLL)}) states by elevation {' '.join(groups)}; Q(action 3) there "
            + " ".join(f"{v:.2f}" for v in grid[:, goal_col])
            + f"; highest Q(action 3) {grid[i, j]:.3f} at elevation {ANGLES[i]}, roll {ANGLES[j]}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", nargs=3, action="append", required=True, metavar=("LABEL", "CHECKPOINT", "EVAL_JSON"))
    parser.add_argument("--out", type=Path, default=Path("docs/figures"))
    args = parser.parse_args()
    import cv2

    plt = pyplot()
    args.out.mkdir(parents=True, exist_ok=True)
    n = len(args.run)
    fig_q, axes_q = plt.subplots(1, n, figsize=(4.2 * n, 4.0), dpi=90, squeeze=False)
    fig_e, axes_e = plt.subplots(1, n, figsize=(4.6 * n, 3.0), dpi=90, squeeze=False, sharey=True)
    for k, (label, checkpoint, eval_json) in enumerate(args.run):
        policy = GreedyPolicy.load(Path(checkpoint))
        grid, states = plots.q_grid(policy, OBJECT_ROLL)
        print(describe(label, grid, states))
        smooth = cv2.GaussianBlur(grid.astype(np.float32), (0, 0), sigmaX=1.0, borderType=cv2.BORDER_REPLICATE)
        ax = axes_q[0, k]
        image = ax.imshow(smooth, origin="lower", extent=(-2.5, 92.5, -2.5, 92.5), cmap="viridis")
        ax.contour(ANGLES, ANGLES, smooth, colors="white", linewidths=0.5, alpha=0.6)
        ax.axvline(OBJECT_ROLL, color="tab:red", ls="--", lw=1)
        ax.set_title(f"{label}: Q of action 3", fontsize=9)
        ax.set_xlabel("gripper roll (deg)")
        if k == 0:
            ax.set_ylabel("gripper elevation (deg)")
        fig_q.colorbar(image, ax=ax, fraction=0.046)

        report = json.loads(Path(eval_json).read_text())
        per_roll = report["per_roll"]
        rolls = np.array([r["object_roll_deg"] for r in per_roll])
        errors = np.array([r["error_deg"] for r in per_roll])
        goal = np.array([r["outcome"] == "goal" for r in per_roll])
        ax = axes_e[0, k]
        ax.plot(rolls, errors, color="0.6", lw=0.7)
        ax.scatter(rolls[goal], errors[goal], s=5, color="tab:green", label="goal")
        ax.scatter(rolls[~goal], errors[~goal], s=5, color="tab:red", label="crash / timeout")
        ax.axhline(report["mean_error_deg"], color="tab:blue", ls="--", label=f"mean {report['mean_error_deg']:.2f}")
        ax.set_xlim(0, 360)
        ax.set_ylim(0, 92)
        ax.set_title(f"{label}: final roll error", fontsize=9)
        ax.set_xlabel("object roll (deg)")
        if k == 0:
            ax.set_ylabel("grasp error (deg, mod 180)")
        ax.legend(fontsize=7, loc="upper right")
    for fig, name in ((fig_q, "q_values_action3.png"), (fig_e, "roll_errors.png")):
        fig.tight_layout()
        fig.savefig(args.out / name)
        plt.close(fig)
    print(f"wrote {args.out / 'roll_errors.png'} and {args.out / 'q_values_action3.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
