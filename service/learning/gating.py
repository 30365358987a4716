"""Gating a learned version: what the active version made of the new examples, and held-out
rows scored against it; then the decision.

Two kinds of evidence, both read by the ``auto`` policy:

* **Before learning** (:func:`look_alikes`): the active version answers the task's new examples
  as recognize would (its head's label and confidence, its novelty model's known / unknown).
  When most of a category's new examples are answered as one *other* category, known (by a
  margin) and confidently, the views most likely show that category under the wrong label: a
  new category that is an old one under a second name, or examples moved from one category to
  another. This evidence exists from the first triplet, which the held-out rows do not.
* **Held-out rows** (:func:`evaluate`): every ``holdout_every``-th example a client teaches is
  held out (``split = 'val'``): no version trains on it. The new head and the active head are
  scored on those rows, overall, per category and on the *old* categories (those the active
  head knew); the old categories may not lose too much, and a new category's held-out rows may
  not be mostly answered as one old category (or beat it only by a near-tie). A category with
  fewer than ``holdout_every`` examples has no held-out row, so this evidence needs larger
  teaches.

:func:`decide` turns them into ``promoted`` (it goes live), ``held`` (``auto``) or
``candidate`` (``manual``: an admin decides), with a reason that says which rule decided and
what a person can do. Pure functions: the worker reads the rows and writes the decision
(service/learning/worker.py). ``den3d bench gate`` measures the rules (docs/gate.md).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from models.den import DenHead
from models.novelty import NoveltyModel

if TYPE_CHECKING:
    from service.settings import Settings

Policy = Literal["auto", "manual"]


@dataclass(frozen=True)
class GatePolicy:
    """The promotion settings (``DEN3D_PROMOTION_*``, service/settings.py) the gate reads."""

    policy: Policy
    max_old_drop: float  # points
    min_lost_rows: int
    #: A category is held when more than this share of its new examples look like one other
    #: category (see :func:`look_alikes`).
    lookalike_share: float = 0.5
    #: ... each answered with at least this top probability by the active head,
    lookalike_min_confidence: float = 0.0
    #: ... and with a novelty score at most this multiple of the novelty threshold (1: known,
    #: as recognize answers it).
    lookalike_max_novelty: float = 1.0
    #: "known" for an active version without a novelty model: the recognize path's rule.
    rejection_threshold: float = 0.5

    @classmethod
    def from_settings(cls, s: Settings) -> GatePolicy:
        """The policy the ``DEN3D_PROMOTION_*`` settings (and the rejection threshold) say."""
        return cls(
            s.promotion_policy,
            s.promotion_max_old_drop,
            s.promotion_min_lost_rows,
            lookalike_share=s.promotion_lookalike_share,
            lookalike_min_confidence=s.promotion_lookalike_min_confidence,
            lookalike_max_novelty=s.promotion_lookalike_max_novelty,
            rejection_threshold=s.rejection_threshold,
        )


#: A held-out row of a new category whose runner-up old category scores at least this share of
#: its top answer counts as confused with it: the head can barely tell the two apart.
NEAR_TIE = 0.5


@dataclass(frozen=True)
class Recognized:
    """What the active version answers for one category's new examples (one entry per row):
    its head's label and confidence, the novelty score as a share of the novelty threshold
    (above 1: unknown; None without a novelty model) and whether the row is also known as the
    category it was taught as (False for a category the active version does not know)."""

    category: str
    new: bool  # the active version does not know the category
    labels: list[str]
    confidence: np.ndarray
    novelty_share: np.ndarray | None
    known_as_taught: np.ndarray


def recognize_new(
    active: DenHead, novelty: NoveltyModel | None, new_rows: Mapping[str, np.ndarray]
) -> list[Recognized]:
    """The active version's answers for each category's new examples, before learning them, as
    recognize gives them (one forward pass and one novelty scoring for all rows).

    ``new_rows``: category (as taught) -> feature rows no version has learned. A row of a
    category the active version knows is *known as taught* when its novelty score against that
    category's banked examples alone is within the threshold (without a novelty model, or one
    lacking the category: the head gives it at least a near-tie share of its top answer).
    """
    names = [c for c, x in new_rows.items() if len(x)]
    if not names or not active.is_trained:
        return []
    x = np.concatenate([np.asarray(new_rows[c], dtype=np.float32) for c in names])
    probs = active.predict(x)
    best = probs.argmax(axis=1)
    confidence = probs[np.arange(len(x)), best]
    share = None
    if novelty is not None:
        share = novelty.score(x) / max(float(novelty.threshold), 1e-12)
    cats = active.categories
    index = {c: i for i, c in enumerate(cats)}
    out = []
    at = 0
    for name in names:
        part = slice(at, at + len(new_rows[name]))
        at = part.stop
        own = index.get(name)
        taught = np.zeros(part.stop - part.start, dtype=bool)
        if own is not None:
            ratio = probs[part][:, own] / np.maximum(confidence[part], 1e-12)
            taught = _known_as(novelty, x[part], name, ratio)
        out.append(
            Recognized(
                category=name,
                new=own is None,
                labels=[cats[b] for b in best[part].tolist()],
                confidence=confidence[part],
                novelty_share=share[part] if share is not None else None,
                known_as_taught=taught,
            )
        )
    return out


def look_alikes(recognized: Sequence[Recognized], policy: GatePolicy) -> list[dict[str, Any]]:
    """The categories whose new examples look like another category to the active version.

    A row *looks like* X (another category than the one it was taught as) when the active head
    answers X with at least ``lookalike_min_confidence``, its novelty score is at most
    ``lookalike_max_novelty`` times the novelty threshold (1: known, as recognize answers it;
    a little above 1 also counts the few views of a known object recognize calls unknown), and
    it is not also known as the category it was taught as (a plausible correction of a view
    the two share). One entry per category with such rows: ``{category, looks_like, rows,
    known, of, new, held}``: ``rows`` of its ``of`` new examples look like ``looks_like`` (the
    most common such X), ``known`` of them within the novelty threshold; ``held`` when
    ``rows`` is more than ``lookalike_share`` of ``of``.
    """
    out: list[dict[str, Any]] = []
    for r in recognized:
        if r.novelty_share is not None:
            near = r.novelty_share <= policy.lookalike_max_novelty
            known = r.novelty_share <= 1.0
        else:
            near = known = r.confidence >= policy.rejection_threshold
        like = near & (r.confidence >= policy.lookalike_min_confidence) & ~r.known_as_taught
        answered = [
            (label, bool(k))
            for label, ok, k in zip(r.labels, like.tolist(), known.tolist(), strict=True)
            if ok and label != r.category
        ]
        if not answered:
            continue
        labels = [label for label, _ in answered]
        top = max(sorted(set(labels)), key=labels.count)
        rows = labels.count(top)
        out.append(
            {
                "category": r.category,
                "looks_like": top,
                "rows": rows,
                "known": sum(k for label, k in answered if label == top),
                "of": len(r.labels),
                "new": r.new,
                "held": rows > policy.lookalike_share * len(r.labels),
            }
        )
    return out


def _known_as(
    novelty: NoveltyModel | None, rows: np.ndarray, category: str, share: np.ndarray
) -> np.ndarray:
    """Which ``rows`` the active version also knows as ``category``: the novelty model's score
    against that category alone is within its threshold (without a novelty model, or one that
    lacks the category: the head gives it at least a near-tie ``share`` of its top answer)."""
    if novelty is None or category not in novelty.categories:
        return np.asarray(share >= NEAR_TIE)
    index = novelty.categories.index(category)
    unit = rows / np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), 1e-12)
    if novelty.kind == "knn":
        bank = novelty.bank[novelty.bank_labels == index]
        if not len(bank):
            return np.zeros(len(rows), dtype=bool)
        nearest = (unit @ bank.T.astype(np.float32)).max(axis=1)
    else:
        nearest = unit @ novelty.means[index]
    return np.asarray(1.0 - nearest <= novelty.threshold)


def _answers(
    head: DenHead, rows: Mapping[str, np.ndarray], rename: Mapping[str, str | None]
) -> tuple[dict[str, list[str | None]], dict[str, list[tuple[str | None, float]]]]:
    """The head's top-1 labels for every category's rows, under today's names (``rename``: old
    -> new name, None for a category since forgotten), and each row's runner-up with its
    probability as a share of the top one's. One forward pass over all rows: one per category
    made the gate's cost grow with the square of the categories."""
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
    categories was most of the gate's time."""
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
    recognized: Sequence[Recognized] = (),
) -> dict[str, Any]:
    """Held-out scores of ``candidate`` and ``active`` (the ``Evaluation`` schema), and the
    ``look_alikes`` of what the active version answered for the new examples (``recognized``,
    from :func:`recognize_new` before learning).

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
        "look_alikes": look_alikes(recognized, policy),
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
    """(decision, reason) for a learned version. The reason names the rule that decided, with
    its numbers, and what a person can do; a version promoted although some evidence pointed
    the other way says why that evidence was not enough."""
    if first:
        return "promoted", "the first version: there is no active version to compare it with"
    if admin_change:
        return "promoted", "applies changes an admin asked for: not gated"
    if policy.policy == "manual":
        notes = [_look_alike_reason(c) for c in evaluation.get("look_alikes", []) if c["held"]]
        return "candidate", "; ".join(
            ["manual promotion policy: waiting for an admin to activate it", *notes]
        )
    for c in evaluation.get("look_alikes", []):
        if c["held"]:
            return "held", f"held: {_look_alike_reason(c)}"
    drop, lost = evaluation.get("old_drop_points"), evaluation.get("lost_rows")
    notes = _weak_evidence(evaluation, policy)
    if drop is None:
        return "promoted", _joined(
            "promoted: no held-out rows of the old categories to compare on yet (every "
            "holdout_every-th example of a category is held out), and the active version did "
            "not recognise the new examples as another category",
            notes,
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
    if drop > policy.max_old_drop:
        rows = "row" if lost == 1 else "rows"
        return "promoted", _joined(
            f"promoted although the old categories' held-out accuracy fell {drop:.1f} points "
            f"({before:.1f} -> {after:.1f} %, more than the allowed {policy.max_old_drop:g}): "
            f"only {lost} {rows} lost net, fewer than the {policy.min_lost_rows} a hold needs "
            "(DEN3D_PROMOTION_MIN_LOST_ROWS; one row of a small held-out set is noise)",
            notes,
        )
    return "promoted", _joined(
        f"promoted: old categories' held-out accuracy {before:.1f} -> {after:.1f} % "
        f"(drop {drop:.1f} points, allowed {policy.max_old_drop:g})",
        notes,
    )


def _look_alike_reason(c: Mapping[str, Any]) -> str:
    """What a held look-alike says, and the two ways out of it."""
    one = c["of"] == 1
    views, look, them = (
        ("this view", "looks", "it") if one else (f"these {c['of']} views", "look", "them")
    )
    name, like = str(c["category"]), str(c["looks_like"])
    known = c.get("known", c["rows"])
    seen = f"{c['rows']}/{c['of']}, " + ("known" if known == c["rows"] else f"{known} known")
    if c["new"]:
        return (
            f"{views} taught as the new category {name!r} {look} like {like!r} to the active "
            f"version ({seen}): the same object under a second name? Forget {name!r} and teach "
            f"{them} under {like!r}, or activate this version to keep both"
        )
    examples = "this example" if one else "these examples"
    return (
        f"{views} taught as {name!r} {look} like {like!r} to the active version ({seen}): "
        f"views of {like!r} under the wrong label? Forget {examples} of {name!r} (or teach "
        f"{them} under {like!r}), or activate this version to learn {them} as taught"
    )


def _weak_evidence(evaluation: Mapping[str, Any], policy: GatePolicy) -> list[str]:
    """Look-alikes and confusions too few to hold, said so the reason matches the evaluation."""
    notes = [
        f"{c['rows']} of {c['of']} new views of {str(c['category'])!r} look like "
        f"{str(c['looks_like'])!r} (a hold needs more than {policy.lookalike_share:.0%})"
        for c in evaluation.get("look_alikes", [])
        if not c["held"]
    ]
    notes += [
        f"{c['rows']} of the {c['of']} held-out rows of {c['category']!r} are answered as "
        f"{c['answered_as']!r} (a hold needs at least {policy.min_lost_rows} and half of them)"
        for c in evaluation.get("confusions", [])
    ]
    return notes


def _joined(reason: str, notes: Sequence[str]) -> str:
    return "; ".join([reason, *notes])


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
