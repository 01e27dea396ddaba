"""Issue 12's service fixes on both backends: crowd identities (secret, cap, rate limit, short first lease),
exclusions that free a slot, the normalised "nothing" filter, token expiry and revocation, capped ingest
problems, page headers, the redacted access log, and migration 0003's backfill."""

from __future__ import annotations

import datetime as dt
import logging
import time

from fastapi.testclient import TestClient
from sqlalchemy import select

from app import queue
from app.models import Annotation, Episode, Token
from app.textnorm import matches_nothing, normalise_text
from app.users import add_user

from .conftest import LiveServer, bearer


def app_client(store, **overrides):
    from app.main import create_app

    return TestClient(create_app(store.settings.model_copy(update=overrides), store))


def study(client, admin_token, **kw):
    body = {"name": "pilot", "platform": "prolific", "episodes_per_worker": 3, **kw}
    r = client.post("/api/admin/studies", headers=bearer(admin_token), json=body)
    assert r.status_code == 201, r.text
    return r.json()["key"]


def session(client, key, worker, **kw):
    return client.post("/api/crowd/session", json={"study": key, "worker_id": worker, **kw})


# --- crowd identities ----------------------------------------------------------------------------------------

def test_a_known_worker_id_alone_does_not_sign_in(seeded):
    with app_client(seeded.store) as c:
        key = study(c, seeded.admin_token)
        first = session(c, key, "PID1")
        assert first.status_code == 200 and first.json()["secret"]
        secret = first.json()["secret"]
        for bad in (None, "crowd_guess", secret + "x", "x" * 300):
            r = session(c, key, "PID1", **({"secret": bad} if bad is not None else {}))
            assert r.status_code in (401, 422), (bad, r.text)
        again = session(c, key, "PID1", secret=secret)
        assert again.status_code == 200 and again.json()["user"]["id"] == first.json()["user"]["id"]
        assert again.json()["secret"] is None  # issued once; the browser keeps the first
        # The admin resets a worker who lost their browser: the next visit starts afresh, old sessions end.
        uid = first.json()["user"]["id"]
        r = c.post(f"/api/admin/users/{uid}/crowd-reset", headers=bearer(seeded.admin_token))
        assert r.status_code == 200 and r.json()["revoked_tokens"] == 2
        assert c.get("/api/me", headers=bearer(again.json()["token"])).status_code == 401
        fresh = session(c, key, "PID1")
        assert fresh.status_code == 200 and fresh.json()["secret"] not in (None, secret)
        assert c.post(f"/api/admin/users/{seeded.annotator_ids[0]}/crowd-reset",
                      headers=bearer(seeded.admin_token)).status_code == 409  # not a crowd worker


def test_participant_cap_and_rate_limit(seeded):
    with app_client(seeded.store, crowd_sessions_burst=4, crowd_sessions_per_minute=1) as c:
        key = study(c, seeded.admin_token, max_participants=2)
        a = session(c, key, "W1")
        b = session(c, key, "W2")
        assert a.status_code == b.status_code == 200
        r = session(c, key, "W3")
        assert r.status_code == 403 and "all the participants" in r.json()["detail"]
        # Those who joined still come back (the cap counts people, not sessions).
        assert session(c, key, "W1", secret=a.json()["secret"]).status_code == 200
        r = session(c, key, "W4")  # the fifth session from this address within the minute
        assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
        st = c.get("/api/admin/studies", headers=bearer(seeded.admin_token)).json()[0]
        assert (st["participants"], st["max_participants"]) == (2, 2)
    with seeded.store.read() as s:
        assert sorted(s.scalars(select(Token.note).where(Token.study_id.is_not(None)))) == ["crowd "] * 3


def test_rate_limiter_refills_and_stays_bounded():
    from app.routes.crowd import RateLimiter

    lim = RateLimiter(rate=1.0, burst=2, max_keys=100)
    assert [lim.take("a", now=0.0) for _ in range(3)] == [0.0, 0.0, 1.0]
    assert lim.take("a", now=1.0) == 0.0 and lim.take("a", now=1.0) > 0
    for i in range(1000):
        lim.take(f"k{i}", now=100.0 + i)
    assert len(lim._buckets) <= 100


def test_an_identity_that_has_not_submitted_holds_one_short_lease(seeded):
    with app_client(seeded.store, crowd_first_lease_seconds=30, lease_seconds=300) as c:
        key = study(c, seeded.admin_token, dataset_id=seeded.dataset_id)
        tok = bearer(session(c, key, "NEWBIE").json()["token"])

        def lease_s(r):
            exp = dt.datetime.fromisoformat(r["task"]["lease_expires_at"])
            return (exp - dt.datetime.now(dt.timezone.utc)).total_seconds()

        r1 = c.post("/api/tasks/next", headers=tok).json()
        assert 20 < lease_s(r1) <= 30
        # Asking again, or for another dataset, gives the same one lease.
        r2 = c.post("/api/tasks/next", headers=tok, json={"dataset_id": 999}).json()
        assert r2["task"]["resumed"] and r2["task"]["assignment_id"] == r1["task"]["assignment_id"]
        c.post(f"/api/assignments/{r1['task']['assignment_id']}/submit", headers=tok, json={"instruction": "open it"})
        r3 = c.post("/api/tasks/next", headers=tok).json()
        assert 290 < lease_s(r3) <= 300  # once it has submitted, the normal lease
        # A signed-in annotator (not a crowd identity) gets the normal lease from the start.
        r = c.post("/api/tasks/next", headers=bearer(seeded.annotator_tokens[0])).json()
        assert lease_s(r) > 290


# --- exclusions free the slot --------------------------------------------------------------------------------

def _label(c, token, text):
    t = c.post("/api/tasks/next", headers=bearer(token)).json()["task"]
    r = c.post(f"/api/assignments/{t['assignment_id']}/submit", headers=bearer(token), json={"instruction": text})
    assert r.status_code == 201, r.text
    return t["episode"]["id"], r.json()["annotation"]["id"]


def test_an_exclusion_reopens_the_episode_unless_the_admin_keeps_the_slot(client, seeded):
    admin, t = bearer(seeded.admin_token), seeded.annotator_tokens
    ep, bad = _label(client, t[0], "spam spam")
    ep2, good = _label(client, t[1], "open the drawer")
    assert ep2 == ep  # episodes with labels are finished first

    def excl(ids, action="exclude", **kw):
        return client.post("/api/admin/annotations/review", headers=admin,
                           json={"action": action, "ids": ids, "reason": "r", **kw})

    def human_labels():
        with seeded.store.read() as s:
            return s.get(Episode, ep).human_labels

    # Keep the slot: the episode stays full, so a new annotator is given another one.
    r = excl([bad], free_slot=False).json()
    assert (r["changed"], r["slots_freed"]) == (1, 0) and human_labels() == 2
    with seeded.store.writing() as s:
        extra = [add_user(s, f"extra{i}")[1] for i in range(2)]
    t1 = client.post("/api/tasks/next", headers=bearer(extra[0])).json()["task"]
    assert t1["episode"]["id"] != ep
    # Restore and exclude again, freeing the slot this time: the episode goes back to the queue.
    assert excl([bad], "restore").json()["slots_retaken"] == 0
    r = excl([bad]).json()
    assert (r["changed"], r["slots_freed"]) == (1, 1) and human_labels() == 1
    ep3, third = _label(client, extra[1], "pull the drawer open")
    assert ep3 == ep and human_labels() == 2
    # Restoring now would put the episode over its target: refused, nothing changed.
    r = excl([bad], "restore")
    assert r.status_code == 409 and "over 2 labels" in r.json()["detail"]
    with seeded.store.read() as s:
        assert s.get(Annotation, bad).excluded and s.get(Annotation, bad).slot_freed
    # Excluding another label of the episode makes room; then the restore takes that freed slot back.
    assert excl([third]).json()["slots_freed"] == 1
    r = excl([bad], "restore").json()
    assert (r["changed"], r["slots_retaken"]) == (1, 1) and human_labels() == 2
    ds = client.get("/api/admin/datasets", headers=admin).json()[0]
    assert ds["by_human_labels"]["2"] == 1


def test_procedural_exclusions_take_no_slot(store, small_episode_dir):
    from .conftest import seed

    sd = seed(store, small_episode_dir, procedural=True)
    with store.writing() as s:
        ids = list(s.scalars(select(Annotation.id).where(Annotation.source == "procedural")))
        r = queue.review(s, ids, action="exclude", free_slot=True, admin_id=sd.admin_id, reason="sim", target=2)
    assert (r.changed, r.slots_freed) == (len(ids), 0)
    with store.read() as s:
        assert set(s.scalars(select(Episode.human_labels))) == {0}


# --- the "nothing" filter ------------------------------------------------------------------------------------

DISGUISED = ["n\u200bothing", "ｎｏｔｈｉｎｇ happened", "n\u043ething", "NOTHING", "did\u00a0 nothing",
             "it didn\u2019t move", "n\u00f6thing", "no\u00adthing", "\u202enothing"]


def test_normalise_text_sees_what_a_reader_sees():
    assert normalise_text("  Ｏpen\u200d the   DRAWER ") == "open the drawer"
    assert normalise_text("\u0440ush the mug") == "push the mug"  # Cyrillic er
    for text in DISGUISED:
        assert matches_nothing(text, ["nothing", "didn't move"]), text
    assert not matches_nothing("open the drawer", ["nothing"])
    assert not matches_nothing("nothing", [])


def test_the_nothing_filter_catches_disguised_phrases(client, seeded):
    admin = bearer(seeded.admin_token)
    tokens = seeded.annotator_tokens
    for i, text in enumerate(DISGUISED + ["open the drawer", "push the mug left"]):
        _label(client, tokens[i % 3], text)
    r = client.get("/api/admin/annotations", headers=admin, params={"nothing": True, "limit": 100}).json()
    assert sorted(i["instruction"] for i in r["items"]) == sorted(DISGUISED)
    assert all(i["nothing_phrase"] for i in r["items"])
    r = client.get("/api/admin/annotations", headers=admin, params={"nothing": False}).json()
    assert sorted(i["instruction"] for i in r["items"]) == ["open the drawer", "push the mug left"]
    with seeded.store.read() as s:  # stored exactly as typed, the normal form beside it
        a = s.scalar(select(Annotation).where(Annotation.text == "n\u200bothing"))
        assert a.text_norm == "nothing"


# --- tokens --------------------------------------------------------------------------------------------------

def test_tokens_expire_and_can_be_revoked(client, seeded):
    from app.users import issue_token, user_for_token

    admin = bearer(seeded.admin_token)
    with seeded.store.writing() as s:
        a, tok = add_user(s, "shortlived", lifetime=dt.timedelta(seconds=1))
        long_tok = issue_token(s, a, note="x", lifetime=dt.timedelta(days=1))
        now = dt.datetime.now(dt.timezone.utc)
        assert user_for_token(s, tok, now=now + dt.timedelta(seconds=2)) is None
        assert user_for_token(s, long_tok, now=now + dt.timedelta(hours=23))[0].id == a.id
        exp = s.scalar(select(Token.expires_at).where(Token.annotator_id == seeded.admin_id))
        assert dt.timedelta(days=29) < exp - now <= dt.timedelta(days=30)  # the default user lifetime
    time.sleep(1.1)
    r = client.get("/api/me", headers=bearer(tok))
    assert r.status_code == 401 and "expired" in r.json()["detail"]
    assert client.get("/api/me", headers=bearer(long_tok)).status_code == 200
    r = client.post(f"/api/admin/users/{a.id}/revoke", headers=admin)
    assert r.status_code == 200 and r.json()["revoked_tokens"] == 2
    assert client.get("/api/me", headers=bearer(long_tok)).status_code == 401
    assert client.post(f"/api/admin/users/{seeded.admin_id}/revoke", headers=admin).status_code == 409
    assert client.post("/api/admin/users/99999/revoke", headers=admin).status_code == 404


# --- smaller -------------------------------------------------------------------------------------------------

def test_ingest_problems_are_capped_with_a_count(client, seeded):
    folder = seeded.store.settings.data_dir / "episodes" / "junk"  # under the episodes root
    folder.mkdir(parents=True)
    for i in range(60):
        (folder / f"bad_{i:03d}.mcap").write_bytes(b"not an mcap file")
    r = client.post(f"/api/admin/datasets/{seeded.dataset_id}/ingest", headers=bearer(seeded.admin_token),
                    json={"folder": "episodes/junk"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["problems_total"] == 60 and len(body["problems"]) == 50 and body["added"] == 0
    assert all("<data>" in p and str(folder) not in p for p in body["problems"])


def test_patch_refuses_a_string_boolean(client, seeded):
    r = client.patch(f"/api/admin/datasets/{seeded.dataset_id}", headers=bearer(seeded.admin_token),
                     json={"open_for_labelling": "no"})
    assert r.status_code == 422 and "valid boolean" in r.text
    r = client.post(f"/api/admin/datasets/{seeded.dataset_id}/ingest", headers=bearer(seeded.admin_token),
                    json={"folder": "x", "procedural_labels": "yes"})
    assert r.status_code == 422 and "valid boolean" in r.text


def test_pages_answer_head_and_the_admin_page_refuses_framing(client):
    for path in ("/admin", "/annotate"):
        r = client.head(path)
        assert r.status_code == 200 and r.content == b"" and r.headers["content-type"].startswith("text/html")
    adm = client.get("/admin").headers
    assert adm["x-frame-options"] == "DENY" and "frame-ancestors 'none'" in adm["content-security-policy"]
    ann = client.get("/annotate").headers  # MTurk shows the annotator page in its frame
    assert "x-frame-options" not in ann and "frame-ancestors *" in ann["content-security-policy"]


def test_access_log_redacts_study_keys_and_worker_ids(store, caplog):
    import httpx

    from app.main import create_app, redact_query

    assert redact_query("/annotate?study=study_abc&PROLIFIC_PID=5f3&dataset_id=2") == \
        "/annotate?study=-&PROLIFIC_PID=-&dataset_id=2"
    assert redact_query("/api/me") == "/api/me"
    srv = LiveServer(create_app(store.settings, store))
    access = logging.getLogger("uvicorn.access")  # uvicorn's logger does not propagate to caplog's root handler
    access.addHandler(caplog.handler)
    with caplog.at_level(logging.INFO, logger="uvicorn.access"), srv:
        url = f"{srv.url}/annotate?study=study_SECRETKEY&workerId=AWORKER99&assignmentId=ASG77&hitId=H1"
        assert httpx.get(url).status_code == 200
        for _ in range(50):
            if any("/annotate" in r.getMessage() for r in caplog.records):
                break
            time.sleep(0.05)
    access.removeHandler(caplog.handler)
    lines = [r.getMessage() for r in caplog.records if r.name == "uvicorn.access"]
    assert any("GET /annotate?study=-&workerId=-&assignmentId=-&hitId=-" in m for m in lines), lines
    assert not any(s in m for m in lines for s in ("SECRETKEY", "AWORKER99", "ASG77"))


# --- migration 0003 ------------------------------------------------------------------------------------------

def test_migration_0003_backfills_norms_and_expiry(db_url, tmp_path):
    from sqlalchemy import text

    from app.db import downgrade, make_engine, upgrade

    downgrade(db_url, "0002")
    eng = make_engine(db_url)
    created = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)
    naive = eng.dialect.name == "sqlite"
    stamp = created.replace(tzinfo=None) if naive else created
    try:
        with eng.begin() as c:
            c.execute(text("INSERT INTO datasets (id, name, description, open_for_labelling, created_at) "
                           "VALUES (1, 'd', '', true, :t)"), {"t": stamp})
            c.execute(text("INSERT INTO episodes (id, dataset_id, key, path, cameras, num_frames, num_steps, fps, "
                           "frame_height, frame_width, source, content_hash, meta, human_labels, created_at) VALUES "
                           "(1, 1, 'e', '/x', '[]', 1, 0, 1, 1, 1, '', 'h', '{}', 1, :t)"), {"t": stamp})
            c.execute(text("INSERT INTO annotators (id, name, role, active, created_at) "
                           "VALUES (1, 'u', 'annotator', true, :t)"), {"t": stamp})
            c.execute(text("INSERT INTO tokens (id, annotator_id, token_hash, note, created_at) "
                           "VALUES (1, 1, 'h1', '', :t)"), {"t": stamp})
            c.execute(text("INSERT INTO annotations (id, episode_id, annotator_id, text, did_nothing, cant_tell, "
                           "source, excluded, created_at) VALUES (1, 1, 1, :x, false, false, 'human', false, :t)"),
                      {"x": "N\u200bOTHING  here", "t": stamp})
        upgrade(db_url)
        from app.db import Store
        from app.settings import Settings

        st = Store(Settings(database_url=db_url, data_dir=tmp_path))
        with st.read() as s:
            a = s.get(Annotation, 1)
            assert (a.text_norm, a.slot_freed) == ("nothing here", False)
            assert s.get(Token, 1).expires_at == created + dt.timedelta(days=30)
        st.dispose()
    finally:
        eng.dispose()
