"""Learner: the shared Q-table and its updates."""
