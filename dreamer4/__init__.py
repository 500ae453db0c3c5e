"""Dreamer 4 reproducibility suite."""
