"""The simulation actor service (``acch-servo actor``): a thin loop around the ``AcchServo-v0``
environment (``services.env``) that acts from its replica of the learner's tables and publishes
transitions over Zenoh (``actor.py``; its batches, outbox, replica, shard and config beside it).

Importing it registers ``AcchServo-v0`` too (``services.env`` does), as it always has.
"""

import services.env  # noqa: F401  (registers AcchServo-v0)
