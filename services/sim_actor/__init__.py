"""Simulation actor: MuJoCo scene, kinematics and the AcchServo-v0 environment."""
