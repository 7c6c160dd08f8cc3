"""The Gymnasium environment ``AcchServo-v0``: the visual-servoing task (``services.task``) in
the simulated cell (``services.world``), and how its images become states (``view.py``).

    import gymnasium as gym
    import services.env  # registers AcchServo-v0 and AcchServoPrecise-v0
    env = gym.make("AcchServo-v0")          # the paper's task
    env = gym.make("AcchServoPrecise-v0")   # the object anywhere, the grasp pose to a fraction of a step

The evaluation, the benchmarks and the in-process runs take the env from here; the actor
service (``services.sim_actor``) is a thin loop around it.
"""

import gymnasium as gym

ENV_ID = "AcchServo-v0"                  # the paper's task: the object at its place, the roll judged at the top
PRECISE_ENV_ID = "AcchServoPrecise-v0"   # the object anywhere near its place, the grasp pose to a fraction of a step

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="services.env.acch_servo:AcchServoEnv")
if PRECISE_ENV_ID not in gym.registry:
    gym.register(id=PRECISE_ENV_ID, entry_point="services.env.acch_servo:AcchServoEnv", kwargs={"task": "precise"})
