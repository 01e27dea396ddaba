"""The "unlimited" scene's LOReL rows with the 6,000-episode rewards (the lost fp32 pair, one a seed) and each of
the three 6,000-episode dynamics draws, as the compare scripts here pair them. Imported with this folder, the
repository root and results/small/variants on sys.path."""

from pathlib import Path

from pairing import rows

HERE = Path("results/small/variants/unlimited")
R6K_TRIALS = {"dynamics seed 0": "trials_r6k.jsonl", "dynamics seed 1": "trials_r6k_dyn6k_s1.jsonl",
              "dynamics seed 2": "trials_r6k_dyn6k_s2.jsonl"}


def r6k_lorel() -> dict:
    """dynamics draw -> (task, seed, trial) -> LOReL's success with the 6,000-episode rewards."""
    return {d: rows(HERE / f, "lorel") for d, f in R6K_TRIALS.items()}
