"""safeoc: risk-averse hierarchical RL with a Bellman-style variance of return."""

from safeoc import envs as envs  # registers the environments with Gymnasium

__version__ = "0.1.0"
