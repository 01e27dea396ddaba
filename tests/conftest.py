"""Shared fixtures: a small real simulated dataset, collected once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

SIM_EPISODES = 48


@pytest.fixture(scope="session", autouse=True)
def episodes_root(tmp_path_factory) -> Path:
    """Ingest only takes folders under the episodes root: the tests' folders all lie under pytest's base temp
    (set in the environment, so `lorel` subprocesses see it too)."""
    root = tmp_path_factory.getbasetemp()
    old = os.environ.get("LOREL_EPISODES_ROOT")
    os.environ["LOREL_EPISODES_ROOT"] = str(root)
    yield root
    if old is None:
        os.environ.pop("LOREL_EPISODES_ROOT", None)
    else:
        os.environ["LOREL_EPISODES_ROOT"] = old


@pytest.fixture(scope="session")
def sim_episode_dir(tmp_path_factory) -> Path:
    """48 random-policy episodes (seeds 1000..1047) as MCAP files, with procedural labels."""
    from lorel.data.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("episodes")
    collect(CollectConfig(out=str(out), episodes=SIM_EPISODES, seed=1000, workers=2), progress=False)
    return out


@pytest.fixture(scope="session")
def sim_snapshot_path(sim_episode_dir, tmp_path_factory) -> Path:
    """A snapshot of those episodes with every procedural label (do-nothing rows flagged)."""
    from lorel.data.snapshot import snapshot_from_folder

    path, problems = snapshot_from_folder(sim_episode_dir, tmp_path_factory.mktemp("snap") / "snapshot",
                                          progress=False)
    assert not problems
    return path


@pytest.fixture(scope="session")
def output_dir() -> Path:
    """Where tests leave files worth looking at (screenshots, plots): test-output/ in the repo."""
    d = Path(__file__).resolve().parent.parent / "test-output"
    d.mkdir(exist_ok=True)
    return d
