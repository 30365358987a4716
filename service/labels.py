"""Category labels: one spelling per category, whatever the client's keyboard or encoding.

Labels are stored NFC-normalised (so ``café`` typed as ``e`` + combining accent is the same
label as the precomposed one), and a new label is refused when it is only a look-alike of an
existing category: the same text up to case (``Cup``, ``CUP``), compatibility forms (fullwidth
``ｃｕｐ``, the ligature ``ﬁsh``) or non-Latin homoglyphs (Cyrillic ``сup``). Otherwise a robot
that was taught ``cup`` and ``Cup`` would split one object's examples over two outputs.

Homoglyphs come from the Unicode confusables data as packaged by ``confusable-homoglyphs``;
only non-ASCII characters are mapped, so deliberately different ASCII labels (``mug1``,
``mugl``) stay different.
"""

from __future__ import annotations

import unicodedata
from collections.abc import Iterable
from functools import lru_cache

from confusable_homoglyphs import confusables


def normalise(label: str) -> str:
    """The stored form of ``label``: Unicode NFC."""
    return unicodedata.normalize("NFC", label)


def skeleton(label: str) -> str:
    """What ``label`` looks like: NFKC, non-Latin look-alikes mapped to ASCII, case-folded."""
    folded = unicodedata.normalize("NFKC", label)
    return "".join(_ascii_lookalike(ch) for ch in folded).casefold()


def find_lookalike(label: str, existing: Iterable[str]) -> str | None:
    """An existing category that ``label`` would be confused with (never ``label`` itself)."""
    target = skeleton(label)
    for name in existing:
        if name != label and skeleton(name) == target:
            return name
    return None


@lru_cache(maxsize=4096)
def _ascii_lookalike(ch: str) -> str:
    if ch.isascii():
        return ch
    found = confusables.is_confusable(ch, preferred_aliases=["latin"], greedy=True) or []
    for entry in found:
        for glyph in entry.get("homoglyphs", []):
            candidate = str(glyph.get("c", ""))
            if candidate.isascii() and candidate:
                return candidate
    return ch
