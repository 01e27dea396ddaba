"""Scene drift check: the random policy's rates against the 1,000-trial measurement (docs/scene.md)."""

import json
import math
import subprocess
import sys

import pytest

from lorel.envs.fidelity import MEASURED_1000, PAPER_RANDOM, Rate, random_policy_rates


def test_difference_interval_counts_both_samples():
    d, lo, hi = Rate(100, 1000).diff_ci(15, paper_trials=300)
    assert d == pytest.approx(-5.0)
    half = 196 * math.sqrt(0.1 * 0.9 / 1000 + 0.15 * 0.85 / 300)
    assert lo == pytest.approx(-5.0 - half) and hi == pytest.approx(-5.0 + half)
    assert Rate(0, 10).diff_ci(0)[1:] == (0.0, 0.0)


def test_script_prints_ours_paper_and_difference(tmp_path):
    out = tmp_path / "fid.json"
    p = subprocess.run([sys.executable, "scripts/fidelity.py", "--trials", "2", "--workers", "1", "--tasks",
                        "open_drawer", "--json", str(out), "--plot", str(tmp_path / "fid.png")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    row = [line for line in p.stdout.splitlines() if line.startswith("open_drawer")][0].split()
    assert float(row[2]) == PAPER_RANDOM["open_drawer"] and row[4].startswith("[")
    got = json.loads(out.read_text())
    assert got["trials"] == 2 and set(got["rates"]) == {"open_drawer"}
    assert (tmp_path / "fid.png").stat().st_size > 1000
    bad = subprocess.run([sys.executable, "scripts/fidelity.py", "--trials", "1", "--tasks", "fly"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "unknown task" in bad.stderr


@pytest.mark.slow
def test_random_policy_rates_stay_at_the_1000_trial_measurement():
    n = 150
    rates = random_policy_rates(n, seed=0, workers=2, progress=False)
    for name, r in rates.items():
        p = MEASURED_1000[name] / 100
        # The first 150 trials are a subset of the 1,000 measured (same trial streams): the band is
        # 4 s.d. of a 150-of-1,000 subsample mean, at least 3 points.
        band = max(0.03, 4 * math.sqrt(p * (1 - p) / n * (1 - n / 1000)))
        assert abs(r.rate - p) <= band, f"{name}: {100 * r.rate:.1f} % against {100 * p:.1f} % at 1,000 trials"
