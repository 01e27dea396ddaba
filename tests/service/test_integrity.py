"""Data integrity and durability (docs/service-integrity.md): changed files, duplicate episodes, what exports
reveal, killed exports, cached agreement embeddings, SQLite durability. Store cases run on both backends."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import create_engine, func, select, text
from sqlalchemy.exc import IntegrityError

from lorel.data.snapshot import Snapshot

from .conftest import bearer, make_settings, seed

LOREL = str(Path(sys.executable).with_name("lorel"))


def _copy_episodes(src: Path, dst: Path, n: int | None = None) -> list[Path]:
    dst.mkdir(parents=True, exist_ok=True)
    for p in sorted(src.glob("*.mcap"))[:n]:
        shutil.copy(p, dst / p.name)
    return sorted(dst.glob("*.mcap"))


def _replace_content(path: Path, other: Path) -> None:
    """Another episode's bytes under this name, swapped in atomically as a sync tool would."""
    tmp = path.with_name(".swap.tmp")
    shutil.copy(other, tmp)
    os.replace(tmp, path)


# --- item 3: a file replaced on disk after ingest -------------------------------------------------------------

def test_export_refuses_a_file_replaced_after_ingest(store, small_episode_dir, tmp_path):
    from app.export import ExportError, export_dataset

    files = _copy_episodes(small_episode_dir, tmp_path / "eps")
    seed(store, tmp_path / "eps", procedural=True)
    _replace_content(files[2], files[5])
    with pytest.raises(ExportError) as err:
        export_dataset(store, "sim", tmp_path / "snap", created_by="test")
    msg = str(err.value)
    assert files[2].name in msg and files[2].stem in msg and "changed on disk" in msg
    assert files[5].name not in msg  # only the changed one is named
    assert not (tmp_path / "snap").exists() and not list(tmp_path.glob(".snap.tmp-*"))

    shutil.copy(small_episode_dir / files[2].name, files[2])  # the registered content back
    rec = export_dataset(store, "sim", tmp_path / "snap", created_by="test")
    assert Snapshot(rec.path).manifest["counts"]["episodes"] == len(files)


def test_frame_sheet_is_not_made_from_a_changed_file(client, store, small_episode_dir, tmp_path):
    from app.media import cache_path
    from app.models import Episode

    files = _copy_episodes(small_episode_dir, tmp_path / "eps")
    seeded = seed(store, tmp_path / "eps")
    admin = bearer(seeded.admin_token)
    with store.reading() as s:
        ep = s.scalar(select(Episode).where(Episode.key == files[0].stem))
    sheet = cache_path(store.settings.cache_dir, ep.content_hash)
    sheet.unlink()  # evicted from the cache: the next request would remake it from the file
    _replace_content(files[0], files[1])
    r = client.get(f"/api/episodes/{ep.id}/frames.png", headers=admin)
    assert r.status_code == 410 and "changed on disk" in r.json()["detail"] and f"episode {ep.id}" in r.json()["detail"]
    assert not sheet.exists()  # nothing cached (and served immutable) under the old hash

    shutil.copy(small_episode_dir / files[0].name, files[0])
    r = client.get(f"/api/episodes/{ep.id}/frames.png", headers=admin)
    assert r.status_code == 200 and sheet.is_file() and r.headers["etag"] == f'"{ep.content_hash}"'


# --- item 4: one episode per file content in a dataset --------------------------------------------------------

def test_the_same_file_enters_a_dataset_once(store, small_episode_dir, tmp_path):
    from app.ingest import ingest_folder
    from app.models import Episode

    root = tmp_path / "root"
    _copy_episodes(small_episode_dir, root / "sim", 4)
    store.settings.episodes_root = root
    rep = ingest_folder(store, root / "sim", dataset="d", progress=False)
    assert rep.added == 4
    # The folder above (as `lorel ingest ./` did), plus a copy under a new name: nothing new is added.
    shutil.copy(root / "sim" / sorted(os.listdir(root / "sim"))[0], root / "copy-of-first.mcap")
    rep2 = ingest_folder(store, root, dataset="d", progress=False)
    assert rep2.added == 0 and len(rep2.problems) == 5
    assert all("not added twice" in p for p in rep2.problems)
    assert any("copy-of-first.mcap" in p for p in rep2.problems)
    with store.reading() as s:
        assert s.scalar(select(func.count(Episode.id))) == 4

    # The store itself refuses a second row with the same content in one dataset.
    with store.reading() as s:
        ep = s.scalar(select(Episode).limit(1))
    with pytest.raises(IntegrityError):
        with store.writing() as s:
            s.add(Episode(dataset_id=ep.dataset_id, key="other-name", path=ep.path, cameras=ep.cameras,
                          num_frames=ep.num_frames, num_steps=ep.num_steps, fps=ep.fps, frame_height=64,
                          frame_width=64, content_hash=ep.content_hash, meta={}))


def test_ingest_folders_must_lie_under_the_episodes_root(store, small_episode_dir, tmp_path):
    from app.ingest import IngestError, ingest_folder
    from app.models import Dataset

    root = tmp_path / "data" / "episodes"
    _copy_episodes(small_episode_dir, root / "ok", 2)
    _copy_episodes(small_episode_dir, tmp_path / "elsewhere", 2)
    store.settings.episodes_root = root
    for folder in (tmp_path / "elsewhere", tmp_path / "data", root / ".." / ".." / "elsewhere"):
        with pytest.raises(IngestError, match="not under the episodes root"):
            ingest_folder(store, folder, dataset="x", progress=False)
    with store.reading() as s:
        assert s.scalar(select(func.count(Dataset.id))) == 0  # refused before anything was made
    assert ingest_folder(store, root / "ok", progress=False).added == 2


def test_admin_ingest_of_the_data_dir_itself_is_refused(client, store, small_episode_dir):
    from app.models import Episode

    data = store.settings.data_dir
    _copy_episodes(small_episode_dir, data / "episodes" / "sim", 3)
    store.settings.episodes_root = data / "episodes"
    seeded = seed(store, data / "episodes" / "sim")
    admin = bearer(seeded.admin_token)
    for folder in (".", "./", "cache"):  # the data dir (which holds the episodes again), a folder beside the root
        r = client.post(f"/api/admin/datasets/{seeded.dataset_id}/ingest", headers=admin, json={"folder": folder})
        assert r.status_code == 422 and "not under the episodes root" in r.json()["detail"], r.text
    r = client.post(f"/api/admin/datasets/{seeded.dataset_id}/ingest", headers=admin, json={"folder": "episodes"})
    assert r.status_code == 200 and r.json()["added"] == 0 and len(r.json()["problems"]) == 3
    with store.reading() as s:
        assert s.scalar(select(func.count(Episode.id))) == 3


def test_migration_0004_separates_existing_duplicates_with_their_labels(db_url):
    from app.db import downgrade, upgrade

    downgrade(db_url, "0002")
    eng = create_engine(db_url)
    now = "2026-01-01 00:00:00"
    with eng.begin() as c:
        c.execute(text("INSERT INTO datasets (id, name, description, open_for_labelling, created_at) "
                       "VALUES (1, 'sim', '', true, :t)"), dict(t=now))
        for eid, key, h in [(1, "a", "h1"), (2, "copy/a", "h1"), (3, "copy2/a", "h1"), (4, "b", "h2")]:
            c.execute(text("INSERT INTO episodes (id, dataset_id, key, path, cameras, num_frames, num_steps, fps, "
                           "frame_height, frame_width, source, content_hash, meta, human_labels, created_at) VALUES "
                           "(:i, 1, :k, :p, '[]', 21, 20, 8, 64, 64, 'sim', :h, '{}', :n, :t)"),
                      dict(i=eid, k=key, p=f"/d/{key}.mcap", h=h, n=int(eid == 2), t=now))
        c.execute(text("INSERT INTO annotators (id, name, role, active, created_at) VALUES (1, 'w', 'annotator', true, :t)"),
                  dict(t=now))
        c.execute(text("INSERT INTO annotations (episode_id, annotator_id, text, did_nothing, cant_tell, source, "
                       "excluded, created_at) VALUES (2, 1, 'open the drawer', false, false, 'human', false, :t)"),
                  dict(t=now))
        if c.dialect.name == "postgresql":  # rows given explicit ids: move the sequences past them
            for table in ("datasets", "episodes", "annotators"):
                c.execute(text(f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), 100)"))
    upgrade(db_url)
    with eng.connect() as c:
        where = dict(c.execute(text("SELECT e.key, d.name FROM episodes e JOIN datasets d ON d.id = e.dataset_id")).all())
        assert where == {"a": "sim", "b": "sim", "copy/a": "sim~dup-0004", "copy2/a": "sim~dup-0004-2"}
        assert c.execute(text("SELECT COUNT(*) FROM datasets WHERE name LIKE 'sim~%' AND open_for_labelling")) \
            .scalar() == 0
        assert c.execute(text("SELECT e.key FROM annotations a JOIN episodes e ON e.id = a.episode_id")).scalar() \
            == "copy/a"  # the label went with its episode: nothing lost
    eng.dispose()


# --- item 5: exports identify nobody and no server path -------------------------------------------------------

def _crowd_labels(store, names: list[tuple[str, str]], texts: list[str]) -> list[int]:
    from app.models import Annotation, Annotator, Episode

    with store.writing() as s:
        eps = s.scalars(select(Episode.id).order_by(Episode.id)).all()
        ids = []
        for name, worker in names:
            a = Annotator(name=name, platform="prolific", external_worker_id=worker)
            s.add(a)
            s.flush()
            ids.append(a.id)
            for e, t in zip(eps, texts):
                s.add(Annotation(episode_id=e, annotator_id=a.id, text=t, source="human"))
        return ids


def test_exports_carry_pseudonyms_and_relative_paths(store, small_episode_dir, tmp_path):
    from app.export import export_dataset
    from app.models import Annotator

    _copy_episodes(small_episode_dir, tmp_path / "data" / "episodes" / "sim")
    store.settings.episodes_root = tmp_path / "data" / "episodes"
    seed(store, tmp_path / "data" / "episodes" / "sim", procedural=True)
    workers = [("prolific:5f3c0a1b2c3d4e5f60718293", "5f3c0a1b2c3d4e5f60718293"),
               ("prolific:60a1b2c3d4e5f60718293a4b", "60a1b2c3d4e5f60718293a4b")]
    _crowd_labels(store, workers, ["open the drawer", "push the mug", "turn the faucet"])
    first = Snapshot(export_dataset(store, "sim", tmp_path / "x1", created_by="test").path)
    second = Snapshot(export_dataset(store, "sim", tmp_path / "x2", created_by="test").path)

    for snap in (first, second):
        blob = b"".join((snap.path / f).read_bytes() for f in ("labels.csv", "episodes.csv", "manifest.json"))
        for name, worker in workers + [("annotator0", "boss")]:
            assert worker.encode() not in blob and name.encode() not in blob
        assert str(tmp_path).encode() not in blob  # no server path anywhere
        for row in snap.episodes:
            assert not os.path.isabs(row["path"])
            assert (tmp_path / "data" / "episodes" / "sim" / row["path"]).is_file()
        assert {r["annotator"] for r in snap.labels if r["source"] == "procedural"} == {"procedural"}
    human = lambda snap: [(r["episode_id"], r["instruction"], r["annotator"]) for r in snap.labels  # noqa: E731
                          if r["source"] == "human"]
    assert human(first) == human(second)  # stable across exports
    pseudonyms = {r[2] for r in human(first)}
    assert len(pseudonyms) == 2 and all(p.startswith("a-") and len(p) == 18 for p in pseudonyms)
    assert len(first.usable_labels()) == len(first.labels) - sum(r["did_nothing"] for r in first.labels)
    with store.reading() as s:  # the raw ids stay in the store (payment)
        assert {w for _, w in workers} <= set(s.scalars(select(Annotator.external_worker_id)))


def test_pseudonyms_depend_on_the_deployment_key(store, tmp_path, sqlite_template):
    from app.db import Store
    from app.export import export_names

    other_db = tmp_path / "other.db"
    shutil.copy(sqlite_template, other_db)
    other = Store(make_settings(f"sqlite:///{other_db}", tmp_path / "other"))
    try:
        a, b = export_names(store, {7: "w"}), export_names(other, {7: "w"})
        assert a == export_names(store, {7: "w"}) and a[7] != b[7]
    finally:
        other.dispose()


# --- item 8: killed exports -----------------------------------------------------------------------------------

def _export_cmd(store, tmp_path, out: Path) -> list[str]:
    return [LOREL, "export", "--dataset", "sim", "--out", str(out), "--data-dir", str(tmp_path / "data"),
            "--database-url", store.settings.database_url]


def test_a_killed_export_leaves_no_temporary_folder_behind(store, sim_episode_dir, tmp_path):
    from app.export import export_dataset, reconcile_exports

    seed(store, sim_episode_dir, procedural=True)
    store.secret("annotator_pseudonym")
    exports = tmp_path / "exports"
    exports.mkdir()
    killed = 0
    for attempt in range(6):
        out = exports / f"v{attempt}"
        proc = subprocess.Popen(_export_cmd(store, tmp_path, out), stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None and not list(exports.glob(f".v{attempt}.tmp-*")):
            time.sleep(0.002)
        if proc.poll() is None:
            time.sleep(0.05 * attempt)  # at different points of the write
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
        if list(exports.glob(f".v{attempt}.tmp-{proc.pid}")):
            killed += 1
        if killed >= 2:
            break
    assert killed >= 2, "the export finished before it could be killed mid-write"
    leftovers = sorted(p.name for p in exports.iterdir() if p.name.startswith("."))
    assert leftovers

    # The next export (any name) removes them; a snapshot of its own name is written as usual.
    rec = export_dataset(store, "sim", exports / "after", created_by="test")
    Snapshot(rec.path).verify()
    assert not [p for p in exports.iterdir() if p.name.startswith(".")]
    assert reconcile_exports(store, exports)["removed_temporary"] == []


def test_stale_temp_cleaning_spares_a_live_writer(tmp_path):
    import fcntl

    from lorel.data.snapshot import clean_stale_temps

    live = tmp_path / ".snap.tmp-1"
    live.mkdir()
    fd = os.open(tmp_path / ".snap.tmp-1.lock", os.O_CREAT | os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    dead_pid = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout.strip()
    old = tmp_path / f".other.tmp-{dead_pid}"  # an older writer's folder with no lock file: its PID decides
    old.mkdir()
    (old / "frames.npy").write_bytes(b"x" * 1000)
    try:
        assert clean_stale_temps(tmp_path) == [old]
        assert live.is_dir()
    finally:
        os.close(fd)
    assert clean_stale_temps(tmp_path) == [live] and not (tmp_path / ".snap.tmp-1.lock").exists()


def _hold_write_lock(store):
    """A transaction that keeps other writers of the exports table waiting, readers not."""
    url = store.settings.database_url
    if store.is_sqlite:
        conn = sqlite3.connect(url.removeprefix("sqlite:///"), isolation_level=None, timeout=30)
        conn.execute("BEGIN IMMEDIATE")
        return conn
    eng = create_engine(url)
    conn = eng.connect()
    conn.execute(text("LOCK TABLE exports IN EXCLUSIVE MODE"))
    conn.engine_ref = eng
    return conn


def test_a_kill_between_rename_and_record_is_reconciled(store, small_episode_dir, tmp_path, capsys):
    from lorel.cli import main

    from app.models import Export

    seed(store, small_episode_dir, procedural=True)
    store.secret("annotator_pseudonym")  # made now: the export below then only writes its record
    out = tmp_path / "exports" / "v1"
    lock = _hold_write_lock(store)
    try:
        proc = subprocess.Popen(_export_cmd(store, tmp_path, out), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None and not (out / "manifest.json").exists():
            time.sleep(0.01)
        time.sleep(0.3)
        assert proc.poll() is None, proc.stderr.read()
        os.kill(proc.pid, signal.SIGKILL)  # snapshot renamed into place, its record not yet inserted
        proc.wait(30)
    finally:
        if store.is_sqlite:
            lock.close()
        else:
            lock.close()
            lock.engine_ref.dispose()
    with store.reading() as s:
        assert s.scalar(select(func.count(Export.id))) == 0
    Snapshot(out).verify()

    # Running the same command again completes it: the snapshot is recorded, not refused and not rewritten.
    before = (out / "manifest.json").read_bytes()
    rc = main(_export_cmd(store, tmp_path, out)[1:])
    got = json.loads(capsys.readouterr().out)
    assert rc == 0 and got["content_hash"] == Snapshot(out).content_hash
    assert (out / "manifest.json").read_bytes() == before
    with store.reading() as s:
        recs = s.scalars(select(Export)).all()
    assert [(r.path, r.content_hash, r.created_by) for r in recs] == \
        [(str(out.resolve()), Snapshot(out).content_hash, Snapshot(out).manifest["store"]["exported_by"])]
    # A third run is the usual refusal: the snapshot exists and is recorded.
    assert main(_export_cmd(store, tmp_path, out)[1:]) == 2 and "already exists" in capsys.readouterr().err


def test_the_export_list_adopts_an_unrecorded_snapshot(client, store, small_episode_dir, tmp_path):
    from app.export import export_dataset
    from app.models import Export

    seeded = seed(store, small_episode_dir, procedural=True)
    out = store.settings.exports_dir / "lost"
    rec = export_dataset(store, "sim", out, created_by="boss")
    with store.writing() as s:  # as if the writer had died before the insert
        s.delete(s.get(Export, rec.id))
    foreign = store.settings.exports_dir / "foreign"
    shutil.copytree(out, foreign)
    manifest = json.loads((foreign / "manifest.json").read_text())
    manifest["store"]["deployment"] = "0" * 16  # written by another deployment: not ours to record
    (foreign / "manifest.json").write_text(json.dumps(manifest))
    listed = client.get("/api/admin/exports", headers=bearer(seeded.admin_token)).json()
    assert [(x["path"], x["content_hash"]) for x in listed] == [(str(out.resolve()), rec.content_hash)]


# --- item 9: agreement embeddings -----------------------------------------------------------------------------

def test_agreement_embeddings_are_stored_once_and_added_incrementally(store, small_episode_dir, tmp_path):
    import numpy as np

    from app import similarity
    from app.models import TextEmbedding
    from lorel.text import load_text_encoder

    seed(store, small_episode_dir)
    _crowd_labels(store, [("prolific:w1", "w1"), ("prolific:w2", "w2")], ["open the drawer", "push the mug"])
    enc = similarity.encoder()
    similarity._mem.clear()
    n0 = enc.encoded_count
    rows = similarity.episode_agreement(store, limit=10)
    assert len(rows) == 2 and all(r["similarity"] > 0.99 for r in rows)  # both workers said the same
    assert enc.encoded_count - n0 == 2
    with store.reading() as s:
        assert s.scalar(select(func.count()).select_from(TextEmbedding)) == 2

    # A new process (memory empty) reads the vectors back instead of encoding again.
    similarity._mem.clear()
    assert similarity.episode_agreement(store, limit=10) == rows
    assert enc.encoded_count - n0 == 2

    # One new label: one new encoding; the vectors are lorel's encoder's, normalised.
    from app.models import Annotation, Annotator, Episode

    with store.writing() as s:
        a = Annotator(name="prolific:w3", platform="prolific", external_worker_id="w3")
        s.add(a)
        s.flush()
        first = s.scalar(select(Episode.id).order_by(Episode.id))
        s.add(Annotation(episode_id=first, annotator_id=a.id, text="Close the drawer", source="human"))
    rows = similarity.episode_agreement(store, limit=10)
    assert enc.encoded_count - n0 == 3
    ref = load_text_encoder(disk_cache=False).encode_uncached(["open the drawer", "close the drawer"]).numpy()
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    expected = (1 + 2 * float(ref[0] @ ref[1])) / 3
    assert rows[0]["episode_id"] == first and rows[0]["similarity"] == pytest.approx(expected, abs=1e-3)


# --- item 10: durability of an acknowledged label -------------------------------------------------------------

def test_sqlite_commits_wait_for_the_disk(tmp_path, sqlite_template):
    from app.db import Store

    db = tmp_path / "lorel.db"
    shutil.copy(sqlite_template, db)
    for setting, expected in (("FULL", 2), ("NORMAL", 1)):
        st = Store(make_settings(f"sqlite:///{db}", tmp_path / "data", sqlite_synchronous=setting))
        try:
            with st.engine.connect() as c:
                assert c.exec_driver_sql("PRAGMA synchronous").scalar() == expected
                assert c.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        finally:
            st.dispose()
    st = Store(make_settings(f"sqlite:///{db}", tmp_path / "data"))  # the default
    try:
        with st.engine.connect() as c:
            assert c.exec_driver_sql("PRAGMA synchronous").scalar() == 2
    finally:
        st.dispose()


def test_postgresql_commits_are_synchronous(pg_url, tmp_path):
    from app.db import Store

    st = Store(make_settings(pg_url, tmp_path / "data"))
    try:
        with st.engine.connect() as c:
            assert c.exec_driver_sql("SHOW synchronous_commit").scalar() in ("on", "remote_write", "remote_apply")
            assert c.exec_driver_sql("SHOW fsync").scalar() == "on"
    finally:
        st.dispose()
