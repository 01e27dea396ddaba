"""Action-conditioned video prediction: one context frame + actions -> future frames.

Train with ``lorel dynamics train --snapshot S --out RUN`` (TrainConfig in train.py); load with
``load_dynamics(RUN)`` (best/ of a run folder, or a checkpoint folder). Checkpoints are lorel.core.checkpoint's.
"""

from ..core.checkpoint import CheckpointError, save_checkpoint
from .checkpoint import LoadedDynamics, load_dynamics
from .model import Context, DynamicsConfig, LatentRecurrentPredictor, StochasticLatentPredictor

__all__ = ["CheckpointError", "Context", "DynamicsConfig", "LatentRecurrentPredictor", "LoadedDynamics",
           "StochasticLatentPredictor", "load_dynamics", "save_checkpoint"]
