"""scripts/bf16_dynamics.py: a dynamics checkpoint's held-out PSNR by forward arithmetic and its gradients by
training path, against fp32 on the same batches."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _run(*args):
    return subprocess.run([sys.executable, "scripts/bf16_dynamics.py", *args], cwd=REPO, capture_output=True,
                          text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})


def test_psnr_and_gradient_table_of_a_trained_run(tiny_dynamics, sim_snapshot_path, tmp_path):
    out = tmp_path / "bf16.md"
    p = _run("--run", str(tiny_dynamics), "--snapshot", str(sim_snapshot_path), "--batches", "2", "--threads", "1",
             "--out", str(out))
    assert p.returncode == 0, p.stderr
    text = out.read_text()
    assert text in p.stdout
    psnr = {m[0]: float(m[1]) for m in re.findall(r"^- (fp32|bf16): ([\d.]+) dB", text, re.M)}
    summary = json.loads((tiny_dynamics / "summary.json").read_text())
    # the figure the run itself reported, measured again in the run's own arithmetic
    assert abs(psnr[summary["arithmetic"]["precision"]] - summary["test"]["psnr"]) < 1e-3
    assert abs(psnr["bf16"] - psnr["fp32"]) < 0.5
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in text.splitlines() if line.startswith("| fp32") or line.startswith("| bf16")}
    assert len(rows) == 5  # every path but the reference
    for name, cells in rows.items():
        rel, cos = float(cells[1]), float(cells[2])
        if name.startswith("fp32"):  # the fast paths compute the same gradients up to fp32 rounding
            assert rel < 1e-4 and cos > 0.9999, (name, cells)
        else:  # bf16's rounding shows, and it stays a small error
            assert 1e-4 < rel < 0.5 and cos > 0.9, (name, cells)


def test_bad_arguments_are_refused(tiny_dynamics, sim_snapshot_path):
    p = _run("--run", str(tiny_dynamics), "--snapshot", str(sim_snapshot_path), "--batches", "1")
    assert p.returncode != 0 and "--batches must be 0 or at least 2" in p.stderr
