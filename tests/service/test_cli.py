"""The service's `lorel` subcommands: db, ingest, users, export, studies (both backends), and `lorel serve --demo`
as a real process on a fresh data dir."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from lorel.cli import main
from lorel.data.snapshot import Snapshot

from .conftest import free_port

LOREL = str(Path(sys.executable).with_name("lorel"))  # the installed console script, as a user runs it


def run(capsys, *argv) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_store_commands(capsys, tmp_path, small_episode_dir, db_url):
    from app.db import downgrade

    downgrade(db_url, "base")  # start from an empty database, as a new deployment would
    common = ["--data-dir", str(tmp_path / "data"), "--database-url", db_url]

    rc, out, err = run(capsys, "ingest", str(small_episode_dir), *common)
    assert rc == 2 and "lorel db upgrade" in err
    rc, out, _ = run(capsys, "db", "upgrade", *common)
    assert rc == 0 and "revision 0008" in out
    rc, out, _ = run(capsys, "db", "current", *common)
    assert "revision 0008" in out

    bad = tmp_path / "bad"
    shutil.copytree(small_episode_dir, bad)
    (bad / "broken.mcap").write_bytes(b"\x89MCAP0\r\n truncated")
    rc, out, err = run(capsys, "ingest", str(bad), "--dataset", "sim", "--procedural-labels", *common)
    rep = json.loads(out)
    assert rc == 0 and (rep["added"], rep["procedural_labels_added"]) == (8, 8)
    assert "skipped:" in err and "broken.mcap" in err
    rc, out, _ = run(capsys, "ingest", str(bad), "--dataset", "sim", "--procedural-labels", *common)
    assert (json.loads(out)["added"], json.loads(out)["already_present"]) == (0, 8)
    rc, _, err = run(capsys, "ingest", str(tmp_path / "nope"), *common)
    assert rc == 2 and "not a folder" in err

    rc, out, _ = run(capsys, "users", "add", "alice", *common)
    assert rc == 0 and re.search(r"/annotate#token=lorel_\S+", out)
    rc, _, err = run(capsys, "users", "add", "alice", *common)
    assert rc == 2 and "already exists" in err
    rc, out, _ = run(capsys, "users", "add", "root", "--admin", *common)
    assert "/admin#token=lorel_" in out
    rc, out, _ = run(capsys, "users", "link", "alice", "--revoke-old", *common)
    assert "revoked 1" in out and "/annotate#token=" in out
    rc, out, _ = run(capsys, "users", "list", *common)
    assert {u["name"]: u["labels"] for u in json.loads(out)} == {"procedural": 8, "alice": 0, "root": 0}

    snap_dir = tmp_path / "snap"
    rc, out, _ = run(capsys, "export", "--dataset", "sim", "--out", str(snap_dir), "--drop-did-nothing", *common)
    assert rc == 0, out
    rec = json.loads(out)
    snap = Snapshot(snap_dir)
    labels = {(lab["episode_id"], lab["instruction"]) for lab in snap.labels}
    from lorel.data.episode import EpisodeReader

    expected = set()
    for p in sorted(small_episode_dir.glob("*.mcap")):
        with EpisodeReader(p) as r:
            if r.metadata["procedural_label"] != "do nothing":
                expected.add((p.stem, r.metadata["procedural_label"]))
    assert labels == expected and all(lab["source"] == "procedural" for lab in snap.labels)
    assert len(snap) == 8 and snap.manifest["filters"]["drop_did_nothing"]
    assert rec["content_hash"] == snap.content_hash and rec["counts"]["labels"] == len(expected)
    rc, _, err = run(capsys, "export", "--dataset", "sim", "--out", str(snap_dir), *common)
    assert rc == 2 and "immutable" in err
    rc, _, err = run(capsys, "export", "--dataset", "nosuch", "--out", str(tmp_path / "x"), *common)
    assert rc == 2 and "no dataset" in err

    rc, out, _ = run(capsys, "studies", "pilot", "--platform", "prolific", "--dataset", "sim", "--episodes", "3",
                     *common)
    st = json.loads(out)
    assert st["episodes_per_worker"] == 3 and "PROLIFIC_PID" in st["link"] and st["key"] in st["link"]


def test_serve_no_upgrade_refuses_an_empty_database(tmp_path):
    env = {**os.environ, "LOREL_DATA_DIR": str(tmp_path)}
    env.pop("LOREL_DATABASE_URL", None)
    p = subprocess.run([LOREL, "serve", "--no-upgrade", "--port", str(free_port())],
                       env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "no lorel schema" in p.stderr and "lorel db upgrade" in p.stderr


def _start_demo(tmp_path, port, *args, episodes=6, env=None, lines=None):
    """`lorel serve --demo` as a process; returns it with the links it printed (annotator, admin, try), after
    the last of them; ``lines`` collects what it printed up to there."""
    env = {**os.environ, "LOREL_DATA_DIR": str(tmp_path / "data"), "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1",
           **(env or {})}
    env.pop("LOREL_DATABASE_URL", None)
    proc = subprocess.Popen([LOREL, "serve", "--demo", "--demo-episodes", str(episodes),
                             "--port", str(port), "--log-level", "warning", *args],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    lines = [] if lines is None else lines
    deadline = time.time() + 300
    links = {}
    while "try" not in links:
        assert time.time() < deadline, "no sign-in links printed:\n" + "".join(lines)
        line = proc.stdout.readline()
        assert line or proc.poll() is None, "serve exited:\n" + "".join(lines)
        lines.append(line)
        m = re.search(r"(annotator|admin) sign-in:\s+(\S+)|(try) a command:\s+(\S+)", line)
        if m:
            links[m.group(1) or m.group(3)] = m.group(2) or m.group(4)
    return proc, links


def _stop(proc):
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def test_serve_demo_on_a_fresh_data_dir(tmp_path):
    """What README's first command does: upgrade, simulate + ingest a small dataset, print links, serve;
    a restart prints the same links (the demo reuses its tokens instead of minting new ones)."""
    port = free_port()
    proc, links = _start_demo(tmp_path, port)
    try:
        ann = links["annotator"].split("#token=")[1]
        adm = links["admin"].split("#token=")[1]
        assert links["annotator"].startswith(f"http://127.0.0.1:{port}/annotate#token=")
        base = f"http://127.0.0.1:{port}"
        for _ in range(100):
            try:
                if httpx.get(f"{base}/annotate", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        ds = httpx.get(f"{base}/api/admin/datasets", headers={"Authorization": f"Bearer {adm}"}).json()
        assert [(d["name"], d["episodes"], d["procedural_labels"], d["open_for_labelling"]) for d in ds] == \
            [("demo", 6, 0, True)]
        r = httpx.post(f"{base}/api/tasks/next", headers={"Authorization": f"Bearer {ann}"}).json()
        assert r["task"]["episode"]["num_frames"] == 21
        png = httpx.get(base + r["task"]["episode"]["frames_url"], headers={"Authorization": f"Bearer {ann}"})
        assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
        assert (tmp_path / "data" / "lorel.db").is_file()
        assert len(list((tmp_path / "data" / "episodes" / "demo").glob("*.mcap"))) == 6
    finally:
        _stop(proc)
    saved = tmp_path / "data" / "demo-tokens.json"
    assert saved.stat().st_mode & 0o077 == 0  # the owner's only
    proc, again = _start_demo(tmp_path, port)
    try:
        assert again == links
    finally:
        _stop(proc)
    from app.db import Store
    from app.models import Token
    from app.settings import Settings
    from sqlalchemy import func, select

    st = Store(Settings(data_dir=tmp_path / "data"))
    with st.read() as s:
        assert s.scalar(select(func.count(Token.id))) == 2  # no new token at the second start
    st.dispose()


def test_ingest_on_a_data_dir_without_a_schema_leaves_nothing_behind(capsys, tmp_path, small_episode_dir):
    fresh = tmp_path / "fresh"
    rc, _, err = run(capsys, "ingest", str(small_episode_dir), "--data-dir", str(fresh))
    assert rc == 2 and "does not exist" in err and "lorel db upgrade" in err
    assert not fresh.exists()
    fresh.mkdir()
    rc, _, err = run(capsys, "users", "add", "x", "--data-dir", str(fresh))
    assert rc == 2 and not (fresh / "lorel.db").exists()


def _wait_serving(base: str, proc, lines: list[str] | None = None, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        assert proc.poll() is None, f"serve exited with {proc.returncode}"
        try:
            if httpx.get(f"{base}/annotate", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            time.sleep(0.2)
    raise AssertionError("the service did not answer")


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"  # a zombie has ended; only its exit status waits to be collected


def test_serve_workers_end_with_their_parent_and_a_taken_port_is_named(tmp_path):
    from app.db import upgrade

    data = tmp_path / "data"
    upgrade(f"sqlite:///{data / 'lorel.db'}")
    port = free_port()
    env = {**os.environ, "LOREL_DATA_DIR": str(data), "OMP_NUM_THREADS": "1"}
    env.pop("LOREL_DATABASE_URL", None)
    cmd = [LOREL, "serve", "--workers", "2", "--port", str(port), "--log-level", "warning"]
    procs = []
    try:
        parent = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                  start_new_session=True)
        procs.append(parent)
        _wait_serving(f"http://127.0.0.1:{port}", parent)
        # A second service on the same port says so, in one line, before doing anything else.
        taken = subprocess.run([LOREL, "serve", "--port", str(port)], env=env, capture_output=True, text=True,
                               timeout=60)
        assert taken.returncode == 2 and f"port {port} on 127.0.0.1 is already in use" in taken.stderr
        assert "Traceback" not in taken.stderr
        workers = [c for c in _children(parent.pid) if "python" in Path(f"/proc/{c}/cmdline").read_text()]
        assert len(workers) >= 2, workers
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        deadline = time.time() + 30
        while any(_alive(w) for w in workers) and time.time() < deadline:
            time.sleep(0.2)
        assert not any(_alive(w) for w in workers), "workers outlived their parent"
        # The port is free again: the next start serves.
        again = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                 start_new_session=True)
        procs.append(again)
        _wait_serving(f"http://127.0.0.1:{port}", again)
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()
