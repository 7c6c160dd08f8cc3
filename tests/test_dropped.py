"""Broadcasts an actor's full inbox drops unread (latest-wins: Q-tables, codebooks) are counted
in its episode summaries and in the monitor's per-actor status."""

import numpy as np

from protocol.messages import decode, encode
from services.in_process import connected_actor
from services.learner.core import LearnerSettings, TabularLearner
from services.monitor.service import Monitor
from services.session import Inbox, Item


def test_dropped_broadcasts_reach_the_summary_and_the_monitor():
    inbox = Inbox(max_bytes=100)
    inbox._put(Item("qtable", "put", "k", b"x" * 80), drop_when_full=True)     # fits
    for _ in range(3):
        inbox._put(Item("qtable", "put", "k", b"x" * 80), drop_when_full=True)  # no room: dropped
    inbox._put(Item("codebook", "put", "k", b"x" * 80), drop_when_full=True)
    assert inbox.dropped == {"qtable": 3, "codebook": 1}

    learner = TabularLearner(LearnerSettings(seed=0))
    actor = connected_actor(learner, "t-drop", 0)
    actor.inbox = inbox
    summary = actor.episode(0, 30.0, lambda: None)
    actor.env.close()
    assert summary.dropped == {"qtable": 3, "codebook": 1}
    monitor = Monitor("t-drop")
    monitor.on_episode(encode(summary))
    assert monitor.status().per_actor["0"]["dropped_broadcasts"] == 4.0
    assert decode(encode(summary)).dropped == summary.dropped
