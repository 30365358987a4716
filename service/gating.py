"""Gating a learned version on held-out rows: score it against the active version, decide.

Every ``holdout_every``-th example a client teaches is held out (``split = 'val'``): no version
trains on it. A worker that learns a new head scores it and the active head on those rows,
overall, per category and on the *old* categories (those the active head knew), and the
promotion policy decides: ``promoted`` (it goes live), ``held`` (``auto``: the old categories
lost too much, or a new category's held-out rows are mostly answered as one old category, or
beat it only by a near-tie: the same object under two names) or ``candidate`` (``manual``: an
admin decides). Pure functions: the worker reads the rows and writes the decision
(service/worker.py).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from models.den import DenHead

Policy = Literal["auto", "manual"]


@dataclass(frozen=True)
class GatePolicy:
    policy: Policy
    max_old_drop: float  # points
    min_lost_rows: int


#: A held-out row of a new category whose runner-up old category scores at least this share of
#: its top answer counts as confused with it: the head can barely tell the two apart.
NEAR_TIE = 0.5


def _answers(
    head: DenHead, rows: Mapping[str, np.ndarray], rename: Mapping[str, str | None]
) -> tuple[dict[str, list[str | None]], dict[str, list[tuple[str | None, float]]]]:
    """The head's top-1 labels for every category's rows, under today's names (``rename``: old
    -> new name, None for a category since forgotten), and each row's runner-up with its
    probability as a share of the top one's. One forward pass over all rows: one per category
    made the gate's cost grow with the square of the categories (issue 13)."""
    labels: dict[str, list[str | None]] = {c: [] for c in rows}
    runners: dict[str, list[tuple[str | None, float]]] = {c: [] for c in rows}
    names = [c for c, x in rows.items() if len(x)]
    if not names:
        return labels, runners
    probs = head.predict(np.concatenate([rows[c] for c in names]))
    order = _top_two(probs)
    cats = head.categories
    at = 0
    for c in names:
        for i in range(at, at + len(rows[c])):
            top = order[i, 0]
            labels[c].append(rename.get(cats[top], cats[top]))
            if order.shape[1] > 1:
                second = order[i, 1]
                share = float(probs[i, second] / max(probs[i, top], 1e-12))
                runners[c].append((rename.get(cats[second], cats[second]), share))
        at += len(rows[c])
    return labels, runners


def _top_two(probs: np.ndarray) -> np.ndarray:
    """Column indices of each row's largest and second-largest value (one column when there is
    one), without sorting whole rows: a full argsort of 2,000 held-out rows over 1,000
    categories was most of the gate's time (issue 13)."""
    if probs.shape[1] < 3:
        return np.argsort(-probs, axis=1, kind="stable")[:, :2]
    two = np.argpartition(-probs, 1, axis=1)[:, :2]
    picked = np.take_along_axis(probs, two, axis=1)
    swap = picked[:, 1] > picked[:, 0]
    two[swap] = two[swap][:, ::-1]
    return two


def _score(
    predictions: Mapping[str, list[str | None]], old: set[str], version: int | None
) -> dict[str, Any]:
    per: dict[str, dict[str, float | int]] = {}
    right = total = old_right = old_total = 0
    for name, labels in predictions.items():
        hits = sum(label == name for label in labels)
        per[name] = {"n": len(labels), "accuracy": hits / len(labels)}
        right, total = right + hits, total + len(labels)
        if name in old:
            old_right, old_total = old_right + hits, old_total + len(labels)
    return {
        "version": version,
        "accuracy": right / total if total else None,
        "old_accuracy": old_right / old_total if old_total else None,
        "per_category": per,
    }


def evaluate(
    candidate: DenHead,
    active: DenHead | None,
    held_out: Mapping[str, np.ndarray],
    *,
    active_version: int | None,
    policy: GatePolicy,
    rename: Mapping[str, str | None] | None = None,
) -> dict[str, Any]:
    """Held-out scores of ``candidate`` and ``active`` (the ``Evaluation`` schema).

    Only rows of categories the candidate knows are scored. The old categories are those of
    ``active`` (under today's names) the candidate still has; ``lost_rows`` counts old rows the
    active head got right and the candidate gets wrong, net of the reverse.
    """
    rename = rename or {}
    rows = {c: held_out[c] for c in candidate.categories if c in held_out and len(held_out[c])}
    cand, runner_up = _answers(candidate, rows, {})
    old: set[str] = set()
    act: dict[str, list[str | None]] = {}
    if active is not None:
        today = (rename.get(c, c) for c in active.categories)
        old = {c for c in today if c is not None} & set(candidate.categories)
        act, _ = _answers(active, rows, rename)
    out: dict[str, Any] = {
        "held_out_rows": sum(len(x) for x in rows.values()),
        "candidate": _score(cand, old, None),
        "active": _score(act, old, active_version) if active is not None else None,
        "old_drop_points": None,
        "lost_rows": None,
        "categories_without_held_out": sorted(c for c in candidate.categories if c not in rows),
        "policy": policy.policy,
        "max_old_drop_points": policy.max_old_drop,
    }
    confusions = []
    for name in sorted(set(rows) - old) if active is not None else ():
        # Answered as an old category, or answered right by a hair over one (a near-tie).
        answered = [
            label if label in old else second
            for label, (second, share) in zip(
                cand[name], runner_up[name] or [(None, 0.0)] * len(cand[name]), strict=True
            )
            if label in old or (second in old and share >= NEAR_TIE)
        ]
        if answered:
            top = max(set(answered), key=answered.count)
            confusions.append(
                {
                    "category": name,
                    "answered_as": top,
                    "rows": answered.count(top),
                    "of": len(cand[name]),
                }
            )
    out["confusions"] = confusions
    if active is not None:
        a_old, c_old = out["active"]["old_accuracy"], out["candidate"]["old_accuracy"]
        if a_old is not None and c_old is not None:
            out["old_drop_points"] = round(100.0 * (a_old - c_old), 3)
            lost = sum(
                (a == c) and (b != c)
                for c in old & set(rows)
                for a, b in zip(act[c], cand[c], strict=True)
            )
            won = sum(
                (a != c) and (b == c)
                for c in old & set(rows)
                for a, b in zip(act[c], cand[c], strict=True)
            )
            out["lost_rows"] = int(lost - won)
    return out


def decide(
    evaluation: Mapping[str, Any], policy: GatePolicy, *, first: bool, admin_change: bool
) -> tuple[str, str]:
    """(decision, reason) for a learned version."""
    if first:
        return "promoted", "the first version: there is no active version to compare it with"
    if admin_change:
        return "promoted", "applies changes an admin asked for: not gated"
    drop, lost = evaluation.get("old_drop_points"), evaluation.get("lost_rows")
    if policy.policy == "manual":
        return "candidate", "manual promotion policy: waiting for an admin to activate it"
    if drop is None:
        return "promoted", (
            "not gated: no held-out rows of the old categories yet (every "
            "holdout_every-th example of a category is held out)"
        )
    for c in evaluation.get("confusions", []):
        if c["rows"] >= policy.min_lost_rows and 2 * c["rows"] >= c["of"]:
            return "held", (
                f"held: {c['rows']} of the {c['of']} held-out rows of the new category "
                f"{c['category']!r} are answered as the old category {c['answered_as']!r}: one "
                "object under two names, or views taught under the wrong label? Merge or "
                "forget one of them, or activate this version if it is right"
            )
    before = 100.0 * evaluation["active"]["old_accuracy"]
    after = 100.0 * evaluation["candidate"]["old_accuracy"]
    if drop > policy.max_old_drop and lost is not None and lost >= policy.min_lost_rows:
        worst = _worst(evaluation)
        return "held", (
            f"held: the old categories' held-out accuracy fell {drop:.1f} points "
            f"({before:.1f} -> {after:.1f} %, {lost} rows lost), more than the allowed "
            f"{policy.max_old_drop:g}; worst: {worst}. Forget or fix what was taught, or "
            "activate this version if it is right"
        )
    return "promoted", (
        f"old categories' held-out accuracy {before:.1f} -> {after:.1f} % "
        f"(drop {drop:.1f} points, allowed {policy.max_old_drop:g})"
    )


def _worst(evaluation: Mapping[str, Any]) -> str:
    cand = evaluation["candidate"]["per_category"]
    act = evaluation["active"]["per_category"]
    drops = sorted(
        ((act[c]["accuracy"] - cand[c]["accuracy"], c) for c in cand if c in act), reverse=True
    )
    shown = [
        f"{c!r} {100 * act[c]['accuracy']:.0f} -> {100 * cand[c]['accuracy']:.0f} %"
        for d, c in drops[:3]
        if d > 0
    ]
    return ", ".join(shown) or "none in particular"
