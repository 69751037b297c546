"""Runnable scripts: evaluation, training, benchmarks (python -m experiments.NAME)."""
