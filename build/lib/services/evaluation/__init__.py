"""Evaluation of a trained controller over object rolls (paper section 6.2) and the figures."""
