import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from lorel.data.collect import CollectConfig, collect, episode_name
from lorel.data.episode import read_episode
from lorel.data.hdf5io import FormatError, export_hdf5, read_labels_csv
from lorel.data.snapshot import EpisodeRef, LabelRow, Snapshot, SnapshotError, write_snapshot
from lorel.envs import DEFAULT_MUG_SLIDES

LOREL = [sys.executable, "-m", "lorel"]


def test_collected_episodes_have_labels_and_layout(sim_episode_dir):
    files = sorted(sim_episode_dir.glob("*.mcap"))
    assert len(files) == 48
    ep = read_episode(files[0])
    assert ep.frames["lorel_front"].shape == (21, 64, 64, 3)
    assert ep.actions.shape == (20, 5) and ep.states.shape == (21, 15)
    assert np.all(np.abs(ep.actions) <= 1)
    assert ep.metadata["policy"] == "uniform_random" and ep.metadata["seed"] == 1000
    with open(sim_episode_dir / "labels.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 48 and rows[0]["file"] == episode_name(1000)


def test_collection_is_deterministic_and_resumes(tmp_path, sim_episode_dir):
    # Same seeds -> identical episode contents, whatever the worker count.
    collect(CollectConfig(out=str(tmp_path), episodes=3, seed=1000, workers=1), progress=False)
    for s in range(1000, 1003):
        a, b = read_episode(tmp_path / episode_name(s)), read_episode(sim_episode_dir / episode_name(s))
        assert np.array_equal(a.frames["lorel_front"], b.frames["lorel_front"])
        assert np.array_equal(a.states, b.states)
    # A damaged file (killed writer) and a missing one are redone; complete ones are skipped.
    (tmp_path / episode_name(1001)).write_bytes(b"half a file")
    mtime = os.path.getmtime(tmp_path / episode_name(1000))
    summary = collect(CollectConfig(out=str(tmp_path), episodes=4, seed=1000, workers=1), progress=False)
    assert summary["skipped_existing"] == 2 and summary["episodes"] == 4
    assert os.path.getmtime(tmp_path / episode_name(1000)) == mtime
    assert read_episode(tmp_path / episode_name(1001)).states.shape == (21, 15)


def test_snapshot_contents_and_hash(sim_snapshot_path, sim_episode_dir):
    snap = Snapshot(sim_snapshot_path)
    assert snap.frames.shape == (48, 1, 21, 64, 64, 3) and isinstance(snap.frames, np.memmap)
    m = snap.manifest
    assert m["counts"]["episodes"] == 48 and m["counts"]["labels"] == 48
    assert m["counts"]["did_nothing"] == sum(r["instruction"] == "do nothing" for r in snap.labels)
    assert snap.mug_slides == DEFAULT_MUG_SLIDES  # the scene variant its episodes were collected in
    snap.verify()
    ep = read_episode(sim_episode_dir / episode_name(1005))
    i = [e["episode_id"] for e in snap.episodes].index("ep_00001005")
    assert np.array_equal(snap.frames[i, 0], ep.frames["lorel_front"])
    assert np.array_equal(snap.states[i], ep.states)
    assert all(not r["did_nothing"] for r in snap.usable_labels())


def test_snapshot_is_immutable_and_tamper_evident(tmp_path, sim_episode_dir):
    refs = [EpisodeRef("e0", str(sim_episode_dir / episode_name(1000)))]
    out = write_snapshot(tmp_path / "s", refs, [LabelRow("e0", "open drawer")])
    with pytest.raises(SnapshotError, match="already exists"):
        write_snapshot(tmp_path / "s", refs, [])
    with pytest.raises(SnapshotError, match="not in the snapshot"):
        write_snapshot(tmp_path / "s2", refs, [LabelRow("nope", "x")])
    assert not (tmp_path / "s2").exists()
    with open(out / "labels.csv", "a") as f:
        f.write("0,e0,close drawer,x,human,0,0\n")
    with pytest.raises(SnapshotError, match="content hash"):
        Snapshot(out).verify()


def test_hdf5_round_trip(tmp_path):
    import h5py

    rng = np.random.default_rng(1)
    n, t = 4, 20
    ims = rng.integers(0, 256, (n, t, 64, 64, 3)).astype(np.float32) / 255.0
    acts = rng.uniform(-1, 1, (n, t, 5)).astype(np.float32)
    st = rng.normal(size=(n, t, 15)).astype(np.float32)
    with h5py.File(tmp_path / "data.hdf5", "w") as f:
        g = f.create_group("sim")
        g["ims"], g["actions"], g["state"] = ims, acts, st
    with open(tmp_path / "labels.csv", "w") as f:
        f.write('"Episode Number","Text Description"\n0,open drawer\n1,do nothing\n2,"move white mug down and left"\n'
                "3,turn faucet left\n")
    r = subprocess.run(LOREL + ["import-hdf5", str(tmp_path / "data.hdf5"), "--labels", str(tmp_path / "labels.csv"),
                                "--out", str(tmp_path / "eps")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(LOREL + ["snapshot", "--episodes", str(tmp_path / "eps"), "--out", str(tmp_path / "snap")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    export_hdf5(tmp_path / "snap", tmp_path / "back")
    with h5py.File(tmp_path / "back" / "data.hdf5") as f:
        np.testing.assert_array_equal(f["sim/ims"][:], ims)  # uint8 levels survive exactly
        np.testing.assert_array_equal(f["sim/actions"][:], acts)
        np.testing.assert_array_equal(f["sim/state"][:], st)
    assert read_labels_csv(tmp_path / "back" / "labels.csv") == read_labels_csv(tmp_path / "labels.csv")


def test_robot_labels_csv_with_two_annotators(tmp_path):
    p = tmp_path / "robot.csv"
    p.write_text("Episode Number,Text Description 1,Text Description 2\n0,open the left drawer,pull left drawer\n")
    assert read_labels_csv(p) == {0: ["open the left drawer", "pull left drawer"]}
    (tmp_path / "bad.csv").write_text("Episode,Text\n0,x\n")
    with pytest.raises(FormatError, match="bad.csv.*Episode Number"):
        read_labels_csv(tmp_path / "bad.csv")


def test_cli_errors_name_the_file(tmp_path):
    (tmp_path / "notes.hdf5").write_text("hello")
    r = subprocess.run(LOREL + ["import-hdf5", str(tmp_path / "notes.hdf5"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "notes.hdf5" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "eps").mkdir()
    (tmp_path / "eps" / "broken.mcap").write_bytes(b"xx")
    r = subprocess.run(LOREL + ["snapshot", "--episodes", str(tmp_path / "eps"), "--out", str(tmp_path / "s")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "no readable episode" in r.stderr
    r = subprocess.run(LOREL + ["episode-info", str(tmp_path / "eps" / "broken.mcap")], capture_output=True, text=True)
    assert r.returncode == 2 and "broken.mcap" in r.stderr


def test_snapshot_skips_damaged_files_and_reports_them(tmp_path, sim_episode_dir):
    eps = tmp_path / "eps"
    eps.mkdir()
    for s in (1000, 1001):
        (eps / episode_name(s)).write_bytes((sim_episode_dir / episode_name(s)).read_bytes())
    (eps / "ep_99999999.mcap").write_bytes(b"torn")
    r = subprocess.run(LOREL + ["snapshot", "--episodes", str(eps), "--out", str(tmp_path / "s")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "skipped:" in r.stdout and "ep_99999999.mcap" in r.stdout
    assert json.loads((tmp_path / "s" / "manifest.json").read_text())["counts"]["episodes"] == 2
