"""Dynamics fixtures on the shared 48-episode snapshot: a tiny model trained for a few dozen steps."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

# Four agents share two cores; one thread also keeps CPU training bit-reproducible.
torch.set_num_threads(1)


def _tiny_train_config(snapshot, out, **kw):
    from lorel.dynamics.train import TrainConfig

    base = dict(snapshot=str(snapshot), out=str(out), preset="tiny", steps=40, batch_size=8, lr=3e-3, warmup=5,
                decode_steps=4, val_fraction=0.25, val_episodes=8, eval_every=20, log_every=10, ckpt_every=20,
                device="cpu", threads=1, progress=False)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="session")
def tiny_dynamics(sim_snapshot_path, tmp_path_factory) -> Path:
    from lorel.dynamics.train import train

    out = tmp_path_factory.mktemp("dyn") / "tiny"
    train(_tiny_train_config(sim_snapshot_path, out))
    return out


@pytest.fixture(scope="session")
def tiny_train_config():
    """A function (snapshot, out, **overrides) -> TrainConfig of the tiny fixture run."""
    return _tiny_train_config
