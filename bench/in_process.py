"""The whole system in one process, no Zenoh: a learner applying (and planning on) each batch
an actor flushes, and the actor's replica refreshed from it. Shared by the benchmarks."""

from __future__ import annotations

import numpy as np

from protocol.messages import decode


def connect(learner, actor) -> None:
    """Make ``actor.publish`` feed ``learner`` directly and keep the actor's replica current."""
    replica, book = actor.replica, learner.codebook
    replica.codebook.set_rule(book.metric, book.threshold, book.budget)

    def publish(payload: bytes) -> None:
        learner.apply(decode(payload))
        learner.plan()
        learner.changed = False
        replica.codebook.extend(replica.codebook.size, book.acchs[replica.codebook.size:])
        replica.q, replica.version = learner.q.astype(np.float32), replica.version + 1
    actor.publish = publish
