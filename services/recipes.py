"""What each learning rule is trained with by default: one table for ``acch-servo train``, the
learner's and the actors' own defaults and compose.

``DEFAULT_ALGO`` is the rule the project has measured to be its best on every target at once
(quality on the 360 rolls and on held-out rolls, robustness to light, few trials, training
time; robustness to a real camera; docs, ``bench/repeatability.py`` and ``bench/reality.py``):
hindsight, 20,000 env steps under a random light and a random camera each episode, each image
smoothed (sigma 1.5 px) and its tone curve undone before labelling, on the precise task (the
object anywhere near its place, the grasp pose to a fraction of a roll step). The others keep
the budgets, exploration and light they were measured with, the ideal camera and the paper's
task (the reproduction's).

No imports from the services: every service may read this table.
"""

from __future__ import annotations

from dataclasses import dataclass

ALGOS = ("hindsight", "dyna", "q", "mc")
DEFAULT_ALGO = "hindsight"
TRAINING_LIGHTS = "0.35:1.6:1.8"     # LOW:HIGH:RATIO of --light-randomize
OFF_WORDS = ("off", "none")          # what turns --light-randomize (or --camera-randomize) off


@dataclass(frozen=True)
class Recipe:
    epsilon_episodes: int               # each actor's epsilon falls from 1 to 0.05 over these episodes
    episodes: int | None = None         # train's budget: episodes over all actors, or
    steps: int | None = None            # env steps over all actors
    light_randomize: str | None = None  # LOW:HIGH:RATIO, or None: the scene's light
    camera_randomize: str | None = None  # a CameraRandomizer preset (real), or None: the ideal camera
    smoothing_px: float = 0.0           # the view: Gaussian blur before labelling (sigma, px) ...
    tone_correction: bool = False       # ... and the tone curve read from each episode's first image
    task: str = "paper"                 # the paper's task, or "precise": the object anywhere, the grasp pose
                                        # to a fraction of a roll step (services/env/precise.py)

    def view(self) -> dict:
        """How this recipe's images become labels (``--smoothing-px``, ``--tone-correction``)."""
        return {"smoothing_px": self.smoothing_px, "tone_correction": self.tone_correction}

    def budget(self) -> str:
        return f"{self.steps} env steps" if self.steps else f"{self.episodes} episodes"


RECIPES = {
    # few trials and every light: run-to-run figures in bench/repeatability.py
    # and a real camera: bench/reality.py
    "hindsight": Recipe(epsilon_episodes=50, steps=20_000, light_randomize=TRAINING_LIGHTS,
                        camera_randomize="real", smoothing_px=1.5, tone_correction=True, task="precise"),
    # dyna about 7.5 minutes with 2 actors on 2 cores, q and mc about 10
    "dyna": Recipe(epsilon_episodes=200, episodes=5000),
    "q": Recipe(epsilon_episodes=1000, episodes=10_000),
    "mc": Recipe(epsilon_episodes=1000, episodes=10_000),
}
assert set(RECIPES) == set(ALGOS)

EPSILON_EPISODES_BY_ALGO = {algo: recipe.epsilon_episodes for algo, recipe in RECIPES.items()}


def unless_off(text: str | None) -> str | None:
    """A --light-randomize or --camera-randomize value: None for off/none (any case), else the text."""
    if text is None or text.strip().lower() in OFF_WORDS:
        return None
    return text.strip()
