"""What every dataset is made of: :class:`ViewSample` (one object as three lazily rendered views)
and :class:`ViewDataset` (a named list of them with a fingerprint), and :class:`DatasetError`.

The loaders (:mod:`models.evaluation.datasets`) and the generator
(:mod:`models.evaluation.synthetic`) both build on this module, which imports neither of them.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from models.errors import InvalidInputError

Split = Literal["train", "test"]


class DatasetError(InvalidInputError):
    """A dataset folder that is missing, empty or not in the layout asked for."""


@dataclass(frozen=True)
class ViewSample:
    """One object seen as three views, and what it is."""

    category: str
    instance: str
    split: Split
    key: str
    """Stable id within the dataset (file names or generator coordinates)."""
    render: Callable[[int], NDArray[np.uint8]] = field(compare=False, repr=False)
    """image_size -> the three grey views, ``uint8`` ``(3, S, S)``."""
    render_colour: Callable[[int], NDArray[np.uint8]] | None = field(
        default=None, compare=False, repr=False
    )
    """image_size -> the same views in RGB, ``uint8`` ``(3, S, S, 3)``; None when the source has
    no colour (rendered depth views): the colour fusions then use the grey views."""


@dataclass
class ViewDataset:
    """A named list of samples; ``params`` are the choices that produced it (for the cache key)."""

    name: str
    params: dict[str, Any]
    samples: list[ViewSample]
    fingerprint: str = ""

    def __post_init__(self) -> None:
        if not self.samples:
            raise DatasetError(f"dataset {self.name!r} has no samples")
        if not self.fingerprint:
            self.fingerprint = fingerprint_of(self.name, self.params, [s.key for s in self.samples])

    @property
    def categories(self) -> list[str]:
        return sorted({s.category for s in self.samples})

    def split(self, split: Split) -> list[ViewSample]:
        return [s for s in self.samples if s.split == split]

    def summary(self) -> dict[str, Any]:
        train, test = self.split("train"), self.split("test")
        return {
            "name": self.name,
            "params": self.params,
            "categories": len(self.categories),
            "train_triplets": len(train),
            "test_triplets": len(test),
            "train_instances": len({(s.category, s.instance) for s in train}),
            "test_instances": len({(s.category, s.instance) for s in test}),
            "fingerprint": self.fingerprint,
        }


def fingerprint_of(name: str, params: dict[str, Any], keys: Sequence[str]) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"name": name, "params": params}, sort_keys=True).encode())
    for key in keys:
        h.update(key.encode())
        h.update(b"\0")
    return h.hexdigest()[:24]
