"""How the three views of a triplet reach the backbone, and how their features become one vector.

* ``stacked`` (the paper, 3D_DEN): the three grey views are the three channels of one image;
  one backbone pass per triplet.
* ``per-view-mean`` / ``per-view-max``: each grey view, copied to three channels, is embedded on
  its own and the three feature vectors are pooled element-wise (mean or max), as OrthographicNet
  does. Three passes per triplet, batched into one backbone call.
* ``per-view-mean-colour`` / ``per-view-max-colour``: the same with each view's colour
  (:attr:`models.views.ViewTriplet.colour`); a triplet without colour (point-cloud depth views,
  a caller that decoded grey) uses its grey views copied to three channels, which is what a grey
  image decoded as RGB is anyway.

The fusion is part of the feature identity (:func:`models.views.preprocessing_identity`), so
features of two fusions are never mixed: a store written with one needs ``den3d reembed`` to be
read with another.

Tensors: :meth:`ViewFusion.batch` gives ``(B, V, 3, S, S)`` in [-1, 1] with ``V`` =
:attr:`ViewFusion.views_per_triplet` (1 stacked, 3 per view); :meth:`ViewFusion.pool` maps the
backbone's ``(B * V, D)`` features back to ``(B, D)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
import torch
from numpy.typing import NDArray

from models.views import VIEW_FUSIONS, ViewTriplet, check_batchable, check_view_fusion

DEFAULT_VIEW_FUSION: Final = "stacked"
"""What :class:`ViewFusion` and ``build_backbone`` assume when not told: the paper's input, and
the identity every store written before fusions existed holds."""

Pooling = Literal["mean", "max"]


@dataclass(frozen=True)
class ViewFusion:
    """One of :data:`models.views.VIEW_FUSIONS`, with what it means for tensors and features."""

    name: str = DEFAULT_VIEW_FUSION

    def __post_init__(self) -> None:
        check_view_fusion(self.name)

    @property
    def per_view(self) -> bool:
        return self.name != "stacked"

    @property
    def colour(self) -> bool:
        """True when the backbone sees each view's colour (the triplet needs ``colour=True``)."""
        return self.name.endswith("-colour")

    @property
    def pooling(self) -> Pooling | None:
        """``mean`` or ``max`` for the per-view fusions, None for ``stacked``."""
        if not self.per_view:
            return None
        return "max" if self.name.startswith("per-view-max") else "mean"

    @property
    def views_per_triplet(self) -> int:
        """Backbone inputs per triplet: 1 stacked, 3 per view."""
        return 3 if self.per_view else 1

    def arrays(
        self, grey: NDArray[np.uint8], colour: NDArray[np.uint8] | None = None
    ) -> NDArray[np.uint8]:
        """``uint8`` backbone inputs ``(B, V, 3, S, S)`` from grey ``(B, 3, S, S)`` views.

        ``colour`` ``(B, 3, S, S, 3)`` is used by the colour fusions when given.
        """
        if grey.ndim != 4 or grey.shape[1] != 3:
            raise ValueError(f"expected grey views (B, 3, S, S), got shape {grey.shape}")
        if not self.per_view:
            return grey[:, None]
        if self.colour and colour is not None:
            if colour.shape != (*grey.shape, 3):
                raise ValueError(
                    f"colour views must have shape {(*grey.shape, 3)}, got {colour.shape}"
                )
            return np.ascontiguousarray(np.moveaxis(colour, -1, 2))
        return np.ascontiguousarray(np.repeat(grey[:, :, None], 3, axis=2))

    def batch(self, triplets: Sequence[ViewTriplet]) -> torch.Tensor:
        """``float32`` ``(B, V, 3, S, S)`` in [-1, 1]; all triplets must share one image size."""
        check_batchable(triplets)
        grey = np.stack([t.views for t in triplets])
        colour = None
        if self.colour and all(t.colour is not None for t in triplets):
            colour = np.stack([t.colour for t in triplets if t.colour is not None])
        elif self.colour:
            # Mixed batch: each triplet on its own terms, then one array.
            parts = [self.arrays(t.views[None], _colour_of(t)) for t in triplets]
            return to_unit_range(np.concatenate(parts))
        return to_unit_range(self.arrays(grey, colour))

    def pool(self, features: NDArray[np.float32], triplets: int) -> NDArray[np.float32]:
        """``(triplets * V, D)`` backbone features -> one ``(triplets, D)`` vector per triplet."""
        views = self.views_per_triplet
        if features.shape[0] != triplets * views:
            raise ValueError(
                f"expected {triplets * views} feature rows for {triplets} triplets, "
                f"got {features.shape[0]}"
            )
        if views == 1:
            return features
        grouped = features.reshape(triplets, views, -1)
        pooled = grouped.max(axis=1) if self.pooling == "max" else grouped.mean(axis=1)
        return np.ascontiguousarray(pooled, dtype=np.float32)


def _colour_of(triplet: ViewTriplet) -> NDArray[np.uint8] | None:
    return None if triplet.colour is None else triplet.colour[None]


def to_unit_range(views: NDArray[np.uint8]) -> torch.Tensor:
    """``uint8`` -> ``float32`` tensor in [-1, 1] (``x / 127.5 - 1``), any shape."""
    scaled = views.astype(np.float32)
    scaled /= np.float32(127.5)
    scaled -= np.float32(1.0)
    return torch.from_numpy(scaled)


def parse_view_fusion(name: str) -> ViewFusion:
    """A :class:`ViewFusion` by name; ``ValueError`` naming the known ones otherwise."""
    return ViewFusion(check_view_fusion(name.strip().lower()))


__all__ = [
    "DEFAULT_VIEW_FUSION",
    "VIEW_FUSIONS",
    "ViewFusion",
    "parse_view_fusion",
    "to_unit_range",
]
