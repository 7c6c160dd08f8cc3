"""The simulated cell, below the environment and the services that drive it (dm_control's
``Physics``, apart from the task):

| module | what |
| --- | --- |
| ``physics.py`` | the MuJoCo model of the Katana arm, its camera and the turntable: kinematics, joint noise, rendering |
| ``cell.py`` | where the object stands and how far the camera looks from, per object |
| ``objects.py``, ``meshes.py``, ``texture.py`` | an object (a textured mesh, its grasp), a user's folder read into one |
| ``builtin_objects.py``, ``catalog.py`` | the seven built-in objects, and which object ``--object`` names |
| ``camera.py``, ``light.py`` | what a real camera adds to a render, and the scene's light |
| ``palette_cache.py`` | the scene's colour palette, fitted once and cached on disk |
| ``render_cli.py`` | ``acch-servo render`` |

Nothing here knows the task (actions, goal, reward) or any service.
"""
