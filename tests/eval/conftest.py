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
