"""The JSON API on both backends: auth, the annotator loop, bad input (4xx, nothing changed), crowd studies,
admin filters and review, statistics, agreement, export."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image
from sqlalchemy import func, select

from app.models import Annotation, Assignment, Base, Token
from lorel.data.episode import EpisodeReader
from lorel.data.snapshot import Snapshot

from .conftest import bearer


def table_counts(store) -> dict:
    with store.read() as s:
        return {t.name: s.scalar(select(func.count()).select_from(t)) for t in Base.metadata.sorted_tables}


def label(client, token, text="", **flags):
    r = client.post("/api/tasks/next", headers=bearer(token))
    assert r.status_code == 200, r.text
    task = r.json()["task"]
    r = client.post(f"/api/assignments/{task['assignment_id']}/submit", headers=bearer(token),
                    json={"instruction": text, **flags})
    assert r.status_code == 201, r.text
    return task, r.json()


# --- auth ----------------------------------------------------------------------------------------------------

def test_auth_anonymous_401_annotator_403_tokens_hashed(client, seeded):
    ann = bearer(seeded.annotator_tokens[0])
    for path in ["/api/me", "/api/admin/datasets", "/api/episodes/1"]:
        r = client.get(path)
        assert r.status_code == 401 and "sign in" in r.json()["detail"] and r.headers["www-authenticate"] == "Bearer"
    assert client.post("/api/tasks/next", headers=bearer("lorel_not-a-real-token")).status_code == 401
    spec = client.get("/openapi.json").json()
    admin_routes = [(m.upper(), path) for path, ops in spec["paths"].items() if path.startswith("/api/admin")
                    for m in ops]
    assert len(admin_routes) >= 15
    for method, path in admin_routes:
        url = path.replace("{dataset_id}", "1").replace("{annotation_id}", "1").replace("{user_id}", "1")
        assert client.request(method, url, headers=ann, json={}).status_code == 403, (method, path)
        assert client.request(method, url, json={}).status_code == 401, (method, path)
    assert client.get("/api/admin/datasets", headers=bearer(seeded.admin_token)).status_code == 200
    with seeded.store.read() as s:
        hashes = list(s.scalars(select(Token.token_hash)))
    assert seeded.admin_token not in hashes and all(len(h) == 64 for h in hashes)


# --- the annotator loop --------------------------------------------------------------------------------------

def test_next_frames_submit_retry(client, seeded):
    h = bearer(seeded.annotator_tokens[0])
    r = client.post("/api/tasks/next", headers=h).json()
    task = r["task"]
    ep = task["episode"]
    assert (ep["num_frames"], ep["cameras"], ep["frame_width"]) == (21, ["lorel_front"], 64)
    assert client.post("/api/tasks/next", headers=h).json()["task"]["assignment_id"] == task["assignment_id"]

    png = client.get(ep["frames_url"], headers=h)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    sheet = np.asarray(Image.open(io.BytesIO(png.content)).convert("RGB"))
    assert sheet.shape == (64, 21 * 64, 3)
    with seeded.store.read() as s:
        path = s.scalar(select(Assignment).where(Assignment.id == task["assignment_id"])).episode.path
    with EpisodeReader(path) as rd:
        for i in (0, 7, 20):  # frame-exact and lossless: tile i is frame i
            assert np.array_equal(sheet[:, i * 64:(i + 1) * 64], rd.frame("lorel_front", i))
    assert client.get(ep["frames_url"], headers={**h, "If-None-Match": png.headers["etag"]}).status_code == 304

    body = {"instruction": "open the drawer"}
    first = client.post(f"/api/assignments/{task['assignment_id']}/submit", headers=h, json=body)
    again = client.post(f"/api/assignments/{task['assignment_id']}/submit", headers=h, json=body)
    assert (first.status_code, again.status_code) == (201, 200)
    assert again.json()["annotation"]["duplicate"] and again.json()["annotation"]["id"] == first.json()["annotation"]["id"]
    assert first.json()["progress"]["done"] == 1
    changed = client.post(f"/api/assignments/{task['assignment_id']}/submit", headers=h,
                          json={"instruction": "close the drawer"})
    assert changed.status_code == 409
    with seeded.store.read() as s:
        assert s.scalar(select(func.count(Annotation.id))) == 1
    # The next episode comes without a reload, and it is a different one.
    nxt = client.post("/api/tasks/next", headers=h).json()["task"]
    assert nxt["episode"]["id"] != ep["id"]


def test_annotators_see_only_their_episodes(client, seeded):
    h0, h1 = bearer(seeded.annotator_tokens[0]), bearer(seeded.annotator_tokens[1])
    ep = client.post("/api/tasks/next", headers=h0).json()["task"]["episode"]
    assert client.get(f"/api/episodes/{ep['id']}", headers=h1).status_code == 404
    assert client.get(ep["frames_url"], headers=h1).status_code == 404
    assert client.get(f"/api/episodes/{ep['id']}", headers=bearer(seeded.admin_token)).status_code == 200
    assert client.get("/api/episodes/99999", headers=bearer(seeded.admin_token)).status_code == 404


def test_bad_input_is_refused_and_changes_nothing(client, seeded, tmp_path):
    h = bearer(seeded.annotator_tokens[0])
    other = bearer(seeded.annotator_tokens[1])
    admin = bearer(seeded.admin_token)
    task = client.post("/api/tasks/next", headers=h).json()["task"]
    sub = f"/api/assignments/{task['assignment_id']}/submit"
    before = table_counts(seeded.store)
    cases = [
        (sub, h, {"json": {"instruction": ""}}, 422, "write what the robot did"),
        (sub, h, {"json": {"instruction": "   \n "}}, 422, "write what the robot did"),
        (sub, h, {"json": {"instruction": "x" * 2000}}, 422, "at most 1000"),
        (sub, h, {"json": {"instruction": "a\x00b"}}, 422, "control"),
        (sub, h, {"json": {"instruction": "ok", "did_nothing": True, "cant_tell": True}}, 422, "not both"),
        (sub, h, {"json": {"instruction": 5}}, 422, "string"),
        (sub, h, {"json": {"instruction": "ok", "admin": True}}, 422, "extra"),
        (sub, h, {"content": b'{"instruction": "open', "headers": {"content-type": "application/json"}}, 422, "JSON"),
        (sub, h, {"json": {"instruction": "x" * 70_000}}, 413, "Too Large"),
        # Someone else's assignment answers exactly as a missing one (issue 12 item 11).
        (sub, other, {"json": {"instruction": "not mine"}}, 404, f"no assignment {task['assignment_id']} for you"),
        ("/api/assignments/424242/submit", h, {"json": {"instruction": "hi"}}, 404, "no assignment 424242 for you"),
        (sub, h, {"json": {"instruction": "", "did_nothing": "yes"}}, 422, "valid boolean"),
        (sub, h, {"json": {"instruction": "", "cant_tell": 1}}, 422, "valid boolean"),
        (sub, h, {"json": {"instruction": "", "did_nothing": "true"}}, 422, "valid boolean"),
        ("/api/assignments/abc/submit", h, {"json": {"instruction": "hi"}}, 422, "integer"),
        ("/api/assignments/0/submit", h, {"json": {"instruction": "hi"}}, 422, "greater than"),
        ("/api/admin/datasets/1/ingest", admin, {"json": {"folder": "../.."}}, 422, ".."),
        ("/api/admin/datasets/1/ingest", admin, {"json": {"folder": "/etc"}}, 422, "relative"),
        ("/api/admin/datasets/1/ingest", admin, {"json": {"folder": "a/../../x"}}, 422, ".."),
        ("/api/admin/datasets/1/ingest", admin, {"json": {"folder": "x\x00y"}}, 422, "relative"),
        ("/api/admin/datasets/1/ingest", admin, {"json": {"folder": "nonexistent"}}, 422, "no folder"),
        ("/api/admin/exports", admin, {"json": {"dataset_id": 1, "name": "../escape"}}, 422, "pattern"),
        ("/api/admin/exports", admin, {"json": {"dataset_id": 1, "name": ".hidden"}}, 422, "pattern"),
        ("/api/admin/exports", admin, {"json": {"dataset_id": 777}}, 404, "no dataset"),
        ("/api/admin/annotations/review", admin, {"json": {"action": "exclude", "ids": [5555], "reason": "x"}}, 404,
         "nothing was changed"),
        ("/api/admin/annotations/review", admin, {"json": {"action": "exclude", "ids": [1], "reason": ""}}, 422,
         "reason"),
        ("/api/admin/users", admin, {"json": {"name": "<b>x</b>"}}, 422, "pattern"),
        ("/api/admin/annotations/review", admin,
         {"json": {"action": "exclude", "ids": [1], "reason": "x", "free_slot": "no"}}, 422, "valid boolean"),
    ]
    for url, headers, kw, status, msg in cases:
        kw = dict(kw)
        r = client.post(url, headers={**headers, **kw.pop("headers", {})}, **kw)
        assert r.status_code == status, (url, kw, r.status_code, r.text)
        assert msg.lower() in r.text.lower(), (url, r.text)
    for bad in ["/static/../app/main.py", "/static/%2e%2e/app/main.py", "/static/..%2fapp%2fmain.py"]:
        r = client.get(bad)
        assert r.status_code == 404 and "create_app" not in r.text, bad
    assert table_counts(seeded.store) == before
    assert not (seeded.store.settings.data_dir.parent / "escape").exists()


def test_text_is_stored_exactly_as_typed(client, seeded):
    nasty = '<script>alert("x")</script> & "quotes" \u00e9\u4e2d'
    label(client, seeded.annotator_tokens[0], nasty)
    items = client.get("/api/admin/annotations", headers=bearer(seeded.admin_token)).json()["items"]
    assert [i["instruction"] for i in items] == [nasty]


# --- crowd ---------------------------------------------------------------------------------------------------

def test_crowd_study_sign_in_and_completion_code(client, seeded):
    admin = bearer(seeded.admin_token)
    r = client.post("/api/admin/studies", headers=admin,
                    json={"name": "pilot", "platform": "mturk", "dataset_id": seeded.dataset_id,
                          "episodes_per_worker": 2, "completion_code": "LOREL-OK"})
    assert r.status_code == 201, r.text
    key = r.json()["key"]
    assert r.json()["link"].endswith(f"/annotate?study={key}")
    s1 = client.post("/api/crowd/session", json={"study": key, "worker_id": "A1B2C3", "assignment_id": "asg-1"})
    assert s1.status_code == 200, s1.text
    tok = s1.json()["token"]
    assert s1.json()["user"]["external_worker_id"] == "A1B2C3" and s1.json()["goal"] == 2
    for i in range(2):
        r = client.post("/api/tasks/next", headers=bearer(tok), json={"external_assignment_id": "asg-1"}).json()
        assert r["progress"]["completion_code"] is None
        done = client.post(f"/api/assignments/{r['task']['assignment_id']}/submit", headers=bearer(tok),
                           json={"instruction": f"move the mug {i}"}).json()
    assert done["progress"] == {"done": 2, "goal": 2, "available": done["progress"]["available"],
                                "completion_code": "LOREL-OK"}
    r = client.post("/api/tasks/next", headers=bearer(tok)).json()
    assert r["task"] is None and r["progress"]["completion_code"] == "LOREL-OK"
    # The same worker coming back (with the secret of the first visit) is the same annotator; without the
    # secret the worker id alone does not sign in; an unknown study is refused.
    secret = s1.json()["secret"]
    assert secret.startswith("crowd_")
    s2 = client.post("/api/crowd/session", json={"study": key, "worker_id": "A1B2C3", "secret": secret}).json()
    assert s2["user"]["id"] == s1.json()["user"]["id"] and s2["secret"] is None
    r = client.post("/api/crowd/session", json={"study": key, "worker_id": "A1B2C3"})
    assert r.status_code == 401 and "another browser" in r.json()["detail"]
    assert client.post("/api/crowd/session", json={"study": "study_nope", "worker_id": "W"}).status_code == 401
    assert client.post("/api/crowd/session", json={"study": key, "worker_id": "../../x"}).status_code == 422
    with seeded.store.read() as s:
        assert set(s.scalars(select(Assignment.external_assignment_id))) == {"asg-1"}


# --- admin ---------------------------------------------------------------------------------------------------

def _label_some(client, seeded):
    t = seeded.annotator_tokens
    label(client, t[0], "open the drawer")
    label(client, t[1], "open drawer")
    label(client, t[0], "", did_nothing=True)
    label(client, t[1], "nothing happened")
    label(client, t[2], "Open the drawer.")
    label(client, t[2], "", cant_tell=True)


def test_admin_filters_review_and_stats(client, seeded):
    _label_some(client, seeded)
    admin = bearer(seeded.admin_token)

    def texts(**params):
        r = client.get("/api/admin/annotations", headers=admin, params=params)
        assert r.status_code == 200, r.text
        return sorted(i["instruction"] for i in r.json()["items"])

    assert len(texts()) == 6
    assert texts(flag="did_nothing") == [""]
    assert texts(flag="any") == ["", ""]
    assert texts(nothing=True) == ["nothing happened"]
    assert texts(q="DRAWER") == ["Open the drawer.", "open drawer", "open the drawer"]
    assert texts(annotator_id=seeded.annotator_ids[1]) == ["nothing happened", "open drawer"]
    assert texts(q="100%_") == []

    ids = client.get("/api/admin/annotations/ids", headers=admin, params={"nothing": True}).json()
    ids += client.get("/api/admin/annotations/ids", headers=admin, params={"flag": "did_nothing"}).json()
    r = client.post("/api/admin/annotations/review", headers=admin,
                    json={"action": "exclude", "ids": ids, "reason": "robot did nothing"})
    assert r.json() == {"action": "exclude", "changed": 2, "unchanged": 0, "slots_freed": 2, "slots_retaken": 0}
    assert texts(excluded="exclude") == ["", "Open the drawer.", "open drawer", "open the drawer"]
    assert texts(excluded="only") == ["", "nothing happened"]
    hist = client.get(f"/api/admin/annotations/{ids[0]}/reviews", headers=admin).json()
    assert [(h["action"], h["reason"], h["admin"]) for h in hist] == [("exclude", "robot did nothing", "boss")]
    client.post("/api/admin/annotations/review", headers=admin,
                json={"action": "restore", "ids": [ids[0]], "reason": "it did move a little"})
    assert texts(excluded="only") == [""]
    assert len(client.get(f"/api/admin/annotations/{ids[0]}/reviews", headers=admin).json()) == 2

    top = client.get("/api/admin/stats/instructions", headers=admin).json()
    assert top[0] == {"instruction": "open the drawer", "count": 2}  # "Open the drawer." normalised
    people = {p["annotator"]: p for p in client.get("/api/admin/stats/annotators", headers=admin).json()}
    assert people["annotator0"]["labels"] == 2 and people["annotator0"]["did_nothing"] == 1
    assert people["annotator2"]["cant_tell"] == 1 and people["annotator1"]["median_time_s"] >= 0
    ds = client.get("/api/admin/datasets", headers=admin).json()[0]
    assert ds["episodes"] == 8 and sum(ds["by_human_labels"].values()) == 8
    assert ds["by_human_labels"]["2"] + ds["by_human_labels"]["1"] >= 3


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_agreement_puts_disagreeing_pairs_first(client, seeded):
    t = seeded.annotator_tokens
    label(client, t[0], "open the drawer")
    label(client, t[1], "open the drawer please")  # same episode (episodes with labels are finished first)
    label(client, t[0], "turn the faucet to the left")
    label(client, t[1], "push the black mug right")
    rows = client.get("/api/admin/agreement", headers=bearer(seeded.admin_token)).json()
    assert len(rows) == 2
    assert rows[0]["similarity"] < rows[1]["similarity"]
    assert {lab["instruction"] for lab in rows[0]["labels"]} == {"turn the faucet to the left",
                                                                 "push the black mug right"}
    assert rows[1]["similarity"] > 0.8


def test_export_api_writes_a_recorded_snapshot(client, seeded):
    _label_some(client, seeded)
    admin = bearer(seeded.admin_token)
    excl = client.get("/api/admin/annotations/ids", headers=admin, params={"nothing": True}).json()
    client.post("/api/admin/annotations/review", headers=admin, json={"action": "exclude", "ids": excl, "reason": "junk"})
    r = client.post("/api/admin/exports", headers=admin,
                    json={"dataset_id": seeded.dataset_id, "name": "v1",
                          "filters": {"drop_cant_tell": True, "episodes": "labelled"}})
    assert r.status_code == 201, r.text
    rec = r.json()
    snap = Snapshot(rec["path"])
    snap.verify()
    from app.export import export_names

    # Annotators appear under their pseudonyms (tests/service/test_integrity.py checks those in detail).
    alias = export_names(seeded.store, dict(zip(seeded.annotator_ids, ["annotator0", "annotator1", "annotator2"])))
    name_of = {alias[i]: f"annotator{k}" for k, i in enumerate(seeded.annotator_ids)}
    rows = sorted((lab["instruction"], name_of[lab["annotator"]], lab["did_nothing"], lab["cant_tell"])
                  for lab in snap.labels)
    assert rows == [("Open the drawer.", "annotator2", False, False), ("do nothing", "annotator0", True, False),
                    ("open drawer", "annotator1", False, False), ("open the drawer", "annotator0", False, False)]
    assert snap.manifest["filters"]["drop_cant_tell"] and snap.manifest["filters"]["excluded"] == "left out"
    assert snap.manifest["store"]["exported_by"] == "boss"
    assert rec["content_hash"] == snap.content_hash and rec["counts"]["labels"] == 4
    assert len(snap) == len({lab["episode_id"] for lab in snap.labels})  # only labelled episodes
    listed = client.get("/api/admin/exports", headers=admin).json()
    assert [(x["id"], x["created_by"], x["content_hash"]) for x in listed] == [(rec["id"], "boss", snap.content_hash)]
    assert client.post("/api/admin/exports", headers=admin,
                       json={"dataset_id": seeded.dataset_id, "name": "v1"}).status_code == 409


def test_missing_episode_file_is_410(client, seeded):
    h = bearer(seeded.annotator_tokens[0])
    ep = client.post("/api/tasks/next", headers=h).json()["task"]["episode"]
    from app.media import cache_path
    from app.models import Episode

    with seeded.store.writing() as s:
        row = s.get(Episode, ep["id"])
        cache_path(seeded.store.settings.cache_dir, row.content_hash).unlink()
        row.path = "/nonexistent/ep.mcap"
    r = client.get(ep["frames_url"], headers=h)
    assert r.status_code == 410 and "cannot be read" in r.json()["detail"]


def test_openapi_lists_the_api(client):
    spec = client.get("/openapi.json").json()
    paths = set(spec["paths"])
    assert {"/api/tasks/next", "/api/assignments/{assignment_id}/submit", "/api/episodes/{episode_id}/frames.png",
            "/api/admin/annotations", "/api/admin/exports", "/api/crowd/session"} <= paths
    assert "HTTPBearer" in json.dumps(spec["components"]["securitySchemes"])
    assert client.get("/docs").status_code == 200


def test_pages_are_served_with_a_strict_csp(client):
    for path in ("/annotate", "/admin"):
        r = client.get(path)
        assert r.status_code == 200 and f'src="/static{path}.js"' in r.text
        csp = r.headers["content-security-policy"]
        assert "script-src 'self'" in csp and "unsafe-inline" not in csp
    assert client.get("/", follow_redirects=False).headers["location"] == "/annotate"
    assert client.get("/static/common.js").status_code == 200


def test_frame_sheet_has_one_row_per_camera(store, tmp_path):
    """A real-robot style episode with two cameras: the sheet stacks cameras as rows, frames as columns."""
    from app.ingest import ingest_folder
    from app.media import cache_path
    from lorel.data.episode import Episode, write_episode

    rng = np.random.default_rng(0)
    frames = {cam: rng.integers(0, 255, (5, 64, 64, 3), dtype=np.uint8) for cam in ("left", "wrist")}
    write_episode(tmp_path / "eps" / "robot_0001.mcap",
                  Episode(frames=frames, actions=np.zeros((4, 7), np.float32), states=np.zeros((5, 9), np.float32),
                          metadata={"source": "robot"}))
    rep = ingest_folder(store, tmp_path / "eps", dataset="robot", progress=False)
    assert rep.added == 1, rep.problems
    with store.read() as s:
        from app.models import Episode as Row

        ep = s.scalars(select(Row)).one()
    assert (ep.cameras, ep.num_frames, ep.source) == (["left", "wrist"], 5, "robot")
    sheet = np.asarray(Image.open(cache_path(store.settings.cache_dir, ep.content_hash)).convert("RGB"))
    assert sheet.shape == (2 * 64, 5 * 64, 3)
    for v, cam in enumerate(("left", "wrist")):
        for t in range(5):
            assert np.array_equal(sheet[v * 64:(v + 1) * 64, t * 64:(t + 1) * 64], frames[cam][t])
