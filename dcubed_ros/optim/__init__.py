"""Trajectory optimisation: the shape cost and metric, the task problem optimisers solve, D-Cubed and the
baselines, and the evaluation runner."""
