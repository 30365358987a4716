"""A task's data: the examples checked, the stored examples replayed (Algorithm 1), and each
category's rows split into training rows and a held-out validation share (never test data)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from models.den.params import DenHyperParams, validate_category_name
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


def split_task(
    categories: Sequence[str],
    new: Mapping[str, np.ndarray],
    replay: Mapping[str, np.ndarray],
    val_fraction: float,
    prepare: Callable[[np.ndarray], torch.Tensor],
    gen: torch.Generator,
) -> TaskData:
    """Per category, hold out ``val_fraction`` (at least one row when it has >= 3).

    Labels are the categories' indices; ``prepare`` turns feature rows into the head's input."""
    xs_tr: list[np.ndarray] = []
    ys_tr: list[np.ndarray] = []
    xs_va: list[np.ndarray] = []
    ys_va: list[np.ndarray] = []
    for label, name in enumerate(categories):
        parts = [a for a in (replay.get(name), new.get(name)) if a is not None]
        if not parts:
            continue
        rows = np.concatenate(parts, axis=0)
        n = len(rows)
        n_val = 0 if val_fraction == 0 or n < 3 else max(1, round(n * val_fraction))
        perm = torch.randperm(n, generator=gen).numpy()
        xs_va.append(rows[perm[:n_val]])
        ys_va.append(np.full(n_val, label))
        xs_tr.append(rows[perm[n_val:]])
        ys_tr.append(np.full(n - n_val, label))
    x_tr = prepare(np.concatenate(xs_tr))
    y_tr = torch.as_tensor(np.concatenate(ys_tr), dtype=torch.long)
    y_va = torch.as_tensor(np.concatenate(ys_va), dtype=torch.long)
    if len(y_va) == 0:
        # Too few examples to hold any out: decide on the training data and say so.
        return TaskData(x_tr, y_tr, x_tr, y_tr, held_out=False)
    return TaskData(x_tr, y_tr, prepare(np.concatenate(xs_va)), y_va, held_out=True)
