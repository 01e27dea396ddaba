"""Action-conditioned video prediction: one context frame + actions -> future frames."""

from .checkpoint import CheckpointError, LoadedDynamics, load_dynamics, save_checkpoint
from .model import Context, DynamicsConfig, LatentRecurrentPredictor

__all__ = ["CheckpointError", "Context", "DynamicsConfig", "LatentRecurrentPredictor", "LoadedDynamics",
           "load_dynamics", "save_checkpoint"]
