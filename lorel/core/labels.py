"""Which label rows of a snapshot train a model: the "do nothing" filter, the same rule for every family.

The original keeps "do nothing" episodes in simulation (docs/protocol.md, "Data"): the classifier must see
unchanged scenes, or the planner is paid for inaction. Crowd annotators, though, flag episodes where nothing
happened ("did nothing") or that they could not judge ("can't tell"), and those rows are unreliable
instructions. So the default, ``auto``, drops flagged rows only where a person wrote them (source "human", what
the annotation service exports); ``on`` drops every flagged row, ``off`` none. A row without an instruction
never trains.
"""

from __future__ import annotations

FILTER_MODES = ("auto", "on", "off")
CROWD_SOURCES = frozenset({"human"})


def _flagged(row: dict) -> bool:
    return bool(row.get("did_nothing") or row.get("cant_tell"))


def keep_row(row: dict, mode: str = "auto") -> bool:
    if mode not in FILTER_MODES:
        raise ValueError(f"filter_do_nothing must be one of {', '.join(FILTER_MODES)}, got {mode!r}")
    if not str(row.get("instruction", "")).strip():
        return False
    if mode == "off" or not _flagged(row):
        return True
    return mode == "auto" and row.get("source") not in CROWD_SOURCES


def usable_rows(labels: list[dict], mode: str = "auto") -> list[dict]:
    return [r for r in labels if keep_row(r, mode)]


def describe_filter(labels: list[dict], mode: str) -> str:
    flagged = sum(_flagged(r) for r in labels)
    kept = len(usable_rows(labels, mode))
    return f"{len(labels)} label rows, {flagged} flagged did_nothing/cant_tell, {kept} usable (filter {mode})"
