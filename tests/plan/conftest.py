"""Planner fixtures: tiny real checkpoints (dynamics and reward) trained on the shared 48-episode snapshot."""

from __future__ import annotations

import base64
import io
from pathlib import Path

import numpy as np
import pytest
import torch

# Four agents share two cores; one thread also keeps CPU training bit-reproducible.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def plan_dynamics_ckpt(sim_snapshot_path, tmp_path_factory) -> Path:
    """12 steps of the tiny preset: a real, barely trained model (plumbing, not quality)."""
    from lorel.dynamics.train import TrainConfig, train

    out = tmp_path_factory.mktemp("plan-dyn") / "tiny"
    train(TrainConfig(snapshot=str(sim_snapshot_path), out=str(out), preset="tiny", steps=12, batch_size=4,
                      decode_steps=2, val_fraction=0.1, val_episodes=4, eval_every=12, log_every=6, ckpt_every=12,
                      warmup=2, device="cpu", threads=1, progress=False))
    return out


@pytest.fixture(scope="session")
def plan_text_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("plan-text-cache")


@pytest.fixture(scope="session")
def plan_reward_run(sim_snapshot_path, plan_text_cache, tmp_path_factory) -> Path:
    """A 4-step reward run through the reward package's own trainer."""
    from lorel.reward.train import TrainConfig, train

    out = tmp_path_factory.mktemp("plan-reward") / "tiny"
    train(TrainConfig(snapshot=str(sim_snapshot_path), out=str(out), steps=4, n_pos=4, eval_every=2, eval_rows=16,
                      threads=1, device="cpu", cache_dir=str(plan_text_cache), progress=False, test_fraction=0.25))
    return out


@pytest.fixture(scope="session")
def plan_scorer(plan_reward_run, plan_text_cache):
    from lorel.reward import load_reward

    return load_reward(plan_reward_run, cache_dir=plan_text_cache)


@pytest.fixture(scope="session")
def start_view():
    """A real first frame (V=1) and its simulator state, from the open-drawer task start."""
    from lorel.envs import TASKS, LorelTabletopEnv

    env = LorelTabletopEnv()
    obs, info = env.reset(seed=3, options={"layout": TASKS["open_drawer"].start(np.random.default_rng(3))})
    state = env.get_state()
    env.close()
    return obs["image"], state, info["state"]


def _png_b64(img: np.ndarray, fmt: str = "PNG") -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format=fmt)
    return base64.b64encode(buf.getvalue()).decode()


@pytest.fixture(scope="session")
def png_b64():
    """A function (H, W, 3) uint8 [, "PNG"/"JPEG"] -> base64 string of the encoded image."""
    return _png_b64
