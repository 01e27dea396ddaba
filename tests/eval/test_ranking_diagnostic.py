"""scripts/ranking_diagnostic.py: its AUC against the pairwise definition, and the script end to end on a tiny
reward run (tables consistent with the rolled candidates it records), with the Pixel column and a dynamics
model's predicted frames too."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lorel.envs import TASKS
from lorel.reward.train import roc_auc

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))
import ranking_diagnostic as rd  # noqa: E402


def test_auc_is_the_pairwise_auc_and_none_for_one_class():
    rng = np.random.default_rng(3)
    s = np.round(rng.random(50), 1)  # ties
    y = rng.random(50) < 0.3
    assert rd.auc(s, y) == pytest.approx(roc_auc(s, y))
    assert rd.auc(s, np.zeros(50, bool)) is None and rd.auc(s, np.ones(50, bool)) is None
    assert rd.auc(np.array([0.9, 0.1]), np.array([True, False])) == 1.0


def test_elite_column_is_the_success_share_of_cems_elites():
    """elite: of the top-scored candidates CEM would keep (10 %, at least 2), the share that succeed."""
    y = [False] * 16 + [True] * 4  # 20 candidates: 2 elites
    rows = [{"task": t, "success": y, "scores": [list(range(20)), list(range(20))[::-1]]} for t in TASKS]
    tab = rd.summarise(rows, ["right", "wrong"])
    assert rd.elite_count(20, 0.1) == 2 and rd.elite_count(200, 0.1) == 20
    for t in TASKS:
        assert tab[t]["scorers"]["right"]["elite"] == 1.0 and tab[t]["scorers"]["wrong"]["elite"] == 0.0
        assert tab[t]["scorers"]["right"]["top1"] == 1.0
    half = rd.summarise(rows, ["right", "wrong"], elite_frac=0.4)  # 8 elites, 4 of them successes
    assert half["close_drawer"]["scorers"]["right"]["elite"] == 0.5
    # a tie is broken by candidate order, as argmax breaks it for top-1
    tied = [{"task": t, "success": [True, False, False], "scores": [[1.0, 1.0, 1.0]]} for t in TASKS]
    assert rd.summarise(tied, ["s"])["open_drawer"]["scorers"]["s"]["elite"] == 0.5


def test_end_to_end_tables_follow_the_rows(tiny_reward, tmp_path):
    ckpt, cache = tiny_reward
    out = tmp_path / "out"
    env = {**os.environ, "LOREL_CACHE_DIR": str(cache), "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1",
           "TRANSFORMERS_OFFLINE": "1"}
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "ranking_diagnostic.py"), "--checkpoint", str(ckpt),
                        "--label", "a", "--checkpoint", str(ckpt), "--label", "b", "--starts", "2",
                        "--candidates", "5", "--workers", "1", "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    for name in ("ranking.json", "ranking.md", "ranking.png"):
        assert (out / name).stat().st_size > 0
    res = json.loads((out / "ranking.json").read_text())
    rows = res["rows"]
    assert sorted((r["task"], r["start"]) for r in rows) == sorted((t, k) for t in TASKS for k in range(2))
    for r in rows:
        assert len(r["success"]) == 5 and len(r["scores"]) == 2 and all(len(s) == 5 for s in r["scores"])
        assert r["success"] == [p > TASKS[r["task"]].tolerance for p in r["progress"]]  # success is progress's test
        assert r["scores"][0] == pytest.approx(r["scores"][1], abs=1e-6)  # the same checkpoint twice
    for t in TASKS:
        mine = [r for r in rows if r["task"] == t]
        v = res["table"][t]
        assert v["base"] == pytest.approx(np.mean([np.mean(r["success"]) for r in mine]))
        top = np.mean([r["success"][int(np.argmax(r["scores"][0]))] for r in mine])
        assert v["scorers"]["a"]["top1"] == pytest.approx(top)
        elite = np.mean([np.asarray(r["success"])[np.argsort(-np.asarray(r["scores"][0]), kind="stable")[:2]].mean()
                         for r in mine])  # 5 candidates: CEM keeps 2
        assert v["scorers"]["a"]["elite"] == pytest.approx(elite)
    assert "| close_drawer |" in (out / "ranking.md").read_text() and "a elite" in (out / "ranking.md").read_text()
    assert res["config"]["mug_slides"] == "limited"  # the scene the reward's training data came from
    # asked for the other scene, the script refuses the reward rather than rank in physics it never saw
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "ranking_diagnostic.py"), "--checkpoint", str(ckpt),
                        "--mug-slides", "unlimited", "--out", str(tmp_path / "o2")],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert p.returncode == 2 and "was trained on limited data" in p.stderr, p.stderr[-2000:]


def test_pixel_column_and_predicted_frames(tiny_reward, tiny_dynamics_run, tmp_path):
    ckpt, cache = tiny_reward
    out = tmp_path / "out"
    env = {**os.environ, "LOREL_CACHE_DIR": str(cache), "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1",
           "TRANSFORMERS_OFFLINE": "1"}
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "ranking_diagnostic.py"), "--checkpoint", str(ckpt),
                        "--label", "a", "--pixel", "--dynamics", str(tiny_dynamics_run), "--starts", "1",
                        "--candidates", "6", "--workers", "1", "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads((out / "ranking.json").read_text())
    assert res["labels"] == ["a", "pixel"]
    for r in res["rows"]:
        assert len(r["scores"]) == 2 and len(r["pred_scores"]) == 2
        assert all(len(s) == 6 for s in r["scores"] + r["pred_scores"])
        assert max(r["scores"][1]) <= 0 and max(r["pred_scores"][1]) <= 0  # minus a mean squared error
        assert len(set(r["scores"][1])) > 1  # different futures, different distances to the goal image
        # the predicted frames are not the simulator's: the same reward scores them differently
        assert r["pred_scores"][0] != pytest.approx(r["scores"][0], abs=1e-6)
    for t in TASKS:
        mine = [r for r in res["rows"] if r["task"] == t]
        for field, tab in (("scores", res["table"]), ("pred_scores", res["table_predicted"])):
            for i, lab in enumerate(res["labels"]):
                top = np.mean([r["success"][int(np.argmax(r[field][i]))] for r in mine])
                assert tab[t]["scorers"][lab]["top1"] == pytest.approx(top)
    md = (out / "ranking.md").read_text()
    assert "pixel top-1" in md and "predicts for the same actions" in md
    # a reward run given as the dynamics model is refused with its name, before any rollout
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "ranking_diagnostic.py"), "--checkpoint", str(ckpt),
                        "--dynamics", str(ckpt), "--out", str(tmp_path / "o2")],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert p.returncode == 2 and str(ckpt) in p.stderr, p.stderr[-2000:]
    assert not (tmp_path / "o2").exists()
    # draws of z need a model that has one
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "ranking_diagnostic.py"), "--checkpoint", str(ckpt),
                        "--dynamics", str(tiny_dynamics_run), "--latent-samples", "2", "--out", str(tmp_path / "o3")],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert p.returncode == 2 and "deterministic model" in p.stderr, p.stderr[-2000:]


def test_a_missing_checkpoint_is_named(tmp_path):
    missing = tmp_path / "nope"
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "ranking_diagnostic.py"), "--checkpoint",
                        str(missing), "--out", str(tmp_path / "o")], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2 and str(missing) in p.stderr
