"""DistributedDataParallel smoke test: torchrun, 2 CPU processes, gloo; then a resumed DDP run."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from safetensors.torch import load_file

from lorel.reward import load_reward
from lorel.reward.checkpoint import load_train_state


def _torchrun(args, cwd):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "lorel.cli", "reward", "train", *args]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def test_ddp_two_cpu_processes(sim_snapshot_path, text_cache_dir, tmp_path):
    run = tmp_path / "ddp"
    common = ["--snapshot", str(sim_snapshot_path), "--out", str(run), "--n-pos", "4", "--eval-every", "2",
              "--eval-rows", "16", "--device", "cpu", "--threads", "1", "--cache-dir", str(text_cache_dir),
              "--test-fraction", "0.25", "--quiet"]
    p = _torchrun([*common, "--steps", "2"], tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    ddp = json.loads((run / "summary.json").read_text())["ddp"]
    assert ddp["world_size"] == 2 and ddp["backend"] == "gloo"
    # Each rank drew different batches (seeds by rank); identical weights mean the gradients were all-reduced.
    assert ddp["params_in_sync"], ddp["signature"]
    cfg = json.loads((run / "last" / "config.json").read_text())
    assert cfg["world_size"] == 2 and cfg["examples"] == 2 * 12 * 2  # steps x batch x processes
    assert load_train_state(run / "last")["step"] == 2
    first = load_file(run / "last" / "model.safetensors")

    p = _torchrun([*common, "--steps", "4", "--resume"], tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    assert load_train_state(run / "last")["step"] == 4
    assert json.loads((run / "summary.json").read_text())["ddp"]["params_in_sync"]
    after = load_file(run / "last" / "model.safetensors")
    assert any(not after[k].equal(first[k]) for k in first)
    scorer = load_reward(run, cache_dir=text_cache_dir)
    assert scorer.config["world_size"] == 2
