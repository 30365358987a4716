"""A task's data: the examples checked, the stored examples replayed (Algorithm 1), and each
category's rows split into training rows and a held-out validation share (never test data)."""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from models.den.params import DenHyperParams, ValRows, validate_category_name
from models.errors import LearningError
from models.rehearsal import RehearsalSource, rehearsal_quota


@dataclass
class TaskData:
    """One task's rows, prepared for the head; ``held_out`` False: validation is the training
    data (too few examples to hold any out)."""

    x_train: torch.Tensor
    y_train: torch.Tensor
    x_val: torch.Tensor
    y_val: torch.Tensor
    held_out: bool


def check_examples(
    new_examples: Mapping[str, np.ndarray], feature_dim: int
) -> dict[str, np.ndarray]:
    """Each name valid, each category's rows a non-empty finite ``(n, feature_dim)`` array."""
    if not new_examples:
        raise LearningError("a task needs at least one example")
    out: dict[str, np.ndarray] = {}
    for name, rows in new_examples.items():
        validate_category_name(name)
        arr = np.asarray(rows, dtype=np.float32)
        if arr.ndim == 1:
            arr = arr[None, :]
        if arr.ndim != 2 or arr.shape[1] != feature_dim or len(arr) == 0:
            raise LearningError(
                f"examples of {name!r} must have shape (n>=1, {feature_dim}), got {arr.shape}"
            )
        if not np.isfinite(arr).all():
            raise LearningError(f"examples of {name!r} contain NaN or inf")
        out[name] = arr
    return out


def sample_replay(
    rehearsal: RehearsalSource,
    n_new: int,
    categories: Sequence[str],
    hp: DenHyperParams,
    seed: int,
    feature_dim: int,
) -> dict[str, np.ndarray]:
    """Algorithm 1: the stored examples of known categories replayed with ``n_new`` new rows."""
    quota = rehearsal_quota(n_new, list(categories), hp.rho, hp.rehearsal_cap)
    sampled = rehearsal.sample(quota, seed)
    replay = {k: np.asarray(v, np.float32) for k, v in sampled.items()}
    for name, rows in replay.items():
        if name not in categories:
            raise LearningError(f"rehearsal returned unknown category {name!r}")
        if rows.ndim != 2 or rows.shape[1] != feature_dim:
            raise LearningError(f"rehearsal rows for {name!r} have shape {rows.shape}")
    return replay


def row_keys(rows: np.ndarray, seed: int) -> np.ndarray:
    """A number in [0, 1) per row from a keyed hash of its float32 bytes: the same row (a
    replayed copy of a stored example included) gets the same key in every task."""
    key = int(seed).to_bytes(8, "little", signed=True)
    data = np.ascontiguousarray(rows, dtype="<f4")
    digests = (hashlib.blake2b(r.tobytes(), digest_size=8, key=key).digest() for r in data)
    return np.array([int.from_bytes(d, "little") / 2.0**64 for d in digests])


def validation_rows(
    rows: np.ndarray,
    val_fraction: float,
    rule: ValRows,
    gen: torch.Generator,
    *,
    seed: int = 0,
    first_seen: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """The indices of a category's rows in this task that validate, and of those that train.

    'redrawn': ``val_fraction`` of the rows at random (at least one when there are >= 3), the
    training rows in the drawn order. 'fixed': the rows whose :func:`row_keys` fall below
    ``val_fraction``, the same rows in every task, so none of them is ever trained on. Two
    exceptions keep a category learnable: when every row of the task would validate, all
    train; and a category seen for the first time with >= 3 rows and none below the threshold
    validates on its lowest-keyed row in this task only (no task has trained on it yet)."""
    n = len(rows)
    if rule == "redrawn":
        n_val = 0 if val_fraction == 0 or n < 3 else max(1, round(n * val_fraction))
        perm = torch.randperm(n, generator=gen).numpy()
        return perm[:n_val], perm[n_val:]
    keys = row_keys(rows, seed)
    val = keys < val_fraction
    if val.all():
        val[:] = False
    elif first_seen and not val.any() and n >= 3 and val_fraction > 0:
        val[int(np.argmin(keys))] = True
    return np.flatnonzero(val), np.flatnonzero(~val)


def split_task(
    categories: Sequence[str],
    new: Mapping[str, np.ndarray],
    replay: Mapping[str, np.ndarray],
    val_fraction: float,
    prepare: Callable[[np.ndarray], torch.Tensor],
    gen: torch.Generator,
    *,
    rule: ValRows = "redrawn",
    seed: int = 0,
    first_seen: Collection[str] = (),
) -> TaskData:
    """Per category, hold out its validation rows (:func:`validation_rows`).

    Labels are the categories' indices; ``prepare`` turns feature rows into the head's input;
    ``first_seen``: the categories this task adds."""
    xs_tr: list[np.ndarray] = []
    ys_tr: list[np.ndarray] = []
    xs_va: list[np.ndarray] = []
    ys_va: list[np.ndarray] = []
    for label, name in enumerate(categories):
        parts = [a for a in (replay.get(name), new.get(name)) if a is not None]
        if not parts:
            continue
        rows = np.concatenate(parts, axis=0)
        val, train = validation_rows(
            rows, val_fraction, rule, gen, seed=seed, first_seen=name in first_seen
        )
        xs_va.append(rows[val])
        ys_va.append(np.full(len(val), label))
        xs_tr.append(rows[train])
        ys_tr.append(np.full(len(train), label))
    x_tr = prepare(np.concatenate(xs_tr))
    y_tr = torch.as_tensor(np.concatenate(ys_tr), dtype=torch.long)
    y_va = torch.as_tensor(np.concatenate(ys_va), dtype=torch.long)
    if len(y_va) == 0:
        # Too few examples to hold any out: decide on the training data and say so.
        return TaskData(x_tr, y_tr, x_tr, y_tr, held_out=False)
    return TaskData(x_tr, y_tr, prepare(np.concatenate(xs_va)), y_va, held_out=True)
