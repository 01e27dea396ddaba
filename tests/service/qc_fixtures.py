"""Fixtures the crowd-check tests share (imported by test_qc*.py)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def reward_run(sim_snapshot_path, tmp_path_factory):
    """A 4-step reward run through the reward package's own trainer (a real checkpoint; quality is not tested)."""
    from lorel.reward.train import TrainConfig, train

    out = tmp_path_factory.mktemp("qc-reward") / "tiny"
    train(TrainConfig(snapshot=str(sim_snapshot_path), out=str(out), steps=4, n_pos=4, eval_every=2, eval_rows=16,
                      threads=1, device="cpu", progress=False, test_fraction=0.25))
    return out
