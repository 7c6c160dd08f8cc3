"""The monitor's figure: the learning curve of a run, from its ``episodes.jsonl``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.plotting import pyplot as _pyplot

from .jsonl import read_lines


def learning_curve(run_dir: Path, window: int = 50) -> Path | None:
    """Success rate and mean grasp error against episodes, and the number of states."""
    episodes_file, status_file = run_dir / "episodes.jsonl", run_dir / "status.jsonl"
    episodes = read_lines(episodes_file)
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
    statuses = read_lines(status_file)
    if statuses:
        ax3.plot([s["episodes"] for s in statuses], [s["n_states"] for s in statuses], color="tab:purple")
    ax3.set_ylabel("states (codebook size)")
    ax3.set_xlabel("episodes")
    ax1.set_title(f"Learning curve: {run_dir.name}")
    fig.tight_layout()
    path = run_dir / "learning_curve.png"
    fig.savefig(path)
    plt.close(fig)
    return path
