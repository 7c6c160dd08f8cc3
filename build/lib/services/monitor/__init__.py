"""Monitor: convergence tracking."""
