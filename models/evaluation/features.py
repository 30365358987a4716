"""Backbone features of a dataset, computed once per (dataset, backbone identity) and cached.

One kind of feature per view fusion (:mod:`models.fusion`, :data:`models.views.VIEW_FUSIONS`):

* ``stacked``: the 3D_DEN input, the three grey views stacked as the three channels;
* ``per-view-max`` / ``per-view-mean``: each grey view copied to three channels and embedded on
  its own, then the three features pooled element-wise (``per-view-max`` is OrthographicNet's);
* ``per-view-max-colour`` / ``per-view-mean-colour``: the same on each view's colour (samples
  without colour, e.g. rendered depth views, use their grey views).

The three views of every triplet of a chunk go through one backbone call, as in the service.
Max and mean pooling of the same per-view features are cached together (one embedding, two
entries), since they differ only after the backbone.

The cache key is a hash of the dataset's fingerprint (name, parameters, file names and sizes),
the backbone identity (architecture, weights hash, preprocessing), the image size and the kind,
so a changed dataset, backbone or preprocessing can never be served stale features. A file is
written to a temporary name and renamed, so an interrupted run leaves no half-written entry.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from numpy.typing import NDArray
from tqdm import tqdm

from models.evaluation.datasets import Split, ViewDataset, ViewSample
from models.fusion import ViewFusion, to_unit_range
from models.views import VIEW_FUSIONS

FeatureKind = str
"""A view fusion name (one of :data:`FEATURE_KINDS`)."""
FEATURE_KINDS: tuple[str, ...] = VIEW_FUSIONS
CACHE_ENV = "DEN3D_CACHE_DIR"
CACHE_FORMAT = "den3d-features-v1"


class Embedder(Protocol):
    """What the feature step needs from :class:`models.backbone.Backbone`."""

    identity: str
    feature_dim: int
    image_size: int

    def embed(self, batch: torch.Tensor) -> np.ndarray: ...


def default_cache_dir() -> Path:
    """``$DEN3D_CACHE_DIR`` if set, else ``~/.cache/den3d/features``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "den3d" / "features"


@dataclass
class FeatureSet:
    """Features of every sample of a dataset, in the dataset's sample order."""

    kind: FeatureKind
    features: NDArray[np.float32]
    categories: list[str]
    splits: list[Split]
    cache_hit: bool

    def by_category(self, split: Split) -> dict[str, NDArray[np.float32]]:
        """Rows of one split grouped by category."""
        out: dict[str, list[int]] = {}
        for i, (c, s) in enumerate(zip(self.categories, self.splits, strict=True)):
            if s == split:
                out.setdefault(c, []).append(i)
        return {c: self.features[idx] for c, idx in sorted(out.items())}


def cache_key(dataset: ViewDataset, identity: str, image_size: int, kind: FeatureKind) -> str:
    blob = json.dumps(
        {
            "format": CACHE_FORMAT,
            "dataset": dataset.name,
            "fingerprint": dataset.fingerprint,
            "backbone": identity,
            "image_size": image_size,
            "kind": kind,
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def pooling_sibling(kind: FeatureKind) -> FeatureKind | None:
    """The per-view kind with the other pooling over the same views (None for ``stacked``)."""
    if kind == "stacked":
        return None
    if kind.startswith("per-view-max"):
        return kind.replace("per-view-max", "per-view-mean", 1)
    return kind.replace("per-view-mean", "per-view-max", 1)


def _embed_samples(
    samples: Sequence[ViewSample],
    backbone: Embedder,
    kind: FeatureKind,
    batch_size: int,
    progress: bool,
    label: str,
) -> dict[FeatureKind, NDArray[np.float32]]:
    """Features of ``kind``, and of its pooling sibling when it has one (same backbone work)."""
    kinds = [kind] + [k for k in (pooling_sibling(kind),) if k is not None]
    outs = {k: np.empty((len(samples), backbone.feature_dim), dtype=np.float32) for k in kinds}
    size = backbone.image_size
    fusion = ViewFusion(kind)
    bar = tqdm(
        total=len(samples),
        desc=f"embed {label} [{kind}]",
        unit="triplet",
        disable=not progress,
        leave=False,
    )
    for start in range(0, len(samples), batch_size):
        chunk = samples[start : start + batch_size]
        grey = np.stack([s.render(size) for s in chunk])
        colour = None
        if fusion.colour and all(s.render_colour is not None for s in chunk):
            colour = np.stack([s.render_colour(size) for s in chunk if s.render_colour])
        inputs = fusion.arrays(grey, colour)
        flat = inputs.reshape(-1, *inputs.shape[2:])
        feats = backbone.embed(to_unit_range(flat))
        for k, out in outs.items():
            out[start : start + len(chunk)] = ViewFusion(k).pool(feats, len(chunk))
        bar.update(len(chunk))
    bar.close()
    return outs


def dataset_features(
    dataset: ViewDataset,
    backbone: Embedder,
    kind: FeatureKind = "stacked",
    *,
    cache_dir: Path | None = None,
    use_cache: bool = True,
    batch_size: int = 32,
    progress: bool = True,
) -> FeatureSet:
    """Features of every sample, from the cache when present, else embedded and stored."""
    if kind not in FEATURE_KINDS:
        raise ValueError(f"unknown feature kind {kind!r}; known: {FEATURE_KINDS}")
    cats = [s.category for s in dataset.samples]
    splits: list[Split] = [s.split for s in dataset.samples]
    folder = cache_dir or default_cache_dir()
    path = _cache_path(folder, dataset, backbone, kind)
    if use_cache and path.exists():
        with np.load(path, allow_pickle=False) as z:
            feats = np.asarray(z["features"], dtype=np.float32)
            keys_hash = str(z["keys_hash"])
        if feats.shape == (len(cats), backbone.feature_dim) and keys_hash == _keys_hash(dataset):
            return FeatureSet(kind, feats, cats, splits, cache_hit=True)
    embedded = _embed_samples(dataset.samples, backbone, kind, batch_size, progress, dataset.name)
    if use_cache:
        folder.mkdir(parents=True, exist_ok=True)
        for k, feats in embedded.items():
            target = _cache_path(folder, dataset, backbone, k)
            tmp = target.with_suffix(f".tmp-{os.getpid()}.npz")
            np.savez(
                tmp,
                features=feats,
                keys_hash=np.array(_keys_hash(dataset)),
                meta=np.array(
                    json.dumps(
                        {"dataset": dataset.summary(), "backbone": backbone.identity, "kind": k}
                    )
                ),
            )
            tmp.replace(target)
    return FeatureSet(kind, embedded[kind], cats, splits, cache_hit=False)


def _cache_path(folder: Path, dataset: ViewDataset, backbone: Embedder, kind: FeatureKind) -> Path:
    key = cache_key(dataset, backbone.identity, backbone.image_size, kind)
    return folder / f"{dataset.name}-{kind}-{key}.npz"


def _keys_hash(dataset: ViewDataset) -> str:
    h = hashlib.sha256()
    for s in dataset.samples:
        h.update(f"{s.key}|{s.category}|{s.split}\n".encode())
    return h.hexdigest()
