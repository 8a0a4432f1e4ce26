"""Environments of safeoc and their registration with Gymnasium."""

from __future__ import annotations

import gymnasium as gym

from safeoc.envs.fourrooms import (
    DEFAULT_GOAL,
    FOUR_ROOMS_LAYOUT,
    FROZEN_FOUR_ROOMS_LAYOUT,
    FourRoomsEnv,
    GridLayout,
    parse_layout,
)
from safeoc.envs.model import TabularModel, tabular_model

ENV_IDS = ("safeoc/FrozenFourRooms-v0", "safeoc/FourRooms-v0")
MAX_EPISODE_STEPS = 500


def register_envs() -> None:
    """Register the safeoc environments (idempotent)."""
    entry = "safeoc.envs.fourrooms:FourRoomsEnv"
    layouts = {ENV_IDS[0]: FROZEN_FOUR_ROOMS_LAYOUT, ENV_IDS[1]: FOUR_ROOMS_LAYOUT}
    for env_id, layout in layouts.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point=entry,
                max_episode_steps=MAX_EPISODE_STEPS,
                kwargs={"layout": layout},
            )


register_envs()

__all__ = [
    "DEFAULT_GOAL",
    "ENV_IDS",
    "FOUR_ROOMS_LAYOUT",
    "FROZEN_FOUR_ROOMS_LAYOUT",
    "MAX_EPISODE_STEPS",
    "FourRoomsEnv",
    "GridLayout",
    "TabularModel",
    "parse_layout",
    "register_envs",
    "tabular_model",
]
