"""Novelty: does a recognition show an object the head was never taught?

The head's softmax cannot say so: over the taught categories its probabilities sum to one, so
with two or three categories an unseen object still gets a confident label. Distances in the
backbone's feature space can. A :class:`NoveltyModel` keeps, per category, a bounded bank of
L2-normalised rehearsal features and scores a feature vector by how far it is from what was
taught:

* ``knn``: 1 - the largest cosine to any banked example (the default: an unseen *view* of a
  taught object is close to some taught view of it, even when the class mean is not);
* ``ncm``: 1 - the largest cosine to a class mean (cheaper, slightly weaker).

Higher means more novel. The threshold is **calibrated per version** on scores the model did
not fit: each category is split in two by similarity and each half is scored against a model
without it (:func:`_held_out_scores`): "a new view of a known object", from a viewpoint region
the model has not seen. The threshold is the conformal ``(1 - rate)`` quantile of those scores,
so about ``rate`` of new examples of known categories are called unknown (fewer when new views
are closer to taught ones than the halves are to each other). Categories with a single example
give no such score; if fewer than :data:`MIN_CALIBRATION_ROWS` scores exist (one-shot
teaching) the model is uncalibrated (reported as such) and uses the 10th percentile of
*between-category* scores (each category against the others: what an object the model does
not know looks like), capped at ``fallback_threshold``.

Serialised as safetensors + JSON metadata (no pickle), stored with the model version.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch
from numpy.typing import NDArray
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from models.errors import HeadFormatError, LearningError

Kind = Literal["knn", "ncm"]
CalibrationRule = Literal["split", "leave-one-out"]
CALIBRATION_RULES: tuple[str, ...] = ("split", "leave-one-out")
FORMAT = "den3d-novelty-1"
#: How a version stores its banked rows. Unit-length rows in float16 move a cosine by about
#: 1e-5 (docs/bench/novelty_fp16.py measures it), and halve the bank: at 1,000 categories it was
#: 20.7 of a version's 27.8 MB, written, hashed and read again on every version.
#: Blobs of float32 banks read as before.
BANK_DTYPE = np.float16
#: Fewest leave-one-out scores a threshold is computed from; below it the fallback is used.
MIN_CALIBRATION_ROWS = 5


@dataclass(frozen=True)
class NoveltyParams:
    """How a version's novelty model is built (settings pass these in)."""

    kind: Kind = "knn"
    target_rate: float = 0.05
    """Share of new examples of known categories to be called unknown (the false-unknown rate)."""
    bank_per_category: int = 16
    """Most examples banked per category: bounds memory and the per-recognition cost."""
    fallback_threshold: float = 0.5
    """Threshold used while too few examples exist to calibrate one."""
    calibration: CalibrationRule = "split"
    """How banked rows are held out to calibrate: ``split`` (each category split in two by
    similarity: a new example is a new *viewpoint region* of a taught object, as for views of
    one object on a turntable) or ``leave-one-out`` (each row against all others: a new example
    is one more *instance* like the taught ones, e.g. many different mugs per category)."""
    max_calibration_rows: int = 2048
    """Most banked rows whose held-out scores calibrate the threshold (drawn at random, seeded,
    when the bank is larger; each is still scored against the whole bank). Scoring every row
    against every other costs bank squared: 16 rows x 1,000 categories took 6.9 s a version,
    2048 rows keep it linear (1.45 s there; the 5 % quantile of 2048 scores is off by about
    0.5 % in rate, one sigma). Banks up to this size (128 categories at 16 rows) are calibrated
    on every row, as before."""

    def __post_init__(self) -> None:
        if not 0.0 < self.target_rate < 1.0:
            raise ValueError(f"target_rate must lie in (0, 1), got {self.target_rate}")
        if self.bank_per_category < 1:
            raise ValueError("bank_per_category must be at least 1")
        if self.calibration not in CALIBRATION_RULES:
            raise ValueError(f"calibration must be one of {CALIBRATION_RULES}")
        if self.max_calibration_rows < 1:
            raise ValueError("max_calibration_rows must be at least 1")


@dataclass(frozen=True)
class Calibration:
    threshold: float
    target_rate: float
    achieved_rate: float | None  # on the held-out scores; None when uncalibrated
    rows: int  # held-out scores the threshold came from
    calibrated: bool
    rule: CalibrationRule = "split"


@dataclass(frozen=True)
class BankBlock:
    """One category's part of a bank, as fitted: unit-length rows, the half of the category
    each row was put in for calibration (``split``), and the ids of the examples they came from
    (``None`` when the caller gave none). A later fit takes a block as it is (no sampling, no
    split) for a category whose stored examples did not change (:meth:`NoveltyModel.fit`)."""

    rows: NDArray[np.float32]
    halves: NDArray[np.int8]
    ids: tuple[str, ...] | None = None
    keys: NDArray[np.float32] | None = None
    """Each row's draw key: the calibration scores the rows with the smallest keys."""
    held: NDArray[np.float32] | None = None
    """Each row's held-out score in the fit that made the block (NaN: not scored there); valid
    for that fit's ``kind`` and calibration rule only: a caller that changes either passes raw
    rows instead (the worker does)."""
    best: tuple[str | None, ...] | None = None
    """The category each scored row's held-out score came from (its nearest other row's)."""


class NoveltyModel:
    """Scores feature vectors against the taught categories; see the module docstring."""

    def __init__(
        self,
        kind: Kind,
        categories: list[str],
        bank: NDArray[np.float32],
        bank_labels: NDArray[np.int32],
        calibration: Calibration,
        *,
        halves: NDArray[np.int8] | None = None,
        bank_ids: list[str] | None = None,
        keys: NDArray[np.float32] | None = None,
        held: NDArray[np.float32] | None = None,
        best: NDArray[np.int32] | None = None,
        stored_exact: bool = True,
    ) -> None:
        self.kind = kind
        self.categories = categories
        self.bank = bank
        self.bank_labels = bank_labels
        self.calibration = calibration
        self._means: NDArray[np.float32] | None = None  # ncm's reference, made when first used
        # False for a bank read from a float32 blob (before float16 banks): its blocks are
        # rounded when a later fit takes them, so every fitted bank holds stored values.
        self.stored_exact = stored_exact
        self.halves = halves  # None: a blob from before halves were stored
        self.bank_ids = bank_ids  # None: fitted without example ids
        # Per row: draw key, held-out score (NaN: not scored) and the category index that score
        # came from (-1): what lets the next fit score only rows that changed (:meth:`fit`).
        self.keys, self.held, self.best = keys, held, best

    def blocks(self) -> dict[str, BankBlock]:
        """Every category's :class:`BankBlock` (for reuse by the next version's fit); empty when
        this model predates stored halves, so the next fit starts over."""
        if self.halves is None:
            return {}
        order = np.argsort(self.bank_labels, kind="stable")
        counts = np.bincount(self.bank_labels, minlength=len(self.categories))
        out: dict[str, BankBlock] = {}
        start = 0
        for index, name in enumerate(self.categories):
            rows = order[start : start + counts[index]]
            start += counts[index]
            ids = None if self.bank_ids is None else tuple(self.bank_ids[i] for i in rows)
            stored = self.bank[rows] if self.stored_exact else _as_stored(self.bank[rows])
            block = BankBlock(stored, self.halves[rows], ids)
            if self.keys is not None and self.held is not None and self.best is not None:
                best = tuple(
                    self.categories[b] if b >= 0 else None for b in self.best[rows].tolist()
                )
                block = replace(block, keys=self.keys[rows], held=self.held[rows], best=best)
            out[name] = block
        return out

    @property
    def means(self) -> NDArray[np.float32]:
        """Unit-length class means (what ``ncm`` scores against; ``knn`` never needs them)."""
        if self._means is None:
            self._means = _class_means(self.bank, self.bank_labels, len(self.categories))
        return self._means

    @property
    def threshold(self) -> float:
        return self.calibration.threshold

    @property
    def feature_dim(self) -> int:
        return int(self.bank.shape[1])

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit(
        cls,
        features: Mapping[str, NDArray[np.floating] | BankBlock],
        params: NoveltyParams | None = None,
        *,
        seed: int = 0,
        ids: Mapping[str, Sequence[str]] | None = None,
    ) -> NoveltyModel:
        """Bank up to ``bank_per_category`` rows per category and calibrate the threshold.

        A category given as a :class:`BankBlock` (the previous version's, from
        :meth:`blocks`) is banked as it was: its rows and halves are not drawn or split again,
        which keeps a version's fit proportional to what changed, not to every category taught.
        The threshold is calibrated on the whole new bank either way. ``ids`` (example ids per
        category, row for row) travel with the banked rows, so a later fit can tell whether a
        block's examples are all still stored."""
        params = params or NoveltyParams()
        if not features:
            raise LearningError("a novelty model needs at least one category")
        rng = np.random.default_rng(seed)
        categories = list(features)
        bank = _assemble_bank(categories, features, params, rng, ids)
        calibration, bank_held, bank_best = _calibrate_bank(bank, len(categories), params)
        return cls(
            params.kind,
            categories,
            bank.rows,
            bank.labels,
            calibration,
            halves=bank.halves,
            bank_ids=bank.ids,
            keys=bank.keys,
            held=bank_held,
            best=bank_best,
        )

    # ------------------------------------------------------------------ scoring
    def score(self, x: NDArray[np.floating]) -> NDArray[np.float32]:
        """Novelty of each row of ``x`` (N, D): 1 - the largest cosine (knn: to a banked
        example, ncm: to a class mean). In [0, 2]; higher = more novel."""
        rows = _normalise(np.atleast_2d(np.asarray(x, dtype=np.float32)))
        if rows.shape[1] != self.feature_dim:
            raise LearningError(
                f"features have {rows.shape[1]} dimensions, the novelty model {self.feature_dim}"
            )
        reference = self.bank if self.kind == "knn" else self.means
        # Clipped: a banked row rounded to float16 is a hair off unit length, so the cosine of
        # a query with its own stored copy can exceed 1 by ~1e-4.
        return np.clip(1.0 - (rows @ reference.T).max(axis=1), 0.0, 2.0).astype(np.float32)

    def is_known(self, x: NDArray[np.floating]) -> NDArray[np.bool_]:
        return self.score(x) <= self.threshold

    # ------------------------------------------------------------------ persistence
    def describe(self) -> dict[str, object]:
        c = self.calibration
        return {
            "kind": self.kind,
            "threshold": c.threshold,
            "target_false_unknown_rate": c.target_rate,
            "achieved_false_unknown_rate": c.achieved_rate,
            "calibration_rows": c.rows,
            "calibrated": c.calibrated,
            "calibration_rule": c.rule,
            "banked_examples": len(self.bank),
        }

    def to_bytes(self) -> bytes:
        meta: dict[str, object] = {
            "format": FORMAT,
            "categories": self.categories,
            **self.describe(),
        }
        tensors: dict[str, NDArray[np.generic]] = {
            "bank": _half(self.bank),
            "bank_labels": self.bank_labels,
        }
        if self.halves is not None:
            tensors["bank_halves"] = self.halves
        if self.keys is not None and self.held is not None and self.best is not None:
            tensors.update(bank_keys=self.keys, held_scores=self.held, held_best=self.best)
        if self.bank_ids is not None:
            meta["bank_ids"] = self.bank_ids
        return bytes(st_save(tensors, metadata={"den3d": json.dumps(meta, sort_keys=True)}))

    @classmethod
    def from_bytes(cls, blob: bytes) -> NoveltyModel:
        try:
            tensors = st_load(blob)
            header_len = int.from_bytes(blob[:8], "little")
            header = json.loads(blob[8 : 8 + header_len])
            meta = json.loads(header["__metadata__"]["den3d"])
            if meta.get("format") != FORMAT:
                raise HeadFormatError(f"unknown novelty format {meta.get('format')!r}")
            stored_exact = tensors["bank"].dtype == BANK_DTYPE
            bank = np.asarray(tensors["bank"], dtype=np.float32)
            labels = np.asarray(tensors["bank_labels"], dtype=np.int32)
            categories = [str(c) for c in meta["categories"]]
            achieved = meta["achieved_false_unknown_rate"]
            calibration = Calibration(
                threshold=float(meta["threshold"]),
                target_rate=float(meta["target_false_unknown_rate"]),
                achieved_rate=None if achieved is None else float(achieved),
                rows=int(meta["calibration_rows"]),
                calibrated=bool(meta["calibrated"]),
                rule=meta.get("calibration_rule", "split"),  # blobs older than the rule: split
            )
            kind = meta["kind"]
            # Blobs from before revision 0006's worker hold no halves or ids: still served, and
            # the next version's fit starts over instead of reusing their blocks.
            halves = tensors.get("bank_halves")
            if halves is not None:
                halves = np.asarray(halves, dtype=np.int8)
            calibration_state = [tensors.get(k) for k in ("bank_keys", "held_scores", "held_best")]
            bank_ids = meta.get("bank_ids")
            if bank_ids is not None:
                bank_ids = [str(i) for i in bank_ids]
        except HeadFormatError:
            raise
        except Exception as exc:  # safetensors and json raise several types on garbage
            raise HeadFormatError(f"novelty blob is not valid: {exc}") from exc
        if calibration.rule not in CALIBRATION_RULES:
            raise HeadFormatError(f"unknown calibration rule {calibration.rule!r}")
        if kind not in ("knn", "ncm") or bank.ndim != 2 or len(labels) != len(bank):
            raise HeadFormatError("novelty blob has inconsistent shapes or kind")
        if len(labels) and (labels.min() < 0 or labels.max() >= len(categories)):
            raise HeadFormatError("novelty blob labels name no category")
        if not (np.isfinite(bank).all() and math.isfinite(calibration.threshold)):
            raise HeadFormatError("novelty blob holds non-finite numbers")
        if halves is not None and (
            halves.shape != labels.shape or not np.isin(halves, (0, 1)).all()
        ):
            raise HeadFormatError("novelty blob halves do not match its bank")
        if bank_ids is not None and len(bank_ids) != len(bank):
            raise HeadFormatError("novelty blob ids do not match its bank")
        keys = held = best = None
        if all(t is not None for t in calibration_state):
            keys, held, best = (
                np.asarray(calibration_state[0], dtype=np.float32),
                np.asarray(calibration_state[1], dtype=np.float32),
                np.asarray(calibration_state[2], dtype=np.int32),
            )
            if not (keys.shape == held.shape == best.shape == labels.shape):
                raise HeadFormatError("novelty blob calibration state does not match its bank")
            if len(best) and (best.min() < -1 or best.max() >= len(categories)):
                raise HeadFormatError("novelty blob calibration state names no category")
        return cls(
            kind,
            categories,
            bank,
            labels,
            calibration,
            halves=halves,
            bank_ids=bank_ids,
            keys=keys,
            held=held,
            best=best,
            stored_exact=stored_exact,
        )


def _half(rows: NDArray[np.float32]) -> NDArray[np.float16]:
    """``rows`` as :data:`BANK_DTYPE` (torch's conversion: 3x numpy's at 5 M values)."""
    return torch.from_numpy(np.ascontiguousarray(rows, dtype=np.float32)).half().numpy()


def _as_stored(rows: NDArray[np.float32]) -> NDArray[np.float32]:
    """``rows`` rounded to :data:`BANK_DTYPE` and back: the values a version's blob holds."""
    return torch.from_numpy(_half(rows)).float().numpy()


def _normalise(rows: NDArray[np.floating]) -> NDArray[np.float32]:
    rows = np.asarray(rows, dtype=np.float32)
    norms = np.linalg.norm(rows, axis=1, keepdims=True)
    return rows / np.maximum(norms, 1e-12)


def _block(name: str, value: object, ids: Sequence[str] | None) -> BankBlock:
    """``value`` (raw rows, or a previous fit's block) checked and as a :class:`BankBlock`."""
    previous: BankBlock | None = None
    if isinstance(value, BankBlock):
        rows = np.asarray(value.rows, dtype=np.float32)
        halves, block_ids = np.asarray(value.halves, dtype=np.int8), value.ids
        previous = value
        sizes = [len(v) for v in (value.keys, value.held, value.best) if v is not None]
        if any(size != len(rows) for size in sizes):
            raise LearningError(
                f"category {name!r}: {len(rows)} rows but other lengths beside them"
            )
    else:
        rows = np.asarray(value, dtype=np.float32)
        halves, block_ids = np.zeros(len(rows), dtype=np.int8), None
        if ids is not None:
            block_ids = tuple(str(i) for i in ids)
    if rows.ndim != 2 or len(rows) == 0:
        raise LearningError(f"category {name!r}: expected a non-empty (N, D) array")
    if len(halves) != len(rows) or (block_ids is not None and len(block_ids) != len(rows)):
        raise LearningError(f"category {name!r}: {len(rows)} rows but other lengths beside them")
    if not np.isfinite(rows).all():
        raise LearningError("novelty features must be finite")
    if previous is None:
        return BankBlock(rows, halves, block_ids)
    return BankBlock(rows, halves, block_ids, previous.keys, previous.held, previous.best)


def _fresh_block(block: BankBlock, params: NoveltyParams, rng: np.random.Generator) -> BankBlock:
    """Raw rows made a bank block: at most ``bank_per_category`` of them (a seeded draw),
    unit length, each in one half of the category (``split``) for calibration."""
    rows, ids = block.rows, block.ids
    if len(rows) > params.bank_per_category:
        keep = np.sort(rng.choice(len(rows), params.bank_per_category, replace=False))
        rows = rows[keep]
        ids = None if ids is None else tuple(ids[i] for i in keep)
    rows = _as_stored(_normalise(rows))  # what a version stores
    halves = np.zeros(len(rows), dtype=np.int8)
    if params.calibration == "split" and len(rows) >= 2:
        halves = _two_means(rows).astype(np.int8)
    return BankBlock(rows, halves, ids)


@dataclass(frozen=True)
class _Bank:
    """The blocks of one fit put together, row for row, before the held-out scores are updated."""

    rows: NDArray[np.float32]
    labels: NDArray[np.int32]
    halves: NDArray[np.int8]
    keys: NDArray[np.float32]
    held: NDArray[np.float32]
    """Scores carried from the fit that made each block (NaN: not scored there)."""
    best: NDArray[np.int32]
    drawn: NDArray[np.int64]
    """The categories whose rows are new to this fit."""
    ids: list[str] | None


def _assemble_bank(
    categories: list[str],
    features: Mapping[str, NDArray[np.floating] | BankBlock],
    params: NoveltyParams,
    rng: np.random.Generator,
    ids: Mapping[str, Sequence[str]] | None,
) -> _Bank:
    """Each category's block (a :class:`BankBlock` as given, raw rows drawn and split), in the
    order of ``categories``, concatenated into one bank (:meth:`NoveltyModel.fit`)."""
    index_of = {name: i for i, name in enumerate(categories)}
    banks, labels, halves, keys, held, best = [], [], [], [], [], []
    drawn: list[int] = []  # categories whose rows are new to this fit
    bank_ids: list[str] | None = []
    for index, name in enumerate(categories):
        block = _block(name, features[name], None if ids is None else ids.get(name))
        if not isinstance(features[name], BankBlock):
            block = _fresh_block(block, params, rng)
        n = len(block.rows)
        block_keys, block_held = block.keys, block.held
        if block_keys is None:
            block_keys = rng.random(n, dtype=np.float32)
        block_best = np.full(n, -1, dtype=np.int32)
        if block_held is None or block.best is None:
            drawn.append(index)  # rows new to this fit: nothing carried from an earlier one
            block_held = np.full(n, np.nan, dtype=np.float32)
        else:
            block_best = np.array([index_of.get(b, -1) if b else -1 for b in block.best])
        banks.append(block.rows)
        labels.append(np.full(n, index, dtype=np.int32))
        halves.append(block.halves)
        keys.append(block_keys)
        held.append(block_held)
        best.append(block_best.astype(np.int32))
        if bank_ids is not None and block.ids is not None:
            bank_ids.extend(block.ids)
        else:
            bank_ids = None
    if len({b.shape[1] for b in banks}) != 1:
        raise LearningError("novelty features of all categories must have one dimension")
    # Every block holds what a version stores (float16 values, :data:`BANK_DTYPE`): fresh
    # rows are rounded when drawn, a kept block's rows came from a stored bank. So the
    # threshold is calibrated on exactly the bank the API serves.
    return _Bank(
        rows=np.concatenate(banks),
        labels=np.concatenate(labels),
        halves=np.concatenate(halves).astype(np.int8),
        keys=np.concatenate(keys).astype(np.float32),
        held=np.concatenate(held).astype(np.float32),
        best=np.concatenate(best),
        drawn=np.asarray(drawn, dtype=np.int64),
        ids=bank_ids,
    )


def _calibrate_bank(
    bank: _Bank, n_categories: int, params: NoveltyParams
) -> tuple[Calibration, NDArray[np.float32], NDArray[np.int32]]:
    """The threshold's calibration on ``bank``'s held-out scores, with those scores and the
    category each came from (:func:`_update_held_out`); the between-category fallback when
    too few scores exist."""
    groups = _groups(bank.labels, bank.halves, n_categories, params.calibration)
    bank_held, bank_best = _update_held_out(
        params.kind,
        bank.rows,
        bank.labels,
        n_categories,
        groups,
        _calibration_rows(groups, bank.keys, params.max_calibration_rows),
        bank.held,
        bank.best,
        bank.drawn,
    )
    scores = bank_held[~np.isnan(bank_held)]
    calibration = _calibrate(scores, params)
    if not calibration.calibrated and n_categories >= 2:
        # Too few examples per category (one-shot teaching): no within-category evidence,
        # but the categories themselves show how different an *other* object looks.
        between = _between_category_scores(params.kind, bank.rows, bank.labels, n_categories)
        fallback = min(params.fallback_threshold, float(np.quantile(between, 0.1)))
        calibration = Calibration(
            fallback, params.target_rate, None, calibration.rows, False, params.calibration
        )
    return calibration, bank_held, bank_best


def _groups(
    labels: NDArray[np.int32],
    halves: NDArray[np.int8],
    n_categories: int,
    rule: CalibrationRule,
) -> NDArray[np.int64]:
    """Each banked row's calibration group, held out together: its category's half
    (``split``) or the row alone (``leave-one-out``); -1 for the row of a one-row category
    (not scored)."""
    counts = np.bincount(labels, minlength=n_categories)
    if rule == "leave-one-out":
        groups = 2 * len(labels) + np.arange(len(labels), dtype=np.int64)  # apart from halves
    else:
        groups = labels.astype(np.int64) * 2 + halves
    return np.where(counts[labels] >= 2, groups, -1)


def _calibration_rows(
    groups: NDArray[np.int64], keys: NDArray[np.float32], max_rows: int | None
) -> NDArray[np.int64]:
    """The banked rows whose held-out scores calibrate: every row of a group (not a one-row
    category), or the ``max_rows`` of them with the smallest draw keys: a uniform draw that a
    later fit keeps, but for rows that come or go (``NoveltyParams.max_calibration_rows``)."""
    rows = np.flatnonzero(groups >= 0)
    if max_rows is not None and len(rows) > max_rows:
        rows = np.sort(rows[np.argpartition(keys[rows], max_rows - 1)[:max_rows]])
    return rows


def _update_held_out(
    kind: Kind,
    bank: NDArray[np.float32],
    labels: NDArray[np.int32],
    n_categories: int,
    groups: NDArray[np.int64],
    rows: NDArray[np.int64],
    held: NDArray[np.float32],
    best: NDArray[np.int32],
    drawn: NDArray[np.int64],
) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
    """Held-out scores (and the category each came from) of ``rows``; NaN / -1 elsewhere.

    A row a previous fit scored (``held``, ``best``) whose score came from a category still
    banked as it was keeps it, lowered where a ``drawn`` category (rows new to this fit) comes
    closer: the number :func:`_held_out_scores` would compute, since nothing it was computed
    from changed (up to float32 rounding: BLAS may sum a cosine in another order for another
    matrix shape). Every other row is scored against the whole bank. So a version that
    adds one category scores a few rows, not ``max_calibration_rows`` against the whole bank.
    """
    out_held = np.full(len(bank), np.nan, dtype=np.float32)
    out_best = np.full(len(bank), -1, dtype=np.int32)
    fresh_category = np.zeros(n_categories, dtype=bool)
    fresh_category[drawn] = True
    carried = ~np.isnan(held[rows]) & (best[rows] >= 0)
    carried &= ~fresh_category[np.clip(best[rows], 0, None)] & ~fresh_category[labels[rows]]
    keep, score = rows[carried], rows[~carried]
    out_held[score], out_best[score] = _held_out_scores(
        kind, bank, labels, n_categories, groups, score
    )
    out_held[keep], out_best[keep] = held[keep], best[keep]
    if len(keep) and len(drawn):
        if kind == "knn":
            ref_rows = np.flatnonzero(fresh_category[labels])
            reference, ref_labels = bank[ref_rows], labels[ref_rows]
        else:
            reference = _class_means(bank, labels, n_categories)[drawn]
            ref_labels = drawn.astype(np.int32)
        cos = bank[keep] @ reference.T
        nearest = cos.argmax(axis=1)
        closer = (1.0 - cos[np.arange(len(keep)), nearest]).astype(np.float32)
        lower = closer < out_held[keep]
        out_held[keep[lower]] = closer[lower]
        out_best[keep[lower]] = ref_labels[nearest[lower]]
    return out_held, out_best


def _held_out_scores(
    kind: Kind,
    bank: NDArray[np.float32],
    labels: NDArray[np.int32],
    n_categories: int,
    groups: NDArray[np.int64],
    scored: NDArray[np.int64],
) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
    """Scores of the banked rows ``scored`` against a model that never saw their ``groups``
    (:func:`_groups`), and the category each score came from: with the ``split`` rule each
    category (of 2+ rows) is split in two by feature similarity (a 2-means split seeded by its
    two least similar rows, :func:`_two_means`), and each half is scored against the other half
    plus every other category.

    Leave-one-out would keep the row's nearest neighbours, which for views taught a few degrees
    apart is far closer than a *new* view is: calibrated that way, COIL-20 objects at untaught
    angles came back unknown 58 % of the time at a 5 % target. Splitting the category by
    similarity holds out a whole region of it, as a new viewpoint does. ``leave-one-out`` (each
    row its own group) is the rule for instance-level data, where a new example is another
    instance rather than another viewpoint (``NoveltyParams.calibration``).
    """
    scores = np.empty(len(scored), dtype=np.float32)
    nearest = np.empty(len(scored), dtype=np.int32)
    if len(scored) == 0:
        return scores, nearest
    members, group_of = _members(groups)
    if kind == "knn":
        # One pass over the bank in row blocks (bounded memory): cosines to every banked row,
        # with the row's own half masked out (its members looked up, not found by comparing).
        for start in range(0, len(scored), 1024):
            rows = scored[start : start + 1024]
            block = bank[rows] @ bank.T
            cols = members[group_of[rows]]
            at = np.broadcast_to(np.arange(len(rows))[:, None], cols.shape)
            own = cols >= 0
            block[at[own], cols[own]] = -np.inf
            arg = block.argmax(axis=1)
            scores[start : start + len(rows)] = 1.0 - block[np.arange(len(rows)), arg]
            nearest[start : start + len(rows)] = labels[arg]
        return scores, nearest
    # ncm: each half against the class means with that half's rows taken out of its class.
    sums, counts = _class_sums(bank, labels, n_categories)
    class_means = _means(sums, counts)
    scored_groups = group_of[scored]
    for group in np.unique(scored_groups):
        rows = members[group]
        rows = rows[rows >= 0]  # the whole half leaves its class mean
        c = int(labels[rows[0]])
        own_sum = sums[c] - bank[rows].sum(axis=0)
        means = class_means.copy()
        means[c] = _normalise((own_sum / max(counts[c] - len(rows), 1.0))[None, :])[0]
        at = np.flatnonzero(scored_groups == group)  # its rows that are scored
        cos = bank[scored[at]] @ means.T
        arg = cos.argmax(axis=1)
        scores[at] = 1.0 - cos[np.arange(len(at)), arg]
        nearest[at] = arg
    return scores, nearest


def _members(groups: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """``members[g]``: the rows of group ``g`` (padded with -1), and each row's ``g``."""
    live = np.flatnonzero(groups >= 0)
    _, inverse = np.unique(groups[live], return_inverse=True)
    sizes = np.bincount(inverse)
    order = np.argsort(inverse, kind="stable")
    starts = np.cumsum(sizes) - sizes
    members = np.full((len(sizes), int(sizes.max())), -1, dtype=np.int64)
    members[inverse[order], np.arange(len(order)) - starts[inverse[order]]] = live[order]
    group_of = np.full(len(groups), -1, dtype=np.int64)
    group_of[live] = inverse
    return members, group_of


def _between_category_scores(
    kind: Kind, bank: NDArray[np.float32], labels: NDArray[np.int32], n_categories: int
) -> NDArray[np.float32]:
    """Each row scored against the model without its whole category: what novel looks like."""
    out = []
    for c in range(n_categories):
        rows, keep = labels == c, labels != c
        if kind == "knn":
            best = (bank[rows] @ bank[keep].T).max(axis=1)
        else:
            means = _class_means(bank[keep], labels[keep], n_categories)
            present = np.bincount(labels[keep], minlength=n_categories) > 0
            best = (bank[rows] @ means[present].T).max(axis=1)
        out.append(1.0 - best)
    return np.concatenate(out).astype(np.float32)


def _two_means(rows: NDArray[np.float32], iterations: int = 10) -> NDArray[np.int64]:
    """0/1 per row: a cosine 2-means split seeded by the least similar pair (deterministic)."""
    sim = rows @ rows.T
    i, j = np.unravel_index(int(np.argmin(sim)), sim.shape)
    centres = rows[[i, j]]
    assign = np.zeros(len(rows), dtype=np.int64)
    for _ in range(iterations):
        new = np.argmax(rows @ centres.T, axis=1)
        new[i], new[j] = 0, 1  # both halves stay non-empty
        if np.array_equal(new, assign):
            break
        assign = new
        centres = _normalise(np.stack([rows[assign == g].mean(axis=0) for g in (0, 1)]))
    return assign


def _class_sums(
    bank: NDArray[np.float32], labels: NDArray[np.int32], n_categories: int
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Per category: the sum of its banked rows and how many there are."""
    counted = np.bincount(labels, minlength=n_categories)
    sums = np.zeros((n_categories, bank.shape[1]), dtype=np.float32)
    present = np.flatnonzero(counted)
    if len(present):
        # Rows sorted by category and summed per run (np.add.at is ~10x slower: 0.25 s at
        # 16,000 rows, paid again whenever a version's novelty model is loaded).
        starts = (np.cumsum(counted) - counted)[present]
        if np.all(labels[1:] >= labels[:-1]):  # a fitted bank is in category order already
            sums[present] = np.add.reduceat(bank, starts, axis=0)
        else:
            order = np.argsort(labels, kind="stable")
            sums[present] = np.add.reduceat(bank[order], starts, axis=0)
    return sums, counted.astype(np.float32)


def _means(sums: NDArray[np.float32], counts: NDArray[np.float32]) -> NDArray[np.float32]:
    """The ncm reference: unit-length class means (a category without rows gives zeros)."""
    return _normalise(sums / np.maximum(counts, 1.0)[:, None])


def _class_means(
    bank: NDArray[np.float32], labels: NDArray[np.int32], n_categories: int
) -> NDArray[np.float32]:
    return _means(*_class_sums(bank, labels, n_categories))


def _calibrate(scores: NDArray[np.float32], params: NoveltyParams) -> Calibration:
    n = len(scores)
    if n < MIN_CALIBRATION_ROWS:
        return Calibration(
            params.fallback_threshold, params.target_rate, None, n, False, params.calibration
        )
    # Conformal quantile: with n exchangeable scores, a new one exceeds the ceil((n+1)(1-a))-th
    # smallest with probability at most a.
    rank = min(n, math.ceil((n + 1) * (1.0 - params.target_rate)))
    threshold = float(np.sort(scores)[rank - 1])
    achieved = float((scores > threshold).mean())
    return Calibration(threshold, params.target_rate, achieved, n, True, params.calibration)
