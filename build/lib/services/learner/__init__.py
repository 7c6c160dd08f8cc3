"""Learner: the shared Q-table and its updates (``core``), the service around them (``service``)
and its checkpoints; ``load_trained`` reads a checkpoint for acting on it."""

from .checkpoint import CheckpointError, Trained, load_trained

__all__ = ["CheckpointError", "Trained", "load_trained"]
