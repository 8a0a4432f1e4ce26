"""Figures: the grid world, learning curves with bands, heat maps, trajectories."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
