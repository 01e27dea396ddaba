"""Gold episodes in a crowd study (app.gold), on SQLite and PostgreSQL: served at the study's rate and unmarked,
taking no slot; each worker's agreement with the gold labels; the threshold that pauses a worker."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from .conftest import bearer, seed
from .qc_fixtures import reward_run  # noqa: F401 (a fixture)


def _worker(client, key, wid) -> dict:
    r = client.post("/api/crowd/session", json={"study": key, "worker_id": wid})
    assert r.status_code == 200, r.text
    return bearer(r.json()["token"])


def _make_study(client, admin, dataset_id, name="gold-study", per_worker=6, **checks) -> tuple[str, int]:
    r = client.post("/api/admin/studies", headers=admin, json={"name": name, "platform": "prolific",
                                                               "dataset_id": dataset_id,
                                                               "episodes_per_worker": per_worker})
    assert r.status_code == 201, r.text
    key, sid = r.json()["key"], r.json()["study"]["id"]
    if checks:
        c = client.patch(f"/api/admin/studies/{sid}/checks", headers=admin, json=checks)
        assert c.status_code == 200, c.text
        assert client.get(f"/api/admin/studies/{sid}/checks", headers=admin).json() == c.json()
    return key, sid


def _episode_ids(store):
    from app.models import Episode

    with store.reading() as s:
        return list(s.scalars(select(Episode.id).order_by(Episode.id)))


def test_gold_is_served_at_the_rate_looks_like_any_task_and_takes_no_slot(client, seeded, store):
    from app.models import Annotation, Episode, GoldAssignment

    admin = bearer(seeded.admin_token)
    eps = _episode_ids(store)
    gold = eps[:2]  # the default order serves the newest first, so the normal path reaches these last
    r = client.post("/api/admin/gold", headers=admin, json={"episode_ids": gold, "instruction": "open the drawer"})
    assert r.status_code == 200 and r.json() == {"added": 2, "removed": 0, "gold_episodes": 2}
    key, _ = _make_study(client, admin, seeded.dataset_id, per_worker=4, gold_rate=0.5)
    served = {}
    for w in ("W1", "W2", "W3"):
        tok = _worker(client, key, w)
        served[w] = []
        for i in range(4):
            r = client.post("/api/tasks/next", headers=tok)
            body = r.json()
            assert "gold" not in r.text.lower()
            task = body["task"]
            served[w].append(task["episode"]["id"])
            page = client.get(f"/api/episodes/{task['episode']['id']}", headers=tok)
            assert page.status_code == 200 and "gold" not in page.text.lower()
            s = client.post(f"/api/assignments/{task['assignment_id']}/submit", headers=tok,
                            json={"instruction": f"open the drawer {i}"})
            assert s.status_code == 201, s.text
        # floor(0.5 x n) gold among the first n tasks: the 2nd and the 4th
        assert [e in gold for e in served[w]] == [False, True, False, True], served[w]
    with store.reading() as s:
        on_gold = s.execute(select(Annotation.episode_id).where(Annotation.episode_id.in_(gold))).all()
        assert len(on_gold) == 6  # every worker labelled both: beyond the 2 labels an episode normally gets
        assert {e.id: e.human_labels for e in s.scalars(select(Episode).where(Episode.id.in_(gold)))} == \
            {g: 0 for g in gold}  # gold labels hold no slot
        assert len(s.scalars(select(GoldAssignment)).all()) == 6
    # the annotator page's own files say nothing of gold either
    for path in ("/annotate", "/static/annotate.js", "/static/common.js"):
        r = client.get(path)
        assert r.status_code == 200 and "gold" not in r.text.lower(), path


def test_a_gold_lease_is_resumed_and_a_repeated_submit_stores_nothing(client, seeded, store):
    admin = bearer(seeded.admin_token)
    gold = _episode_ids(store)[:1]
    client.post("/api/admin/gold", headers=admin, json={"episode_ids": gold, "instruction": "close drawer"})
    key, _ = _make_study(client, admin, seeded.dataset_id, gold_rate=1.0)
    tok = _worker(client, key, "W9")
    first = client.post("/api/tasks/next", headers=tok).json()["task"]
    again = client.post("/api/tasks/next", headers=tok).json()["task"]
    assert first["episode"]["id"] == gold[0] and again["assignment_id"] == first["assignment_id"] and again["resumed"]
    url = f"/api/assignments/{first['assignment_id']}/submit"
    assert client.post(url, headers=tok, json={"instruction": "close the drawer"}).status_code == 201
    assert client.post(url, headers=tok, json={"instruction": "close the drawer"}).status_code == 200
    r = client.post(url, headers=tok, json={"instruction": "something else"})
    assert r.status_code == 409 and "cannot be changed" in r.json()["detail"]
    # every gold episode labelled: the normal queue serves the rest
    nxt = client.post("/api/tasks/next", headers=tok).json()["task"]
    assert nxt["episode"]["id"] != gold[0]


def test_agreement_per_annotator_and_the_threshold_pauses_a_worker(client, seeded, store):
    admin = bearer(seeded.admin_token)
    gold = _episode_ids(store)[:3]
    client.post("/api/admin/gold", headers=admin, json={"episode_ids": gold, "instruction": "open the drawer"})
    key, sid = _make_study(client, admin, seeded.dataset_id, gold_rate=1.0, gold_pause_below=0.5,
                           gold_min_labels=2)
    good, bad = _worker(client, key, "GOOD1"), _worker(client, key, "BAD1")
    for tok, texts in ((good, ["open drawer", "pull the drawer open"]), (bad, ["banana sandwich", "qwerty"])):
        for t in texts:
            task = client.post("/api/tasks/next", headers=tok).json()["task"]
            assert client.post(f"/api/assignments/{task['assignment_id']}/submit", headers=tok,
                               json={"instruction": t}).status_code == 201
    r = client.post("/api/tasks/next", headers=bad)
    assert r.status_code == 403 and "paused" in r.json()["detail"] and "0.50" in r.json()["detail"]
    assert client.post("/api/tasks/next", headers=good).json()["task"] is not None

    rows = client.get("/api/admin/gold/annotators", headers=admin, params={"study_id": sid}).json()
    names = [r["annotator"] for r in rows]
    assert len(rows) == 2 and "BAD1" in names[0]  # lowest agreement first
    b = next(r for r in rows if "BAD1" in r["annotator"])
    g = next(r for r in rows if "GOOD1" in r["annotator"])
    assert b["gold_labels"] == g["gold_labels"] == 2
    assert b["mean_similarity"] < 0.5 < g["mean_similarity"] and b["paused"] and not g["paused"]
    assert b["mean_reward"] is None and b["reward_labels"] == 0  # no `lorel qc score` run yet

    c = client.patch(f"/api/admin/studies/{sid}/checks", headers=admin, json={"clear_pause": True})
    assert c.json()["gold_pause_below"] is None
    assert client.post("/api/tasks/next", headers=bad).status_code == 200


def test_gold_from_procedural_labels_and_bad_requests(client, store, small_episode_dir):
    from app.models import Annotation, GoldEpisode

    sd = seed(store, small_episode_dir, procedural=True)
    admin = bearer(sd.admin_token)
    r = client.post("/api/admin/gold", headers=admin, json={"dataset_id": sd.dataset_id, "count": 3, "seed": 1})
    assert r.status_code == 200 and r.json()["added"] == 3
    with store.reading() as s:
        proc = dict(s.execute(select(Annotation.episode_id, Annotation.text)
                              .where(Annotation.source == "procedural")).all())
        gold = s.scalars(select(GoldEpisode)).all()
    assert all(g.instruction == proc[g.episode_id] and g.source == "procedural" for g in gold)
    listed = client.get("/api/admin/gold", headers=admin).json()
    assert [g["episode_id"] for g in listed] == sorted(g.episode_id for g in gold)
    assert client.post("/api/admin/gold", headers=admin, json={"dataset_id": sd.dataset_id,
                                                               "count": 99}).status_code == 409
    assert client.post("/api/admin/gold", headers=admin, json={"episode_ids": [999999]}).status_code == 404
    assert client.post("/api/admin/gold", headers=admin, json={}).status_code == 422
    assert client.post("/api/admin/gold/remove", headers=admin,
                       json={"episode_ids": [gold[0].episode_id]}).json()["gold_episodes"] == 2
    assert client.get("/api/admin/gold", headers=bearer(sd.annotator_tokens[0])).status_code == 403
    assert client.patch("/api/admin/studies/999/checks", headers=admin, json={"gold_rate": 0.1}).status_code == 404
    st = client.post("/api/admin/studies", headers=admin, json={"name": "x", "dataset_id": sd.dataset_id}).json()
    assert client.patch(f"/api/admin/studies/{st['study']['id']}/checks", headers=admin,
                        json={"gold_rate": 1.5}).status_code == 422


def test_gold_without_a_procedural_label_is_refused_whole(seeded, store):
    from app.gold import GoldError, add_gold
    from app.models import GoldEpisode

    with pytest.raises(GoldError, match="no procedural label"):
        with store.writing() as s:
            add_gold(s, _episode_ids(store)[:2], created_by="t")
    with store.reading() as s:
        assert s.scalars(select(GoldEpisode)).all() == []


def test_agreement_shows_the_reward_score_once_labels_are_scored(client, seeded, store, reward_run):  # noqa: F811
    from app.models import LabelScore
    from app.qc import score_labels

    admin = bearer(seeded.admin_token)
    gold = _episode_ids(store)[:2]
    client.post("/api/admin/gold", headers=admin, json={"episode_ids": gold, "instruction": "open the drawer"})
    key, sid = _make_study(client, admin, seeded.dataset_id, gold_rate=1.0)
    tok = _worker(client, key, "R1")
    for t in ("open drawer", "close the drawer"):
        task = client.post("/api/tasks/next", headers=tok).json()["task"]
        client.post(f"/api/assignments/{task['assignment_id']}/submit", headers=tok, json={"instruction": t})
    assert client.get("/api/admin/gold/annotators", headers=admin).json()[0]["mean_reward"] is None
    score_labels(store, reward_run, others=2, progress=False)
    with store.reading() as s:
        own = [x.own_score for x in s.scalars(select(LabelScore))]
    row = client.get("/api/admin/gold/annotators", headers=admin, params={"study_id": sid}).json()[0]
    assert row["reward_labels"] == 2 and row["mean_reward"] == pytest.approx(sum(own) / 2, abs=1e-4)
