"""Training on a real snapshot: learning, checkpoints, exact resume, refusals, the report, the CLI."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from lorel.cli import main
from lorel.data.snapshot import Snapshot, snapshot_from_folder
from lorel.dynamics import CheckpointError, load_dynamics
from lorel.core.split import split_episodes
from lorel.dynamics.report import run_report
from lorel.dynamics.train import train


def _log(path):
    with open(path / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_training_learns_and_writes_a_complete_checkpoint(tiny_dynamics, sim_snapshot_path):
    rows = _log(tiny_dynamics)
    assert [int(r["step"]) for r in rows] == [10, 20, 30, 40]
    assert float(rows[-1]["train_mse"]) < float(rows[0]["train_mse"])
    for name in ("last/model.safetensors", "last/config.json", "last/train_state.pt", "best/model.safetensors",
                 "best/config.json", "learning_curve.png", "metrics.csv", "summary.json"):
        assert (tiny_dynamics / name).is_file(), name
    assert not (tiny_dynamics / "best" / "train_state.pt").exists()
    cfg = json.loads((tiny_dynamics / "last" / "config.json").read_text())
    assert cfg["format"] == "lorel-checkpoint/2" and cfg["family"] == "dynamics"
    assert cfg["model_class"] == "LatentRecurrentPredictor"
    snap_hash = Snapshot(sim_snapshot_path).content_hash
    assert cfg["snapshot"]["content_hash"] == snap_hash
    assert cfg["step"] == 40 and cfg["world_size"] == 1
    assert cfg["train"]["batch_size"] == 8 and cfg["model"]["hidden"] == 64
    # best/ is the step with the lowest validation MSE of the two evaluations
    val = {int(r["step"]): float(r["val_mse"]) for r in rows if r["val_mse"]}
    best = json.loads((tiny_dynamics / "best" / "config.json").read_text())
    assert best["step"] == min(val, key=val.get) and best["best"]["metric"] == "val_mse"
    loaded = load_dynamics(tiny_dynamics)
    assert not loaded.model.training and loaded.config["step"] == best["step"]
    assert f"step{best['step']}" in loaded.version and snap_hash[:12] in loaded.version
    summary = json.loads((tiny_dynamics / "summary.json").read_text())
    assert summary["test_step"] == best["step"] and summary["test"]["mse"] > 0


def test_resumed_run_is_bit_identical_to_an_uninterrupted_one(tiny_dynamics, tiny_train_config, sim_snapshot_path,
                                                              tmp_path):
    out = tmp_path / "resumed"
    first = train(tiny_train_config(sim_snapshot_path, out, stop_after=20))
    assert first["stopped_early"] and first["step"] == 20
    with pytest.raises(ValueError, match="pass --resume"):
        train(tiny_train_config(sim_snapshot_path, out))
    second = train(tiny_train_config(sim_snapshot_path, out), resume=True)
    assert second["step"] == 40 and not second["stopped_early"]
    a = load_file(str(tiny_dynamics / "last" / "model.safetensors"))
    b = load_file(str(out / "last" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ra, rb = _log(tiny_dynamics), _log(out)
    assert [(r["step"], r["train_mse"], r["val_psnr"]) for r in ra] == \
        [(r["step"], r["train_mse"], r["val_psnr"]) for r in rb]


def test_resume_refuses_another_snapshot(tiny_dynamics, tiny_train_config, sim_episode_dir, tmp_path):
    few = tmp_path / "few"
    few.mkdir()
    for p in sorted(sim_episode_dir.glob("*.mcap"))[:6]:
        shutil.copy(p, few / p.name)
    other, _ = snapshot_from_folder(few, tmp_path / "snap", progress=False)
    out = tmp_path / "ckpt"
    shutil.copytree(tiny_dynamics, out)
    with pytest.raises(ValueError, match="trained on snapshot"):
        train(tiny_train_config(other, out, steps=60), resume=True)


def test_half_written_checkpoint_is_detected(tiny_dynamics, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(tiny_dynamics, bad)
    cfg = json.loads((bad / "last" / "config.json").read_text())
    cfg["step"] = 999
    (bad / "last" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="incomplete"):
        load_dynamics(bad, which="last")
    with pytest.raises(CheckpointError, match="lorel dynamics train"):
        load_dynamics(tmp_path)


def test_report_scores_held_out_episodes_against_copying(tiny_dynamics, sim_snapshot_path, tmp_path):
    rep = run_report(str(tiny_dynamics), str(tmp_path / "rep"), strip_episodes=2)
    assert len(rep["per_horizon"]) == 20
    for name in ("report.json", "table.md", "strip.png"):
        assert (tmp_path / "rep" / name).stat().st_size > 0
    # the copy baseline recomputed directly from the snapshot's test episodes (48 x 0.1, rounded)
    snap = Snapshot(sim_snapshot_path)
    test = split_episodes(len(snap), 0.25, 0.1, 0).test
    assert rep["episodes"] == len(test) == 5 and rep["held_out"].startswith("test split")
    fr = np.asarray(snap.frames[test], np.float64) / 255.0  # (N, V, T, H, W, 3)
    mse = ((fr[:, :, 1:] - fr[:, :, :1]) ** 2).mean(axis=(3, 4, 5))  # (N, V, T)
    copy_psnr = (-10 * np.log10(mse)).mean(axis=(0, 1))
    assert np.allclose([r["copy_psnr"] for r in rep["per_horizon"]], copy_psnr, atol=1e-3)
    # SSIM of a frame with itself would be 1; the baseline's later frames differ, so less
    assert all(0 < r["copy_ssim"] < 1 for r in rep["per_horizon"])
    # the tiny model has learnt something: better than copying on average over the 20 horizons
    assert rep["psnr_mean"] > rep["copy_psnr_mean"]


def test_cli_errors_name_the_problem(tmp_path, capsys):
    rc = main(["dynamics", "train", "--snapshot", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "not a snapshot" in capsys.readouterr().err
    rc = main(["dynamics", "report", "--checkpoint", str(tmp_path), "--out", str(tmp_path / "r")])
    assert rc == 2
    assert "not a dynamics checkpoint" in capsys.readouterr().err


def test_cli_report_prints_the_table(tiny_dynamics, tmp_path, capsys):
    rc = main(["dynamics", "report", "--checkpoint", str(tiny_dynamics), "--out", str(tmp_path / "r"),
               "--episodes", "4", "--strip-episodes", "1"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "| 20 |" in out and "beats copy at" in out
