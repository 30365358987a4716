"""Category labels: one spelling per category, whatever the client's keyboard or encoding.

Labels are stored NFC-normalised (so ``café`` typed as ``e`` + combining accent is the same
label as the precomposed one), and a new label is refused when it is only a look-alike of an
existing category: the same text up to case (``Cup``, ``CUP``), compatibility forms (fullwidth
``ｃｕｐ``, the ligature ``ﬁsh``, small capital ``ᴄup``) or homoglyphs from other scripts
(Cyrillic ``сup``, Greek lunate sigma ``ϲup``, the click letter ``ǀamp``). Otherwise a robot
that was taught ``cup`` and ``Cup`` would split one object's examples over two outputs.

Two labels are look-alikes when their Unicode TR39 confusable skeletons are equal, computed by
``disarm`` (its ``skeleton_key``: the TR39 skeleton, case-folded). Digits stay themselves, so
deliberately different ASCII labels such as ``mug1`` and ``mugl`` stay different; TR39 does
merge ``I`` with ``l`` (``mugI`` is a look-alike of ``mugl``), as they render alike in many fonts.
"""

from __future__ import annotations

import unicodedata
from collections.abc import Iterable
from functools import lru_cache

from disarm import skeleton_key


def normalise(label: str) -> str:
    """The stored form of ``label``: Unicode NFC."""
    return unicodedata.normalize("NFC", label)


@lru_cache(maxsize=4096)
def skeleton(label: str) -> str:
    """What ``label`` looks like: its TR39 confusable skeleton, case-folded."""
    return skeleton_key(unicodedata.normalize("NFKC", label), digit_policy="numeric")


def find_lookalike(label: str, existing: Iterable[str]) -> str | None:
    """An existing category that ``label`` would be confused with (never ``label`` itself)."""
    target = skeleton(label)
    for name in existing:
        if name != label and skeleton(name) == target:
            return name
    return None
