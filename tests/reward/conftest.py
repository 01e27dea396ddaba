"""Reward fixtures on top of the shared 48-episode snapshot: a tiny trained run, a shared text cache."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

# Four agents share two cores; one thread also makes CPU training bit-reproducible.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def text_cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("text-cache")


@pytest.fixture(scope="session")
def text_encoder(text_cache_dir):
    from lorel.text import TextEncoder

    return TextEncoder(cache_dir=text_cache_dir)


def _tiny_config(snapshot, out, cache_dir, **kw):
    from lorel.reward.train import TrainConfig

    base = dict(snapshot=str(snapshot), out=str(out), steps=4, n_pos=4, eval_every=2, eval_rows=16, threads=1,
                device="cpu", cache_dir=str(cache_dir), progress=False, test_fraction=0.25)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="session")
def tiny_config():
    """Factory: a TrainConfig of a few 12-sample steps (keeps every training test in seconds)."""
    return _tiny_config


@pytest.fixture(scope="session")
def tiny_run(sim_snapshot_path, text_cache_dir, tmp_path_factory) -> Path:
    """A 4-step run on the 48-episode snapshot (weights barely trained: for plumbing, not quality)."""
    from lorel.reward.train import train

    out = tmp_path_factory.mktemp("runs") / "tiny"
    train(_tiny_config(sim_snapshot_path, out, text_cache_dir))
    return out
