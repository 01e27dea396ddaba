"""The reward model checks the crowd (app.qc), on both backends: scores are the model's own, resumable,
flagged on the admin view; the informative queue order (app.label_order); LeRobot export from the admin API."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sqlalchemy import select

from .conftest import bearer, make_settings, seed
from .qc_fixtures import reward_run  # noqa: F401 (a fixture)


def _add_labels(store, annotator_ids, rows) -> list[int]:
    """rows: (episode position, text, did_nothing, excluded); returns the annotation ids."""
    from app.models import Annotation, Episode

    with store.writing() as s:
        eps = list(s.scalars(select(Episode.id).order_by(Episode.id)))
        ids = []
        for k, (pos, text, dn, ex) in enumerate(rows):
            a = Annotation(episode_id=eps[pos], annotator_id=annotator_ids[k % len(annotator_ids)], text=text,
                           did_nothing=dn, excluded=ex, source="human")
            s.add(a)
            s.flush()
            ids.append(a.id)
    return ids


def _ends(path, cameras, n):
    from lorel.data.episode import EpisodeReader

    with EpisodeReader(path) as r:
        return np.stack([r.frame(c, 0) for c in cameras]), np.stack([r.frame(c, n - 1) for c in cameras])


def test_scores_are_the_models_own_and_other_episode_scores_and_a_rerun_skips_them(store, seeded, reward_run):
    from lorel.reward import load_reward

    from app.models import Annotation, Episode, LabelScore
    from app.qc import model_key, other_episodes, score_labels

    ids = _add_labels(store, seeded.annotator_ids, [(1, "open drawer", False, False),
                                                     (2, "move white mug left", False, False),
                                                     (3, "turn faucet right", False, False),
                                                     (4, "", True, False),  # did nothing: the nothing filter's
                                                     (5, "close drawer", False, True)])  # excluded: left out
    rep = score_labels(store, reward_run, others=3, seed=5, progress=False)
    assert (rep.scored, rep.already, rep.not_scorable, rep.problems) == (3, 0, 1, [])
    assert rep.model == model_key(reward_run) and rep.model.startswith("reward:")

    scorer = load_reward(reward_run)
    with store.reading() as s:
        eps = {e.id: e for e in s.scalars(select(Episode))}
        pool = sorted(eps)
        rows = s.execute(select(LabelScore, Annotation).join(Annotation, Annotation.id == LabelScore.annotation_id)
                         .order_by(LabelScore.annotation_id)).all()
    assert [a.id for _, a in rows] == ids[:3]
    for ls, a in rows:
        picks = [a.episode_id] + other_episodes(pool, a.episode_id, 3, 5, a.id)
        assert len(set(picks)) == 4
        ends = [_ends(eps[e].path, eps[e].cameras, eps[e].num_frames) for e in picks]
        want = scorer.score(np.stack([x for x, _ in ends]), np.stack([y for _, y in ends]),
                            scorer.encode([a.text])[0]).numpy()
        assert ls.own_score == pytest.approx(float(want[0]), abs=1e-5)
        assert ls.other_max == pytest.approx(float(want[1:].max()), abs=1e-5)
        assert ls.other_mean == pytest.approx(float(want[1:].mean()), abs=1e-5)
        assert ls.other_episode_id == picks[1 + int(np.argmax(want[1:]))]
        assert ls.higher_elsewhere == int((want[1:] > want[0]).sum()) and ls.others == 3

    again = score_labels(store, reward_run, others=3, seed=5, progress=False)
    assert (again.scored, again.already) == (0, 3)
    with store.reading() as s:
        assert s.scalar(select(LabelScore.id).order_by(LabelScore.id.desc()).limit(1)) == rows[-1][0].id


def test_an_interrupted_scoring_keeps_whole_chunks_and_a_rerun_finishes(store, seeded, reward_run, monkeypatch):
    from lorel.reward import load_reward

    import app.qc as qc
    from app.models import LabelScore

    _add_labels(store, seeded.annotator_ids, [(i, f"move black mug {d}", False, False)
                                              for i, d in zip(range(5), ["left", "right", "up", "down", "left"])])
    monkeypatch.setattr(qc, "CHUNK", 2)

    class Dies(type(load_reward(reward_run))):
        calls = 0

        def score(self, *a, **k):  # the real model; the job is killed during its second chunk
            Dies.calls += 1
            if Dies.calls == 2:
                raise KeyboardInterrupt
            return super().score(*a, **k)

    real = load_reward(reward_run)
    dying = Dies(real.model, real.config)
    with pytest.raises(KeyboardInterrupt):
        qc.score_labels(store, reward_run, others=2, scorer=dying, progress=False)
    with store.reading() as s:
        assert len(s.scalars(select(LabelScore)).all()) == 2  # the first chunk, whole
    rep = qc.score_labels(store, reward_run, others=2, progress=False)
    assert (rep.scored, rep.already) == (3, 2)
    with store.reading() as s:
        assert len(set(s.scalars(select(LabelScore.annotation_id)))) == 5


def test_flagged_view_sorts_filters_and_is_admin_only(client, store, seeded, reward_run):
    from app.qc import score_labels

    _add_labels(store, seeded.annotator_ids, [(i, t, False, False) for i, t in enumerate(
        ["open drawer", "close drawer", "turn faucet left", "move white mug up", "move black mug right"])])
    score_labels(store, reward_run, others=4, progress=False)
    admin = bearer(seeded.admin_token)
    everything = client.get("/api/admin/qc/labels", headers=admin, params={"threshold": 1, "margin": 1}).json()
    assert everything["total"] == everything["flagged"] == 5 and len(everything["items"]) == 5
    own = [i["own_score"] for i in everything["items"]]
    assert own == sorted(own) and all("low own score" in i["reasons"] for i in everything["items"])
    desc = client.get("/api/admin/qc/labels", headers=admin,
                      params={"threshold": 1, "margin": 1, "sort": "own_score", "desc": True}).json()["items"]
    assert [i["own_score"] for i in desc] == sorted(own, reverse=True)
    gap = client.get("/api/admin/qc/labels", headers=admin,
                     params={"threshold": 1, "margin": 1, "sort": "gap", "desc": True}).json()["items"]
    gaps = [i["other_max"] - i["own_score"] for i in gap]
    # sorted on the stored scores; the response rounds them, so neighbours may swap by a rounding step
    assert all(a >= b - 2e-4 for a, b in zip(gaps, gaps[1:]))
    # threshold 0 and margin 1 flag nothing (no score is below 0 or more than 1 above another)
    none = client.get("/api/admin/qc/labels", headers=admin, params={"threshold": 0, "margin": 1}).json()
    assert none["flagged"] == 0 and none["items"] == []
    shown = client.get("/api/admin/qc/labels", headers=admin,
                       params={"threshold": 0, "margin": 1, "flagged": False}).json()["items"]
    assert len(shown) == 5 and not any(i["flagged"] for i in shown)
    # a margin flag: the label whose best other episode beats it most, at a margin just under that gap
    top = max(gap, key=lambda i: i["other_max"] - i["own_score"])
    if top["other_max"] > top["own_score"]:
        m = round(top["other_max"] - top["own_score"] - 1e-4, 6)
        hit = client.get("/api/admin/qc/labels", headers=admin, params={"threshold": 0, "margin": max(m, 0)}).json()
        assert top["annotation_id"] in [i["annotation_id"] for i in hit["items"]]
        assert all(i["reasons"] == ["fits another episode better"] for i in hit["items"])
    assert client.get("/api/admin/qc/labels", headers=admin, params={"sort": "nope"}).status_code == 422
    assert client.get("/api/admin/qc/labels", headers=admin, params={"threshold": 2}).status_code == 422
    assert client.get("/api/admin/qc/labels", headers=bearer(seeded.annotator_tokens[0])).status_code == 403


def test_score_cli_names_a_bad_checkpoint(tmp_path, sqlite_url):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "lorel.cli", "qc", "score", "--checkpoint", str(tmp_path / "nope"),
                        "--database-url", sqlite_url], capture_output=True, text=True)
    assert r.returncode == 2 and "nope: no such checkpoint folder" in r.stderr


# --- what to label next ------------------------------------------------------------------------------------------

def test_coverage_order_takes_each_rare_change_before_repeating_one():
    from app.label_order import coverage_order

    sigs = [["move white mug left"]] * 6 + [["open drawer"]] * 2 + [["turn faucet left"]] \
        + [["open drawer", "turn faucet left"]]
    order, why = coverage_order(sigs)
    assert sorted(order) == list(range(len(sigs)))
    # bits: mug -log2(6/10) = 0.74, drawer -log2(3/10) = 1.74, faucet -log2(2/10) = 2.32, each divided by
    # 1 + its copies chosen: both rare changes first, then one more of each, then the common change comes
    # before a third drawer
    assert order[:3] == [9, 8, 6] and order[3] in range(6) and order.index(7) > order[3]
    assert why[6] == "open drawer (3 of 10 episodes; 1 before it)"


@pytest.fixture
def labelled(store, small_episode_dir):
    return seed(store, small_episode_dir, procedural=True)


def test_informative_order_serves_the_highest_priority_first(labelled, store, tmp_path, db_url):
    from fastapi.testclient import TestClient

    from app.label_order import compute_priorities
    from app.main import create_app
    from app.models import EpisodePriority

    rep = compute_priorities(store, "sim", method="rarity", progress=False)
    assert rep["episodes"] == 8 and rep["method"] == "rarity"
    with store.reading() as s:
        pr = {p.episode_id: p.priority for p in s.scalars(select(EpisodePriority))}
    best = max(pr, key=pr.get)
    runs = {}
    for order in ("default", "informative"):
        settings = make_settings(db_url, tmp_path / f"data-{order}", queue_order=order)
        with TestClient(create_app(settings, store)) as c:
            tok = labelled.annotator_tokens[0 if order == "default" else 1]
            runs[order] = c.post("/api/tasks/next", headers=bearer(tok)).json()["task"]["episode"]["id"]
    assert runs["informative"] == best
    assert runs["default"] == max(pr)  # the default order: newest first among equals
    if best != max(pr):
        assert runs["default"] != runs["informative"]


def test_a_study_can_choose_the_informative_order(labelled, client, store):
    from app.label_order import compute_priorities
    from app.models import EpisodePriority

    compute_priorities(store, "sim", progress=False)
    with store.reading() as s:
        pr = {p.episode_id: p.priority for p in s.scalars(select(EpisodePriority))}
    admin = bearer(labelled.admin_token)
    st = client.post("/api/admin/studies", headers=admin, json={"name": "ordered", "platform": "prolific",
                                                                "dataset_id": labelled.dataset_id}).json()
    r = client.patch(f"/api/admin/studies/{st['study']['id']}/checks", headers=admin,
                     json={"label_order": "informative"})
    assert r.status_code == 200 and r.json()["label_order"] == "informative"
    tok = client.post("/api/crowd/session", json={"study": st["key"], "worker_id": "W1"}).json()["token"]
    task = client.post("/api/tasks/next", headers=bearer(tok)).json()["task"]
    assert task["episode"]["id"] == max(pr, key=pr.get)
    assert client.patch(f"/api/admin/studies/{st['study']['id']}/checks", headers=admin,
                        json={"label_order": "sideways"}).status_code == 422


def test_uncertainty_priorities_come_from_the_reward_model(labelled, store, reward_run):
    from app.label_order import OrderError, compute_priorities
    from app.models import EpisodePriority

    with pytest.raises(OrderError, match="needs a reward checkpoint"):
        compute_priorities(store, "sim", method="uncertainty", progress=False)
    rep = compute_priorities(store, "sim", method="uncertainty", checkpoint=reward_run, progress=False)
    assert rep["method"].startswith("uncertainty:reward:")
    with store.reading() as s:
        rows = s.scalars(select(EpisodePriority)).all()
    assert len(rows) == 8 and all(0 <= r.priority <= 1 and "entropy" in r.reason for r in rows)


# --- LeRobot export from the admin API (issue 13) ------------------------------------------------------------

def test_admin_writes_a_lerobot_dataset_of_an_export(labelled, client, store, tmp_path):
    import pandas as pd

    from app.models import Annotation

    admin = bearer(labelled.admin_token)
    ex = client.post("/api/admin/exports", headers=admin,
                     json={"dataset_id": labelled.dataset_id, "name": "for-lerobot",
                           "filters": {"drop_did_nothing": True, "episodes": "labelled"}})
    assert ex.status_code == 201, ex.text
    ex = ex.json()
    r = client.post(f"/api/admin/exports/{ex['id']}/lerobot", headers=admin)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["created"] is True and body["out"] == ex["path"] + "-lerobot"
    with store.reading() as s:
        kept = [t for t, dn in s.execute(select(Annotation.text, Annotation.did_nothing)) if not dn]
    info = json.loads(open(f"{body['out']}/meta/info.json").read())
    assert info["total_episodes"] == len(kept) == body["episodes"]
    tasks = pd.read_parquet(f"{body['out']}/meta/tasks.parquet")
    assert set(tasks.index) == set(kept)
    again = client.post(f"/api/admin/exports/{ex['id']}/lerobot", headers=admin).json()
    assert again == {"export_id": ex["id"], "out": body["out"], "created": False}
    assert client.post("/api/admin/exports/999999/lerobot", headers=admin).status_code == 404
    assert client.post(f"/api/admin/exports/{ex['id']}/lerobot",
                       headers=bearer(labelled.annotator_tokens[0])).status_code == 403


def test_cli_marks_gold_and_computes_priorities(tmp_path, sqlite_url, small_episode_dir):
    import subprocess
    import sys

    from app.db import Store
    from app.models import EpisodePriority, GoldEpisode

    store = Store(make_settings(sqlite_url, tmp_path / "data"))
    seed(store, small_episode_dir, procedural=True)

    def run(*args):
        return subprocess.run([sys.executable, "-m", "lorel.cli", "qc", *args, "--database-url", sqlite_url],
                              capture_output=True, text=True)

    r = run("gold", "add", "--dataset", "sim", "--count", "3")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["added"] == 3
    r = run("gold", "add", "--dataset", "sim")
    assert r.returncode == 2 and "--dataset needs --count" in r.stderr
    r = run("priorities", "--dataset", "sim", "--quiet")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["episodes"] == 8
    r = run("priorities", "--dataset", "nope", "--quiet")
    assert r.returncode == 2 and "no dataset 'nope'" in r.stderr
    with store.reading() as s:
        assert len(s.scalars(select(GoldEpisode)).all()) == 3
        assert len(s.scalars(select(EpisodePriority)).all()) == 8
    store.dispose()
