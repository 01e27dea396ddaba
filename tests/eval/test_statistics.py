"""Paired comparisons of methods: exact McNemar, Newcombe's interval, and their place in every table."""

from __future__ import annotations

import numpy as np
import pytest

from lorel.eval import report
from lorel.eval.harness import write_experiment


def _pairs(a, b, c, d):
    """a both succeed, b only the first, c only the second, d neither."""
    return [True] * (a + b) + [False] * (c + d), [True] * a + [False] * b + [True] * c + [False] * d


def test_exact_mcnemar_against_the_binomial():
    assert report.mcnemar_exact(10, 2) == pytest.approx(2 * (1 + 12 + 66) / 2 ** 12)
    assert report.mcnemar_exact(5, 5) == 1.0 and report.mcnemar_exact(0, 0) == 1.0
    assert report.mcnemar_exact(2, 10) == report.mcnemar_exact(10, 2)
    scipy_stats = pytest.importorskip("scipy.stats")
    for b, c in ((7, 1), (13, 4), (0, 6), (20, 31)):
        assert report.mcnemar_exact(b, c) == pytest.approx(scipy_stats.binomtest(b, b + c, 0.5).pvalue)


def test_newcombe_interval_matches_the_textbook_example():
    # Altman et al., Statistics with Confidence (2000), table 6.2: 14 / 5 / 0 / 22 -> 12.2 points, CI 1.1 to 22.6
    d = report.paired_difference(*_pairs(14, 5, 0, 22))
    assert d["diff"] == pytest.approx(100 * 5 / 41)
    assert d["ci"][0] == pytest.approx(1.1, abs=0.06) and d["ci"][1] == pytest.approx(22.6, abs=0.1)
    assert (d["b"], d["c"], d["n"]) == (5, 0, 41)


def test_newcombe_interval_covers_the_true_difference_about_95_percent_of_the_time():
    rng = np.random.default_rng(0)
    # correlated outcomes, as two methods from the same start states are: P(both), P(only x), P(only y), P(neither)
    probs = np.array([0.25, 0.2, 0.1, 0.45])
    true = 100 * (probs[1] - probs[2])
    hits, reps = 0, 1500
    for _ in range(reps):
        counts = rng.multinomial(72, probs)
        lo, hi = report.paired_difference(*_pairs(*counts))["ci"]
        hits += lo <= true <= hi
    assert 0.93 <= hits / reps <= 0.975
    # wider with fewer pairs, and never outside [-100, 100]
    few = report.paired_difference(*_pairs(1, 3, 0, 2))["ci"]
    many = report.paired_difference(*_pairs(10, 30, 0, 20))["ci"]
    assert few[1] - few[0] > many[1] - many[0] and -100 <= few[0] and few[1] <= 100


def _rows(method, wins, experiment="main", category="original"):
    return [{"method": method, "task": "close_drawer", "seed": 0, "trial": i, "success": bool(w),
             "experiment": experiment, "category": category, "instruction": "x"} for i, w in enumerate(wins)]


def test_every_table_states_paired_differences_against_random_and_lorel(tmp_path):
    rnd = _rows("random", [0, 0, 1, 0, 0, 0, 1, 0])
    lorel = _rows("lorel", [1, 1, 1, 0, 1, 1, 1, 0])
    pixel = _rows("pixel", [0, 1, 1, 0, 0, 0, 0, 0])
    refs = {"random": rnd, "lorel": lorel}
    main = write_experiment("main", rnd + lorel + pixel, tmp_path, {}, refs)
    c = main["comparisons"]
    assert c["lorel"]["random"]["diff"] == pytest.approx(50.0) and c["lorel"]["random"]["n"] == 8
    assert (c["lorel"]["random"]["b"], c["lorel"]["random"]["c"]) == (4, 0)
    assert c["lorel"]["random"]["p"] == pytest.approx(0.125)
    assert "lorel" not in c["lorel"] and c["pixel"]["lorel"]["diff"] == pytest.approx(-50.0)
    md = (tmp_path / "main.md").read_text()
    assert "Δ vs random [95 % CI] p" in md and "+50 [" in md and "p=0.125 (n=8)" in md and "McNemar" in md
    abl = write_experiment("ablations", lorel + _rows("lorel_no_flipped_negatives", [0] * 8, "ablations"),
                           tmp_path, {}, refs)
    assert abl["comparisons"]["lorel_no_flipped_negatives"]["lorel"]["diff"] == pytest.approx(-75.0)
    assert "-75 [" in (tmp_path / "ablations.md").read_text()
    gen = write_experiment("generalisation", _rows("lorel", [1] * 4, "generalisation", "project_written"),
                           tmp_path, {}, refs)
    pw = gen["comparisons"]["lorel"]["project_written"]
    assert pw["random"]["n"] == 4 and pw["random"]["diff"] == pytest.approx(75.0)  # only the trials both ran
    assert "project_written" in (tmp_path / "generalisation.md").read_text()


def test_the_rephrasing_table_pairs_another_method_with_lorel_on_the_same_instruction(tmp_path):
    """-PM's rephrased rows are compared with LOReL's trials of the same instruction and start state (not only
    with LOReL on the original instructions), category by category and pooled over the four rephrased ones."""
    def gen(method, wins, category):
        return [dict(r, instruction=f"{category} phrase") for r in _rows(method, wins, "generalisation", category)]
    main_lorel = _rows("lorel", [1, 1, 1, 1, 1, 1, 1, 1])  # LOReL on the original instructions: always succeeds
    refs = {"random": _rows("random", [0] * 8), "lorel": main_lorel}
    verb = [1, 0, 1, 0, 1, 0, 1, 0]
    lorel = gen("lorel", [1, 1, 1, 1, 0, 0, 0, 0], "unseen_noun") + gen("lorel", verb, "unseen_verb")
    pm = gen("lorel_pm", [1, 1, 0, 0, 0, 0, 0, 0], "unseen_noun") + gen("lorel_pm", verb, "unseen_verb")
    res = write_experiment("generalisation", lorel + pm, tmp_path, {}, refs)
    c = res["comparisons"]["lorel_pm"]
    same = "lorel, same instruction"
    assert c["unseen_noun"][same]["diff"] == pytest.approx(-25.0) and c["unseen_noun"][same]["n"] == 8
    assert (c["unseen_noun"][same]["b"], c["unseen_noun"][same]["c"]) == (0, 2)
    assert c["unseen_verb"][same]["diff"] == pytest.approx(0.0)
    assert c["rephrased_pooled"][same]["diff"] == pytest.approx(-12.5) and c["rephrased_pooled"][same]["n"] == 16
    # Against LOReL on the original instructions the same rows are much further below.
    assert c["unseen_noun"]["lorel"]["diff"] == pytest.approx(-75.0)
    assert same not in res["comparisons"]["lorel"].get("unseen_noun", {})
    t = res["table"]["lorel_pm"]["rephrased_pooled"]
    assert t["n"] == 16 and t["average"][0] == pytest.approx(100 * 6 / 16)
    md = (tmp_path / "generalisation.md").read_text()
    pm_md = md[md.index("### lorel_pm"):]
    row = next(line for line in pm_md.splitlines() if line.startswith("| rephrased_pooled "))
    assert "-12 [" in row or "-13 [" in row
    assert "Δ vs lorel, same instruction [95 % CI] p" in pm_md and "same instruction from the same start" in pm_md


def test_the_main_table_shows_every_method_it_has_rows_for(tmp_path):
    """A method outside the usual order (lorel_ensemble, or one of a user's own) gets its row and its paired
    differences instead of being left out of main.md."""
    rnd = _rows("random", [0, 0, 1, 0])
    lorel = _rows("lorel", [1, 1, 1, 0])
    rows = rnd + lorel + _rows("lorel_ensemble", [1, 1, 1, 1]) + _rows("my_method", [0, 1, 0, 0])
    write_experiment("main", rows, tmp_path, {}, {"random": rnd, "lorel": lorel})
    md = (tmp_path / "main.md").read_text()
    names = [line.split("|")[1].strip() for line in md.splitlines() if line.startswith("| ")]
    assert names.index("lorel") < names.index("lorel_ensemble") < names.index("random") < names.index("my_method")
    ens = next(line for line in md.splitlines() if line.startswith("| lorel_ensemble "))
    assert "+25 [" in ens  # against lorel: one trial more of four
