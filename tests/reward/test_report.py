"""Reward report on the tiny run (plumbing and metric correctness; quality comes from the real run)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from lorel.cli import main
from lorel.envs import TASKS
from lorel.reward.report import reward_report, roc_auc


def test_roc_auc_matches_pairwise_definition():
    rng = np.random.default_rng(0)
    s = np.round(rng.random(200), 1)  # many ties
    y = rng.random(200) < 0.3
    pos, neg = s[y], s[~y]
    ref = ((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (len(pos) * len(neg))
    assert roc_auc(s, y) == pytest.approx(ref)
    assert roc_auc(np.r_[0.1, 0.9], np.r_[False, True]) == 1.0
    assert np.isnan(roc_auc(np.r_[0.1, 0.9], np.r_[True, True]))


def test_report_files_and_fields(tiny_run, tmp_path, text_cache_dir, monkeypatch):
    monkeypatch.setenv("LOREL_CACHE_DIR", str(text_cache_dir))
    out = tmp_path / "report"
    rep = reward_report(tiny_run, out, fresh_episodes=2, top=3, progress=False)
    for name in TASKS:
        assert (out / f"ranking_{name}.png").stat().st_size > 5000
    assert (out / "roc.png").is_file() and (out / "report.json").is_file()
    ho = rep["held_out"]
    assert set(ho) >= {"acc", "precision", "recall", "roc_auc", "acc_positive", "acc_flipped", "acc_different"}
    assert 0 <= ho["acc"] <= 1
    with open(out / "heldout_scores.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == ho["pairs"]
    test_eps = set(json.loads((tiny_run / "best" / "config.json").read_text())["split"]["test_episodes"])
    assert rep["held_out_split"] == "test" and len(test_eps) == 12
    assert {int(r["episode"]) for r in rows} <= test_eps
    with open(out / "rankings.csv", newline="") as f:
        ranks = list(csv.DictReader(f))
    assert len(ranks) == 6 * len(test_eps)
    for t in TASKS.values():
        mine = [float(r["score"]) for r in ranks if r["instruction"] == t.instruction]
        assert mine == sorted(mine, reverse=True)
        assert rep["rankings"][t.instruction]["episodes"] == len(test_eps)
    fr = rep["fresh"]
    assert fr["episodes"] == 2 and set(fr["tasks"]) == {t.instruction for t in TASKS.values()}
    assert json.loads((out / "report.json").read_text())["held_out"] == ho


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["reward", "train", "--snapshot", str(tmp_path / "nope"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "lorel: error:" in err and "nope" in err and "manifest.json" in err
    assert main(["reward", "report", "--checkpoint", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "not a checkpoint" in capsys.readouterr().err
