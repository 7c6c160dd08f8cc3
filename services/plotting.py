"""Matplotlib, headless: every figure of the project is drawn through ``pyplot()``."""


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


ALGO_COLOURS = {"dyna": "tab:green", "hindsight": "tab:red", "q": "tab:blue", "mc": "tab:orange"}


def plot_runs(ax, runs: list[dict], key: str) -> None:
    """One line per training run (``{"algo", "seed", "points": [{"env_steps", key, ...}]}``):
    ``key`` against the env steps, coloured by algo."""
    for run in runs:
        ax.plot([p["env_steps"] for p in run["points"]], [p[key] for p in run["points"]], marker="o", ms=3,
                color=ALGO_COLOURS.get(run["algo"]), alpha=0.8, label=f"{run['algo']} seed {run['seed']}")


def save(fig, path, dpi: int | None = None):
    """Lay the figure out, write it to ``path`` and free it; returns ``path``."""
    fig.tight_layout()
    fig.savefig(path, **({"dpi": dpi} if dpi else {}))
    import matplotlib.pyplot as plt
    plt.close(fig)
    return path
