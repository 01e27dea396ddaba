"""Text as the "nothing" filter compares it: what a reader sees, not which code points were typed.

A label like "n\u200bothing" (a zero-width space inside), "ｎｏｔｈｉｎｇ" (full-width letters) or "nоthing"
(a Cyrillic о) reads as "nothing" to a person and so must match the phrase "nothing". The steps: NFKC
(full-width and compatibility forms), drop format characters (zero-width spaces and joiners, soft
hyphens, direction marks: category Cf) and combining marks after decomposition (so "nöthing" matches),
map letters of other scripts that look like Latin ones to those, unify apostrophes, case-fold and collapse
whitespace. The look-alike table covers the Cyrillic and Greek letters that render like Latin ones in
common fonts; it is not the whole of Unicode's confusables list (docs/service.md says what remains).

The result is stored beside the label (annotations.text_norm) so that SQL can filter on it.
"""

from __future__ import annotations

import re
import unicodedata

# Cyrillic and Greek letters (lower and upper case) that look like a Latin letter; case-folding comes after.
_LOOKALIKES = {
    # Cyrillic
    "а": "a", "в": "b", "с": "c", "ԁ": "d", "е": "e", "ё": "e", "һ": "h", "і": "i", "ї": "i", "ј": "j", "к": "k",
    "ӏ": "l", "м": "m", "н": "h", "о": "o", "р": "p", "ԛ": "q", "ѕ": "s", "т": "t", "у": "y", "ԝ": "w",
    "х": "x", "ү": "y", "ь": "b", "ɡ": "g",
    "А": "A", "В": "B", "С": "C", "Е": "E", "Ё": "E", "Н": "H", "І": "I", "Ї": "I", "Ј": "J", "К": "K",
    "М": "M", "О": "O", "Р": "P", "Ѕ": "S", "Т": "T", "У": "Y", "Х": "X", "Ү": "Y", "Ԝ": "W",
    # Greek
    "α": "a", "β": "b", "ε": "e", "η": "n", "ι": "i", "κ": "k", "ν": "v", "ο": "o", "ρ": "p", "τ": "t",
    "υ": "u", "χ": "x", "ω": "w",
    "Α": "A", "Β": "B", "Ε": "E", "Ζ": "Z", "Η": "H", "Ι": "I", "Κ": "K", "Μ": "M", "Ν": "N", "Ο": "O",
    "Ρ": "P", "Τ": "T", "Υ": "Y", "Χ": "X",
    # Latin letters that read as others
    "ı": "i", "ȷ": "j", "ℓ": "l",
    # apostrophes and quotes typed by phones and word processors
    "\u2018": "'", "\u2019": "'", "\u201b": "'", "\u2032": "'", "\u02bc": "'", "`": "'", "´": "'",
}
_TABLE = str.maketrans(_LOOKALIKES)
_SPACE = re.compile(r"\s+")


def normalise_text(text: str) -> str:
    t = unicodedata.normalize("NFKC", text)
    t = t.translate(_TABLE)  # before decomposing: some look-alikes (ё, ї) decompose into a base plus a mark
    t = unicodedata.normalize("NFD", t)
    t = "".join(c for c in t if unicodedata.category(c) not in ("Cf", "Mn", "Me"))
    t = unicodedata.normalize("NFC", t.translate(_TABLE)).casefold()
    return _SPACE.sub(" ", t).strip()


def nothing_phrases(phrases: list[str]) -> list[str]:
    """The configured phrases, normalised the same way as the labels they are matched against."""
    return [p for p in (normalise_text(p) for p in phrases) if p]


def matches_nothing(text: str, phrases: list[str]) -> bool:
    low = normalise_text(text)
    return any(p in low for p in nothing_phrases(phrases))


def nothing_clause(phrases: list[str]):
    """SQL: the normalised text contains one of the phrases (the same test as matches_nothing); None if none."""
    from sqlalchemy import or_

    from .models import Annotation

    norm = nothing_phrases(phrases)
    return or_(*[Annotation.text_norm.contains(p, autoescape=True) for p in norm]) if norm else None
