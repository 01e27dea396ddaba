"""CEM planning over action sequences with a pluggable rollout model and cost."""

from .cem import PRESETS, CEMConfig, CEMResult, cem
from .costs import CallableCost, Cost, LorelRewardCost, OracleCost
from .models import LearnedDynamics, Observation, Rollout, SimulatorModel, images_to_tensor
from .planner import MPC, EpisodeResult, Planner, PlanResult, run_task_episode

__all__ = ["PRESETS", "CEMConfig", "CEMResult", "cem", "CallableCost", "Cost", "LorelRewardCost", "OracleCost",
           "LearnedDynamics", "Observation", "Rollout", "SimulatorModel", "images_to_tensor", "EpisodeResult",
           "MPC", "Planner", "PlanResult", "run_task_episode"]
