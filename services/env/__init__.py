"""The Gymnasium environment ``AcchServo-v0``: the visual-servoing task (``services.task``) in
the simulated cell (``services.world``), and how its images become states (``view.py``).

    import gymnasium as gym
    import services.env  # registers AcchServo-v0
    env = gym.make("AcchServo-v0")

The evaluation, the benchmarks and the in-process runs take the env from here; the actor
service (``services.sim_actor``) is a thin loop around it.
"""

import gymnasium as gym

ENV_ID = "AcchServo-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="services.env.acch_servo:AcchServoEnv")
