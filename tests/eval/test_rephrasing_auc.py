"""Rephrasing AUC: the statistics against hand computations, and the script end to end on a tiny reward run."""

from __future__ import annotations

import json
import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lorel.envs import TASKS
from lorel.eval import rephrasing_auc as ra
from lorel.eval.harness import CATEGORIES, rephrasings
from lorel.reward.train import roc_auc

ROOT = Path(__file__).resolve().parents[2]


def _pairwise_auc(s, y):
    pos, neg = s[y], s[~y]
    return ((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (len(pos) * len(neg))


def test_auc_rows_matches_the_pairwise_definition():
    rng = np.random.default_rng(1)
    s = np.round(rng.random((5, 40)), 1)  # many ties
    y = rng.random((5, 40)) < 0.4
    y[4] = False  # one class only
    got = ra.auc_rows(s, y)
    for r in range(4):
        assert got[r] == pytest.approx(_pairwise_auc(s[r], y[r]))
        assert got[r] == pytest.approx(roc_auc(s[r], y[r]))
    assert np.isnan(got[4])


def test_phrase_table_covers_the_suite():
    table = ra.phrase_table()
    reph = rephrasings()
    expected = {(t, c, p) for t in TASKS for c in CATEGORIES for p in reph[t][c]}
    assert {(t, c, p) for t, c, _, p in table} == expected
    assert len(table) == sum(len(reph[t][c]) for t in TASKS for c in CATEGORIES)


def test_analyse_against_a_hand_computation():
    table = ra.phrase_table()
    rng = np.random.default_rng(0)
    n = 60
    success = rng.random((n, len(TASKS))) < 0.3
    a = rng.random((len(table), n)).astype(np.float32)
    res = ra.analyse({"a": a, "b": a.copy()}, success, table, bootstrap=40, seed=3, progress=False)
    col = {t: i for i, t in enumerate(TASKS)}
    ck = res["checkpoints"]["a"]
    for cat in CATEGORIES:
        per_task = []
        for t in TASKS:
            rows = [i for i, (tt, c, _, _) in enumerate(table) if tt == t and c == cat]
            per_task.append(np.mean([_pairwise_auc(a[i], success[:, col[t]]) for i in rows]))
        assert ck["categories"][cat]["auc"] == pytest.approx(np.mean(per_task), abs=1e-4)
        # Slot j: the j-th phrase of every task, averaged over tasks; the spread is over slots.
        slots = []
        for j in range(len(rephrasings()["close_drawer"][cat])):
            rows = [i for i, (tt, c, jj, _) in enumerate(table) if c == cat and jj == j]
            slots.append(np.mean([_pairwise_auc(a[i], success[:, col[table[i][0]]]) for i in rows]))
        assert ck["categories"][cat]["slot_auc"] == pytest.approx(slots, abs=1e-4)
        assert ck["categories"][cat]["slot_min"] == pytest.approx(min(slots), abs=1e-4)
        if len(slots) > 1:
            assert ck["categories"][cat]["slot_sd"] == pytest.approx(np.std(slots, ddof=1), abs=1e-4)
    d = res["differences"]["a"]
    for cat in ra.REPHRASED:
        assert d[cat]["minus_original"] == pytest.approx(ck["categories"][cat]["auc"] -
                                                         ck["categories"]["original"]["auc"], abs=2e-4)
        lo, hi = d[cat]["ci95"]
        assert lo <= hi
    # Labels without "/" are one group: the mean of two identical checkpoints is either of them.
    assert res["groups"] == {"all": ["a", "b"]} and res["group_differences"] == {}
    assert res["group_means"]["all"]["unseen_noun"] == d["unseen_noun"]
    # Two groups of identical checkpoints: their paired difference is exactly zero on every resample,
    # and a group mean is the mean of its members.
    b = a + 0.3 * success[:, [col[t] for t, *_ in table]].T  # follows success: a higher AUC
    res = ra.analyse({"x/a": a, "y/a": a.copy(), "y/b": b}, success, table, bootstrap=40, progress=False)
    assert res["groups"] == {"x": ["x/a"], "y": ["y/a", "y/b"]}
    ya = res["checkpoints"]["y/a"]["categories"]["unseen_verb"]["auc"]
    yb = res["checkpoints"]["y/b"]["categories"]["unseen_verb"]["auc"]
    assert res["group_means"]["y"]["unseen_verb"]["auc"] == pytest.approx((ya + yb) / 2, abs=2e-4)
    diff = res["group_differences"]["y"]
    assert diff["versus"] == "x"
    assert diff["unseen_verb"]["difference"] == pytest.approx((yb - ya) / 2, abs=2e-4)
    assert diff["unseen_verb"]["ci95"][0] > 0
    res = ra.analyse({"x/a": a, "y/a": a.copy()}, success, table, bootstrap=40, progress=False)
    for k, v in res["group_differences"]["y"].items():
        if k != "versus":
            assert v["difference"] == 0 and v["ci95"] == [0.0, 0.0], k


def test_the_report_writes_n_a_where_an_auc_is_undefined():
    # Two episodes: a task without a success (or without a failure) has no AUC; the report says "n/a"
    # instead of failing to format it.
    table = ra.phrase_table()
    a = np.random.default_rng(1).random((len(table), 2)).astype(np.float32)
    success = np.zeros((2, len(TASKS)), bool)
    res = ra.analyse({"x/a": a, "y/a": a + 0.1}, success, table, bootstrap=20, progress=False)
    res["seeds"] = [0, 1]
    assert res["checkpoints"]["x/a"]["categories"]["original"]["auc"] is None
    text = ra.markdown(res)
    assert "| original | n/a |" in text and "### y − x" in text
    # Close drawer with one success and one failure: its AUC is defined and printed; its bootstrap CI, over
    # resamples of two episodes, may or may not be.
    success[0, 0] = True
    res = ra.analyse({"x/a": a, "y/a": a + 0.1}, success, table, bootstrap=20, progress=False)
    res["seeds"] = [0, 1]
    auc = res["checkpoints"]["x/a"]["categories"]["original"]["auc"]
    assert auc is not None and f"| original | {auc:.3f} |" in ra.markdown(res)


def test_text_specificity():
    table = ra.phrase_table()
    rng = np.random.default_rng(2)
    n = 80
    success = rng.random((n, len(TASKS))) < 0.3
    orig = {t: i for i, (t, c, _, _) in enumerate(table) if c == "original"}
    # Text-blind: every phrase gets the same score for an episode.
    blind = np.repeat(rng.random((1, n)), len(table), axis=0)
    sp = ra.specificity(blind, success, table)
    assert sp["mean"] == 0 and set(sp["tasks"]) == set(TASKS)
    s = rng.random((len(table), n))
    sp = ra.specificity(s, success, table)
    tasks = list(TASKS)
    for k, t in enumerate(tasks):
        own = _pairwise_auc(s[orig[t]], success[:, k])
        other = np.mean([_pairwise_auc(s[orig[u]], success[:, k]) for u in tasks if u != t])
        assert sp["tasks"][t] == pytest.approx(own - other, abs=1e-4)
        assert sp["cross_auc"][t][t] == pytest.approx(own, abs=1e-4)


def test_paired_bootstrap_separates_a_real_gap():
    """Original scores follow success, the rephrasings' are noise: the CI of the difference sits below 0."""
    table = ra.phrase_table()
    rng = np.random.default_rng(5)
    n = 200
    success = rng.random((n, len(TASKS))) < 0.3
    col = {t: i for i, t in enumerate(TASKS)}
    s = rng.random((len(table), n))
    for i, (t, c, _, _) in enumerate(table):
        if c == "original":
            s[i] += 0.8 * success[:, col[t]]
    d = ra.analyse({"m": s}, success, table, bootstrap=200, progress=False)["differences"]["m"]
    for cat in ra.REPHRASED:
        assert d[cat]["ci95"][1] < 0
        assert abs(d[cat]["auc"] - 0.5) < 0.1  # noise


def test_run_end_to_end_with_cache_and_hand_check(tiny_reward, tmp_path, monkeypatch):
    ckpt, cache = tiny_reward
    monkeypatch.setenv("LOREL_CACHE_DIR", str(cache))
    out = tmp_path / "out"
    res = ra.run([str(ckpt), str(ckpt)], out, labels=["one", "two"], episodes=7, chunk=4, bootstrap=20,
                 progress=False)
    for name in ("rephrasing_auc.json", "rephrasing_auc.md", "rephrasing_auc.png", "phrase_auc.csv"):
        assert (out / name).stat().st_size > 0
    assert sorted(p.name for p in (out / "episodes").iterdir()) == ["chunk_00000.npz", "chunk_00001.npz",
                                                                    "meta.json"]
    # The table covers every phrase of the suite, for each checkpoint.
    with open(out / "phrase_auc.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    reph = rephrasings()
    for lab in ("one", "two"):
        mine = {(r["task"], r["category"], r["phrase"]) for r in rows if r["checkpoint"] == lab}
        assert mine == {(t, c, p) for t in TASKS for c in CATEGORIES for p in reph[t][c]}
    md = (out / "rephrasing_auc.md").read_text()
    assert all(c in md for c in CATEGORIES) and "all: mean of 2 checkpoints" in md and "Text specificity" in md
    # Hand check: score the cached episodes with the ordinary scorer and rank them ourselves.
    eps = ra.fresh_episodes(out / "episodes", 7, chunk=4, progress=False)
    assert eps.meta["seeds"] == [ra.DEFAULT_SEED, ra.DEFAULT_SEED + 6]
    from lorel.reward.scorer import load_reward

    scorer = load_reward(ckpt)
    checked = 0
    for r in res["checkpoints"]["one"]["phrases"]:
        y = eps.success[:, list(TASKS).index(r["task"])]
        if r["category"] not in ("original", "unseen_noun") or r["index"] > 1:
            continue
        if y.all() or not y.any():
            assert r["auc"] is None
            continue
        s = scorer.score(eps.s0, eps.sT, scorer.encode([r["phrase"]])[0]).cpu().numpy()
        assert r["auc"] == pytest.approx(_pairwise_auc(s, y), abs=1e-4)
        checked += 1
    assert checked > 0, "no task had both outcomes in 7 episodes"
    # A rerun reuses the cached episodes (no simulation) and gives the same figures.
    monkeypatch.setattr(ra, "_fresh_episodes", lambda *a, **k: pytest.fail("episodes were collected again"))
    again = ra.run([str(ckpt), str(ckpt)], out, labels=["one", "two"], episodes=7, chunk=4, bootstrap=20,
                   progress=False)
    assert again["checkpoints"] == res["checkpoints"]
    # A cache collected under other settings is refused with what differs.
    with pytest.raises(ra.RephrasingAUCError, match="other settings.*seed_start"):
        ra.run([str(ckpt)], out, episodes=7, chunk=4, seed=5, bootstrap=0, progress=False)


def test_cli_errors_name_the_problem(tiny_reward, tmp_path):
    script = ROOT / "scripts" / "rephrasing_auc.py"
    missing = tmp_path / "nope"
    p = subprocess.run([sys.executable, str(script), "--checkpoint", str(missing), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2 and "rephrasing_auc: error:" in p.stderr and str(missing) in p.stderr
    not_ckpt = tmp_path / "empty"
    not_ckpt.mkdir()
    p = subprocess.run([sys.executable, str(script), "--checkpoint", str(not_ckpt), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2 and "not a checkpoint" in p.stderr
    afile = tmp_path / "file"
    afile.write_text("x")
    with pytest.raises(ra.RephrasingAUCError, match="not a folder"):
        ra.run([str(tiny_reward[0])], afile, episodes=2, progress=False)
    with pytest.raises(ra.RephrasingAUCError, match="label"):
        ra.run([str(tiny_reward[0])], tmp_path / "o2", labels=["a", "b"], episodes=2, progress=False)


def test_fresh_episodes_come_from_the_scene_the_rewards_were_trained_in(tiny_reward, tmp_path):
    """A reward trained on unlimited mug-slide data is scored on episodes of that scene (recorded in the cache's
    meta.json, so a cache of the other scene is refused); rewards of two scenes in one run are refused."""
    import shutil

    from lorel.core.checkpoint import find_checkpoint

    other = tmp_path / "unlimited_reward"
    shutil.copytree(tiny_reward[0], other)
    cfg_path = find_checkpoint(other) / "config.json"
    cfg = json.loads(cfg_path.read_text())
    assert cfg["snapshot"]["mug_slides"] == "limited"
    cfg["snapshot"]["mug_slides"] = "unlimited"
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(ra.RephrasingAUCError, match="different mug-slide scenes"):
        ra.run([str(tiny_reward[0]), str(other)], tmp_path / "o", labels=["a", "b"], episodes=2, progress=False)
    caches = {}
    for scene in ("limited", "unlimited"):
        caches[scene] = tmp_path / scene
        eps = ra.fresh_episodes(caches[scene], 2, chunk=2, progress=False, mug_slides=scene)
        assert json.loads((caches[scene] / "meta.json").read_text())["mug_slides"] == scene
        assert eps.meta["mug_slides"] == scene
    # the same seeds, other physics: the mugs start elsewhere, so the first frames differ
    assert not np.array_equal(ra.fresh_episodes(caches["limited"], 2, chunk=2, progress=False).s0,
                              ra.fresh_episodes(caches["unlimited"], 2, chunk=2, progress=False,
                                                mug_slides="unlimited").s0)
    # run() collects in each reward's own scene: each is refused the other scene's cache
    for reward, wrong in ((other, "limited"), (tiny_reward[0], "unlimited")):
        with pytest.raises(ra.RephrasingAUCError, match="other settings .*mug_slides"):
            ra.run([str(reward)], tmp_path / "o", episodes=2, chunk=2, episodes_dir=caches[wrong], progress=False)
