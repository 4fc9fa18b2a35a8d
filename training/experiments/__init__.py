"""Experiments that reproduce the paper's tables and figures; each writes to ``docs/results/``."""
