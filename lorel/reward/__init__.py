"""LOReL reward learning: R(s0, s, l) = P(going from s0 to s completes instruction l).

Interface for the planner and the evaluation harness::

    from lorel.reward import load_reward
    scorer = load_reward("data/checkpoints/reward-small", device="cpu")  # run folder (best/) or checkpoint folder
    emb = scorer.encode(["open drawer"])          # (N, D) float tensor on the scorer's device
    r = scorer.score(s0, s, emb[0])               # (B,) float tensor in [0, 1], no grad, eval mode

Images for ``score``: uint8 (B, V, H, W, 3) as the env and snapshots give them, or float in [0, 1]
(B, V, 3, H, W) as a video model predicts them; numpy or torch; (B, H, W, 3) / (B, 3, H, W) mean V = 1.
s0 with B = 1 is broadcast to s's batch; ``text_emb`` is (B, D), (1, D) or (D,). Batched: no loop over B.

Text encoder: ``lorel.text.TextEncoder`` / ``load_text_encoder(name_or_path=None, pooling="mean")``
(``.encode(list[str]) -> (N, D)``, ``.dim``, ``.name``; default all-MiniLM-L6-v2 from its wheel, offline only,
cached in memory and on disk). A "-PM" checkpoint carries its own scratch encoder; ``scorer.encode`` uses it.

Checkpoints (lorel.core.checkpoint, one format for every family): ``model.safetensors`` + ``config.json``
(model class and shape, text encoder, snapshot content hash, settings, step, metrics, the episode split) and,
in ``last/``, ``train_state.pt`` for exact resume. A run folder keeps ``best/`` (best validation balanced
accuracy by default, ``--select``) and ``last/``; summary.json has best/'s figures on the test split.

Training: ``lorel reward train --snapshot S --out RUN`` (TrainConfig in train.py; ablations
``--no-flipped-negatives --no-different-negatives --no-noisy-positives --no-pretrained-lm``; "do nothing"
rows: ``--filter-do-nothing auto|on|off``); several processes with
``torchrun --nproc_per_node N -m lorel.cli reward train ...``.
Report: ``lorel reward report --checkpoint RUN --out results/reward``.
"""

from ..core.checkpoint import CheckpointError, save_checkpoint
from .checkpoint import load_checkpoint
from .model import RewardClassifier
from .sampler import PairBatch, PairSampler, RewardData, RewardDataError, eval_pairs
from .scorer import RewardScorer, load_reward
from .train import TrainConfig, train

__all__ = ["CheckpointError", "PairBatch", "PairSampler", "RewardClassifier", "RewardData", "RewardDataError",
           "RewardScorer", "TrainConfig", "eval_pairs", "load_checkpoint", "load_reward", "save_checkpoint", "train"]
