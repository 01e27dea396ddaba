"""scripts/compare_trials.py: variants of one method paired trial by trial against a reference folder."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _write(folder: Path, method: str, successes: dict[str, list[bool]], experiment="main"):
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "trials.jsonl", "a") as f:
        for task, xs in successes.items():
            for i, ok in enumerate(xs):
                f.write(json.dumps({"experiment": experiment, "method": method, "task": task, "seed": i % 2,
                                    "trial": i // 2, "success": ok}) + "\n")


def _run(*args):
    return subprocess.run([sys.executable, "scripts/compare_trials.py", *args], cwd=REPO, capture_output=True,
                          text=True)


def test_variants_pair_with_the_reference_and_with_random(tmp_path):
    ref, var = tmp_path / "ref", tmp_path / "var"
    _write(ref, "lorel", {"close_drawer": [True] * 10, "open_drawer": [False] * 10})
    _write(ref, "random", {"close_drawer": [False] * 10, "open_drawer": [False] * 10})
    _write(ref, "lorel", {"close_drawer": [False] * 10}, experiment="ablations")  # another experiment: ignored
    _write(var, "lorel", {"close_drawer": [True] * 10, "open_drawer": [True] * 5 + [False] * 5})
    p = _run("--reference", f"base={ref}", "--variant", f"more={var}", "--against", "random")
    assert p.returncode == 0, p.stderr
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in p.stdout.splitlines()[2:]}
    assert rows["base"][:3] == ["100", "0", "**50**"] and rows["base"][3] == "20"
    assert rows["more"][:3] == ["100", "50", "**75**"]
    assert rows["more"][4].startswith("+25 [") and "n=20" in rows["more"][4]  # 5 discordant pairs of 20
    assert rows["base"][5].startswith("+50 [")  # against random, the reference's own row
    assert p.stdout.splitlines()[0].split("|")[2].strip() == "close_drawer"  # the paper's task order


def test_bad_folders_and_arguments_are_named(tmp_path):
    p = _run("--reference", f"base={tmp_path / 'none'}")
    assert p.returncode != 0 and "no trials.jsonl there" in p.stderr
    _write(tmp_path / "r", "random", {"close_drawer": [True]})
    p = _run("--reference", f"base={tmp_path / 'r'}")
    assert p.returncode != 0 and "no 'main' trials of method 'lorel'" in p.stderr
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "trials.jsonl").write_text("{not json\n")
    p = _run("--reference", f"base={tmp_path / 'bad'}")
    assert p.returncode != 0 and "trials.jsonl:1: not JSON" in p.stderr
    p = _run("--reference", "justaname")
    assert p.returncode == 2 and "expected NAME=FOLDER" in p.stderr
