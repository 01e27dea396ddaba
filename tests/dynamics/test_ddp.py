"""Two CPU processes under torchrun (gloo): DDP training runs, rank 0 saves, replicas stay identical."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from lorel.dynamics import load_dynamics


def test_torchrun_two_processes(sim_snapshot_path, tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [str(torchrun), "--standalone", "--nproc_per_node", "2", "-m", "lorel.cli", "dynamics", "train",
           "--snapshot", str(sim_snapshot_path), "--out", str(out), "--preset", "tiny", "--steps", "6",
           "--batch-size", "8", "--decode-steps", "2", "--eval-every", "6", "--log-every", "3", "--ckpt-every", "6",
           "--val-fraction", "0.25", "--val-episodes", "4", "--threads", "1", "--no-progress", "--device", "cpu"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    start = proc.stdout.index("{")
    result = json.loads(proc.stdout[start:proc.stdout.index("\n}", start) + 2])
    assert result["world_size"] == 2 and result["step"] == 6
    assert result["ddp"]["params_in_sync"] is True and result["ddp"]["backend"] == "gloo"
    cfg = json.loads((out / "last" / "config.json").read_text())
    assert cfg["world_size"] == 2 and cfg["step"] == 6
    assert load_dynamics(out).config["train"]["batch_size"] == 8
