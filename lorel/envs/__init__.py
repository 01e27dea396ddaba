"""Simulated tabletop: `LorelTabletop-v0` plus the six evaluation tasks."""

import gymnasium as gym

from .scene import DEFAULT_MUG_SLIDES, MUG_SLIDES
from .tabletop import (HORIZON, STATE_DIM, STATE_NAMES, LorelTabletopEnv, SceneLayout, TaskStart,
                       random_layout)
from .tasks import TASKS, Task

ENV_ID = "LorelTabletop-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="lorel.envs.tabletop:LorelTabletopEnv", max_episode_steps=HORIZON)

__all__ = ["DEFAULT_MUG_SLIDES", "ENV_ID", "HORIZON", "MUG_SLIDES", "STATE_DIM", "STATE_NAMES", "LorelTabletopEnv",
           "SceneLayout", "TASKS", "Task", "TaskStart", "random_layout"]
