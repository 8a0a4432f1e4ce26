"""Tabular Safe Option-Critic: readable learner, compiled engine, exact evaluation."""
