"""Fixtures of the evaluation tests."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="session")
def tiny_reward(sim_snapshot_path, tmp_path_factory):
    """A reward run of 4 steps on the tiny simulated snapshot, and its text-embedding cache: (run, cache)."""
    from lorel.reward.train import TrainConfig, train

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("reph") / "tiny"
    cache = tmp_path_factory.mktemp("text-cache")
    train(TrainConfig(snapshot=str(sim_snapshot_path), out=str(out), steps=4, n_pos=4, eval_every=2, eval_rows=16,
                      threads=1, device="cpu", cache_dir=str(cache), progress=False, test_fraction=0.25))
    return out, cache


@pytest.fixture(scope="session")
def tiny_dynamics_run(sim_snapshot_path, tmp_path_factory):
    """12 steps of the tiny dynamics preset on the tiny simulated snapshot: a real, barely trained model."""
    from lorel.dynamics.train import TrainConfig, train

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("eval-dyn") / "tiny"
    train(TrainConfig(snapshot=str(sim_snapshot_path), out=str(out), preset="tiny", steps=12, batch_size=4,
                      decode_steps=2, val_fraction=0.1, val_episodes=4, eval_every=12, log_every=6, ckpt_every=12,
                      warmup=2, device="cpu", threads=1, progress=False))
    return out
