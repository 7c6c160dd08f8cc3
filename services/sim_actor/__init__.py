"""Simulation actor: the Katana physics (``physics.py``: model, kinematics, joint noise,
rendering), the visual-servoing task (``services.task``), the ``AcchServo-v0`` environment that puts
them together (``env.py``) and the Zenoh actor loop around it (``actor.py``).

    import gymnasium as gym
    import services.sim_actor  # registers AcchServo-v0
    env = gym.make("AcchServo-v0")
"""

import gymnasium as gym

ENV_ID = "AcchServo-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="services.sim_actor.env:AcchServoEnv")
