"""``den3d bench gate``: does the promotion gate hold mislabelled teaches and promote new ones?

Offline, on cached backbone features (models/evaluation/features.py; the service's backbone and
view fusion), with the service's DEN head and novelty model. A **world** is an active version
as a robot builds one: ``--base`` categories taught ``--base-triplets`` triplets each (every
``DEN3D_HOLDOUT_EVERY``-th held out, as the service does), its head learned and its novelty
model fitted with the service's settings. Then one teach of 1, 3 or 8 triplets (``--sizes``)
is gated as the worker gates it (service/learning/gating.py: what the active version answers for the
new examples before learning them, then the candidate learned on them and scored on the
held-out rows). These kinds of teach per world and size, ``--teaches`` of each:

* **mislabelled, new name**: views of a base category's object taught under a new name (the
  duck taught as "toy");
* **mislabelled, moved**: the same views taught under another base category (duck views taught
  as "cat": examples moved from one category to another);
* **new category**: a category the world does not know, drawn at random;
* **look-alike new category**: the categories the world does not know that are nearest to one
  it knows (cosine of class means of the taught features): different objects that look alike;
* **correction** (reported apart): views of a known category the active version answers as
  another one, taught as what they are: a genuine move between categories, which should go
  live.

A mislabelled teach should be held, a new category promoted. The views of a mislabelled teach
are of objects the world was taught, not the taught views themselves: COIL-100's test angles
(60-115 degrees after each third, never taught); for the synthetic families, the taught
instances observed again (another point sample, cut and pose, ``views_per_instance=2``). The
synthetic families' other instances of a known family are a third case, measured but not
judged (**another instance**, a new name for more mugs: a person decides whether that is a new
category).

Thresholds (``DEN3D_PROMOTION_LOOKALIKE_MIN_CONFIDENCE`` and ``..._MAX_NOVELTY``) are chosen on
the **dev** part of each dataset (COIL-100 objects 1-50, the synthetic families of even index
in models/evaluation/synthetic.py ``FAMILIES``) over a grid: per dataset (and over both) the
point with the largest smallest margin to the targets (>= 95 % of mislabelled teaches held,
<= 5 % of new categories held) over every size. The settings' defaults are COIL-100's point:
real photographs of taught objects seen again are what the service is for, and on the
synthetic families no grid point holds more than about 90 % of the mislabelled teaches, so a
compromise over both would only give that case away. The rates are reported on the disjoint
**report** part (COIL-100 objects 51-100, the families of odd index) for every chosen point.
Runs in a few minutes of CPU on 2 cores once features are cached (the first run embeds
COIL-100 and 2,400 synthetic triplets, about a minute more).

    den3d bench gate --data-dir ../shared/datasets/coil-100 --out docs/bench/gate.json
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import shlex
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from tooling.bench.common import print_table, write_json

MISLABELLED = ("mislabelled, new name", "mislabelled, moved")
GENUINE = ("new category", "look-alike new category")
UNJUDGED = ("another instance",)
#: Views of a known category the active version answered as another, taught as what they are.
CORRECTION = "correction"
TARGET_HELD_MISLABELLED = 0.95
TARGET_HELD_GENUINE = 0.05
NOVELTY_GRID = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5)
CONFIDENCE_GRID = (0.0, 0.3, 0.5, 0.7, 0.9)
#: The dataset whose dev part chooses the settings' thresholds (see :func:`run`).
REFERENCE = "coil-100"


@dataclass(frozen=True)
class Part:
    """One dataset's categories on one side of the dev / report split.

    ``taught[c]``: the rows a world teaches of ``c`` (in order; every ``holdout_every``-th is
    held out); ``again[c]``: other views of the same objects (a mislabelled teach's);
    ``fresh[c]``: views of ``c`` a new-category teach uses; ``instances[c]``: other instances
    of the family (synthetic only)."""

    dataset: str
    side: str
    taught: dict[str, np.ndarray]
    again: dict[str, np.ndarray]
    fresh: dict[str, np.ndarray]
    instances: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def categories(self) -> list[str]:
        return sorted(self.taught)


@dataclass
class Teach:
    """One gated teach: its kind and size, the active version's answers before learning, and
    (when learned) the gate's decision."""

    dataset: str
    side: str
    kind: str
    size: int
    recognized: list[Any]
    evaluation: dict[str, Any] | None = None  # held-out scores of the learned candidate


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--data-dir",
        type=Path,
        default=Path("../shared/datasets/coil-100"),
        help="COIL-100 photographs (obj{N}__{A}.png); without them only the synthetic families",
    )
    p.add_argument("--sizes", default="1,3,8", help="triplets per teach (comma-separated)")
    p.add_argument("--worlds", type=int, default=6, help="active versions per dataset and part")
    p.add_argument("--teaches", type=int, default=4, help="teaches of each kind per world, size")
    p.add_argument("--base", type=int, default=10, help="categories the active version knows")
    p.add_argument("--base-triplets", type=int, default=10, help="triplets each was taught")
    p.add_argument("--seed", type=int, default=0, help="seed of the worlds and teaches drawn")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (1: a small head's steps are fastest on one, and the machine's "
        "other core stays free)",
    )
    p.add_argument("--cache-dir", type=Path, default=None, help="feature cache (default: ~)")
    p.add_argument(
        "--no-learn",
        action="store_true",
        help="gate on the before-learning evidence only (no candidate heads; seconds)",
    )
    p.add_argument("--out", default="docs/bench/gate.json", help="results JSON ('' for none)")


def run(args: argparse.Namespace) -> int:
    import torch

    from service.settings import Settings

    torch.set_num_threads(max(1, args.threads))
    sizes = _sizes(args.sizes)
    settings = Settings(database_url="sqlite://")
    load_before = list(os.getloadavg())
    t0, cpu0 = time.perf_counter(), time.process_time()
    parts = load_parts(args.data_dir, settings, args.cache_dir)
    print(f"features ready in {time.perf_counter() - t0:.1f} s", flush=True)
    config = WorldConfig(
        base=args.base,
        base_triplets=args.base_triplets,
        teaches=args.teaches,
        sizes=tuple(sizes),
        worlds=args.worlds,
        seed=args.seed,
    )
    dev = [t for p in parts if p.side == "dev" for t in gate_part(p, settings, config, False)]
    grid = sweep(dev, settings)
    per_dataset = {d: choose(grid, dataset=d) for d in sorted({t.dataset for t in dev})}
    both = choose(grid)
    chosen = _print_chosen(per_dataset, both)
    learn = not args.no_learn
    policies = _policies(settings, chosen, both, per_dataset)
    # The candidates do not depend on the look-alike thresholds: learned once (where some
    # policy needs them), decided per policy.
    held_out = [
        t
        for p in parts
        if p.side == "report"
        for t in gate_part(p, settings, config, learn, list(policies.values()))
    ]
    report = _report(held_out, policies, learn)
    result = {
        "command": _command(args),
        "machine": _machine(load_before),
        "seconds": round(time.perf_counter() - t0, 1),
        # This process's CPU seconds: the wall time depends on what else the machine runs.
        "cpu_seconds": round(time.process_time() - cpu0, 1),
        "protocol": _protocol(config, settings, parts, learn),
        "targets": {"mislabelled_held": TARGET_HELD_MISLABELLED, "new_held": TARGET_HELD_GENUINE},
        "chosen": chosen,
        "chosen_on": REFERENCE if REFERENCE in per_dataset else "every dataset",
        "chosen_on_every_dataset": both,
        "chosen_per_dataset": per_dataset,
        "report": report,
        "dev_grid": grid,
    }
    print(f"{result['seconds']:.0f} s in all ({result['cpu_seconds']:.0f} s of CPU)")
    write_json(args.out or None, result)
    return 0


def _sizes(value: object) -> list[int]:
    """``--sizes``: positive integers, comma-separated."""
    sizes = [int(s) for s in str(value).split(",") if s.strip()]
    if not sizes or min(sizes) < 1:
        raise SystemExit("--sizes wants positive integers, e.g. 1,3,8")
    return sizes


def _print_chosen(
    per_dataset: Mapping[str, dict[str, Any]], both: dict[str, Any]
) -> dict[str, Any]:
    """The thresholds the settings take (:data:`REFERENCE`'s dev point when it was measured,
    else the point over every dataset), printed."""
    # Real photographs of the objects a robot was taught, seen again, are the case the service
    # is for; on the synthetic families no grid point holds more than about 90 % of the
    # mislabelled teaches (docs/gate.md), so a compromise over both only gives that case away.
    chosen = per_dataset.get(REFERENCE, both)
    print(
        f"chosen on the dev part of {REFERENCE if REFERENCE in per_dataset else 'every dataset'}: "
        f"min confidence {chosen['min_confidence']}, max novelty {chosen['max_novelty']} "
        f"(smallest margin to the targets {chosen['margin']:+.3f})",
        flush=True,
    )
    return chosen


def _policies(
    settings: Any,
    chosen: Mapping[str, Any],
    both: Mapping[str, Any],
    per_dataset: Mapping[str, Mapping[str, Any]],
) -> dict[str, Any]:
    """The policies reported, by name: the chosen one, the settings' defaults (when they
    differ), and the points chosen over every dataset and on each one."""
    policies = {"chosen": chosen_policy(settings, chosen)}
    if default_policy(settings) != policies["chosen"]:
        policies["defaults"] = default_policy(settings)
    policies["chosen on every dataset"] = chosen_policy(settings, both)
    for name, point in per_dataset.items():
        policies[f"chosen on {name}"] = chosen_policy(settings, point)
    return policies


def _report(teaches: Sequence[Teach], policies: Mapping[str, Any], learn: bool) -> dict[str, Any]:
    """Each policy's thresholds, rates and reasons on the report part's ``teaches``, its rates
    printed."""
    report: dict[str, Any] = {}
    for name, policy in policies.items():
        report[name] = {
            "thresholds": _policy_json(policy),
            "rates": rates(teaches, policy, learned=learn),
            "rates_before_learning": rates(teaches, policy, learned=False),
            "reasons": _examples(teaches, policy) if learn else {},
        }
        _print_rates(name, report[name]["rates"])
    return report


def _machine(load_before: list[float]) -> dict[str, Any]:
    return {
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "load_average_before": load_before,
        "load_average_after": list(os.getloadavg()),
    }


def _protocol(
    config: WorldConfig, settings: Any, parts: Sequence[Part], learn: bool
) -> dict[str, Any]:
    return {
        "worlds": config.worlds,
        "base_categories": config.base,
        "base_triplets": config.base_triplets,
        "teaches_per_kind": config.teaches,
        "sizes": list(config.sizes),
        "holdout_every": settings.holdout_every,
        "dev": {p.dataset: p.categories for p in parts if p.side == "dev"},
        "report": {p.dataset: p.categories for p in parts if p.side == "report"},
        "learned_candidates": learn,
    }


# ----------------------------------------------------------------------------- data


def load_parts(data_dir: Path | None, settings: Any, cache_dir: Path | None) -> list[Part]:
    """The dev and report parts of COIL-100 (when ``data_dir`` holds it) and of the synthetic
    families, from cached features of the service's backbone and view fusion."""
    from models.evaluation.datasets import load_coil
    from models.evaluation.features import dataset_features
    from models.evaluation.synthetic import FAMILIES, synthetic_dataset
    from service.bootstrap import build_backbone

    backbone = build_backbone(settings)
    parts: list[Part] = []
    if data_dir is not None and (Path(data_dir) / "obj1__0.png").exists():
        fs = dataset_features(
            load_coil(data_dir, "coil-100"),
            backbone,
            settings.view_fusion,
            cache_dir=cache_dir,
            progress=False,
        )
        train, test = fs.by_category("train"), fs.by_category("test")
        names = sorted(train)
        for side, chosen in (("dev", names[:50]), ("report", names[50:])):
            parts.append(
                Part(
                    "coil-100",
                    side,
                    taught={c: train[c] for c in chosen},
                    again={c: test[c] for c in chosen},
                    fresh={c: test[c] for c in chosen},
                )
            )
    else:
        print(f"COIL-100 not found in {data_dir}: the synthetic families only", flush=True)
    ds = synthetic_dataset(40, 30, views_per_instance=2)
    fs = dataset_features(ds, backbone, settings.view_fusion, cache_dir=cache_dir, progress=False)
    # Rows are instance-major, view-minor: view 0 of each instance is taught, view 1 is the
    # same instance observed again.
    train, test = fs.by_category("train"), fs.by_category("test")
    order = list(FAMILIES)
    for side, parity in (("dev", 0), ("report", 1)):
        chosen = [c for c in sorted(train) if order.index(c) % 2 == parity]
        parts.append(
            Part(
                "synthetic40",
                side,
                taught={c: train[c][0::2] for c in chosen},
                again={c: train[c][1::2] for c in chosen},
                fresh={c: test[c][0::2] for c in chosen},
                instances={c: test[c][0::2] for c in chosen},
            )
        )
    return parts


# ----------------------------------------------------------------------------- worlds


@dataclass(frozen=True)
class WorldConfig:
    base: int
    base_triplets: int
    teaches: int
    sizes: tuple[int, ...]
    worlds: int
    seed: int


def _split(rows: np.ndarray, holdout_every: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) rows as the service splits a category's examples: every
    ``holdout_every``-th (the 5th, 10th, ...) is held out."""
    if holdout_every <= 0:
        return rows, rows[:0]
    held = np.zeros(len(rows), dtype=bool)
    held[holdout_every - 1 :: holdout_every] = True
    return rows[~held], rows[held]


def _unit(x: np.ndarray) -> np.ndarray:
    return np.asarray(x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12))


def gate_part(
    part: Part,
    settings: Any,
    config: WorldConfig,
    learn: bool,
    policies: Sequence[Any] = (),
) -> Iterator[Teach]:
    """Every teach of every world of ``part``, gated under ``settings``. With ``learn``, a
    teach's candidate is learned and scored on the held-out rows, unless every one of
    ``policies`` holds it before learning already (the candidate cannot change that)."""
    from models.den import DenHead
    from models.novelty import NoveltyModel, NoveltyParams
    from models.rehearsal import InMemoryRehearsal
    from service.learning.gating import evaluate, recognize_new
    from service.learning.worker import hyper_parameters

    policy = default_policy(settings)
    params = NoveltyParams(
        kind=settings.novelty_kind,
        target_rate=settings.novelty_target_rate,
        bank_per_category=settings.novelty_bank_per_category,
        calibration=settings.novelty_calibration,
    )
    salt = sum(map(ord, part.dataset + part.side))
    for world in range(config.worlds):
        rng = np.random.default_rng([config.seed, salt, world])
        cats = part.categories
        chosen = rng.choice(cats, size=min(config.base, len(cats) - 2), replace=False)
        base = sorted(str(c) for c in chosen)
        rest = [c for c in cats if c not in base]
        taught = {c: part.taught[c][: config.base_triplets] for c in base}
        split = {c: _split(x, settings.holdout_every) for c, x in taught.items()}
        train = {c: s[0] for c, s in split.items()}
        held = {c: s[1] for c, s in split.items() if len(s[1])}
        dim = next(iter(train.values())).shape[1]
        active = DenHead(dim, hyper_parameters(settings), backbone_identity="bench-gate")
        active.learn(train, None, seed=settings.learn_seed)
        novelty = NoveltyModel.fit(train, params)
        means = {c: _unit(_unit(part.taught[c]).mean(axis=0)) for c in cats}
        nearest = sorted(rest, key=lambda z: -max(float(means[z] @ means[b]) for b in base))
        # Views of a known category the active version answers as another: what a person
        # corrects (a genuine move, which the gate should let through).
        misanswered = {}
        for y in base:
            views = np.concatenate(
                [part.again[y], *([part.instances[y]] if part.instances else [])]
            )
            answers = np.asarray(active.categories)[active.predict(views).argmax(axis=1)]
            misanswered[y] = views[answers != y]
        for size in config.sizes:
            for kind, name, rows in _teaches(
                part, rng, base, rest, nearest, size, config, misanswered
            ):
                new = name not in base
                t_rows, v_rows = _split(rows, settings.holdout_every)
                # The worker's evidence: pending training rows, and a new category's held-out
                # rows (every row of a new category is new to the active version).
                seen = rows if new else t_rows
                recognized = recognize_new(active, novelty, {name: seen})
                teach = Teach(part.dataset, part.side, kind, size, recognized)
                needed = not policies or not all(held_before_learning(teach, p) for p in policies)
                if learn and needed and len(t_rows):
                    candidate = active.clone()
                    candidate.learn(
                        {name: t_rows}, InMemoryRehearsal(train), seed=settings.learn_seed + 1
                    )
                    rows_held = dict(held)
                    if len(v_rows):
                        rows_held[name] = (
                            np.concatenate([held[name], v_rows]) if name in held else v_rows
                        )
                    teach.evaluation = evaluate(
                        candidate, active, rows_held, active_version=1, policy=policy
                    )
                yield teach


def _teaches(
    part: Part,
    rng: np.random.Generator,
    base: Sequence[str],
    rest: Sequence[str],
    nearest: Sequence[str],
    size: int,
    config: WorldConfig,
    misanswered: Mapping[str, np.ndarray],
) -> Iterator[tuple[str, str, np.ndarray]]:
    """(kind, label taught, rows) of one world's teaches of ``size`` triplets."""

    def pick(rows: np.ndarray) -> np.ndarray:
        return rows[np.sort(rng.choice(len(rows), size=min(size, len(rows)), replace=False))]

    for x in rng.choice(base, size=config.teaches, replace=config.teaches > len(base)):
        yield MISLABELLED[0], "new-name", pick(part.again[x])
        y = rng.choice([b for b in base if b != x])
        yield MISLABELLED[1], str(y), pick(part.again[x])
    for z in rng.choice(rest, size=config.teaches, replace=config.teaches > len(rest)):
        yield GENUINE[0], str(z), pick(part.fresh[z])
    for z in nearest[: config.teaches]:
        yield GENUINE[1], str(z), pick(part.fresh[z])
    if part.instances:
        for x in rng.choice(base, size=config.teaches, replace=config.teaches > len(base)):
            yield UNJUDGED[0], "new-name", pick(part.instances[x])
    # Last, so the draws above do not depend on how many views the active version gets wrong.
    wrong = [y for y in base if len(misanswered[y])]
    for y in (
        rng.choice(wrong, size=min(config.teaches, len(wrong)), replace=False) if wrong else ()
    ):
        yield CORRECTION, str(y), pick(misanswered[y])


# ----------------------------------------------------------------------------- policies


def default_policy(settings: Any) -> Any:
    """The gate policy the worker builds from ``settings``."""
    from service.learning.gating import GatePolicy

    return GatePolicy.from_settings(settings)


def chosen_policy(settings: Any, chosen: Mapping[str, Any]) -> Any:
    return replace(
        default_policy(settings),
        lookalike_min_confidence=chosen["min_confidence"],
        lookalike_max_novelty=chosen["max_novelty"],
    )


def replace_policy(settings: Any, policy: Any) -> Any:
    """``settings`` with ``policy``'s look-alike thresholds."""
    return settings.model_copy(
        update={
            "promotion_lookalike_min_confidence": policy.lookalike_min_confidence,
            "promotion_lookalike_max_novelty": policy.lookalike_max_novelty,
        }
    )


def _policy_json(policy: Any) -> dict[str, Any]:
    return {
        "lookalike_share": policy.lookalike_share,
        "lookalike_min_confidence": policy.lookalike_min_confidence,
        "lookalike_max_novelty": policy.lookalike_max_novelty,
        "max_old_drop": policy.max_old_drop,
        "min_lost_rows": policy.min_lost_rows,
    }


def held_before_learning(teach: Teach, policy: Any) -> bool:
    """Whether the before-learning evidence alone holds ``teach`` under ``policy``."""
    from service.learning.gating import look_alikes

    return any(c["held"] for c in look_alikes(teach.recognized, policy))


def decision(teach: Teach, policy: Any) -> tuple[str, str]:
    """The gate's (decision, reason) for a learned ``teach`` under ``policy``, as the worker
    decides it (the look-alikes of its before-learning answers, then the held-out rules)."""
    from service.learning.gating import decide, look_alikes

    found = look_alikes(teach.recognized, policy)
    if teach.evaluation is None:  # not learned: held before learning (gate_part's policies)
        verdict = decide({"look_alikes": found}, policy, first=False, admin_change=False)
        if verdict[0] != "held":
            raise ValueError("a teach gate_part did not learn is decided by its look-alikes")
        return verdict
    ev = {**teach.evaluation, "look_alikes": found}
    return decide(ev, policy, first=False, admin_change=False)


def sweep(teaches: Sequence[Teach], settings: Any) -> list[dict[str, Any]]:
    """Every grid point's held shares on ``teaches`` (the dev part) and its smallest margin to
    the targets over datasets and sizes."""
    base = default_policy(settings)
    out = []
    for novelty, confidence in itertools.product(NOVELTY_GRID, CONFIDENCE_GRID):
        policy = replace(base, lookalike_max_novelty=novelty, lookalike_min_confidence=confidence)
        cells = rates(teaches, policy, learned=False)
        margins = [
            min(
                c["mislabelled_held"] - TARGET_HELD_MISLABELLED, TARGET_HELD_GENUINE - c["new_held"]
            )
            for c in cells
        ]
        out.append(
            {
                "max_novelty": novelty,
                "min_confidence": confidence,
                "margin": round(min(margins), 4),
                # Per dataset and size: held shares only (the kinds are in the report).
                "cells": [
                    {k: c[k] for k in ("dataset", "triplets", "mislabelled_held", "new_held")}
                    for c in cells
                ],
            }
        )
    return out


def choose(grid: Sequence[Mapping[str, Any]], dataset: str | None = None) -> dict[str, Any]:
    """The grid point with the largest smallest margin to the targets, over every dev cell or
    those of one ``dataset`` (ties: the first in grid order, the least strict novelty)."""

    def margin(point: Mapping[str, Any]) -> float:
        if dataset is None:
            return float(point["margin"])
        return min(
            min(
                c["mislabelled_held"] - TARGET_HELD_MISLABELLED,
                TARGET_HELD_GENUINE - c["new_held"],
            )
            for c in point["cells"]
            if c["dataset"] == dataset
        )

    best = max(grid, key=margin)
    return {
        "max_novelty": best["max_novelty"],
        "min_confidence": best["min_confidence"],
        "margin": round(margin(best), 4),
    }


def rates(teaches: Sequence[Teach], policy: Any, *, learned: bool) -> list[dict[str, Any]]:
    """Held shares per dataset and size: of mislabelled teaches, of new categories (random and
    look-alike together, and each kind alone) and of other instances of a known family."""
    cells: dict[tuple[str, int], dict[str, list[bool]]] = {}
    for t in teaches:
        held = decision(t, policy)[0] == "held" if learned else held_before_learning(t, policy)
        cells.setdefault((t.dataset, t.size), {}).setdefault(t.kind, []).append(held)
    out = []
    for (dataset, size), kinds in sorted(cells.items()):
        mis = [h for k in MISLABELLED for h in kinds.get(k, [])]
        gen = [h for k in GENUINE for h in kinds.get(k, [])]
        row: dict[str, Any] = {
            "dataset": dataset,
            "triplets": size,
            "mislabelled_held": _share(mis),
            "new_held": _share(gen),
            "n_mislabelled": len(mis),
            "n_new": len(gen),
            "by_kind": {k: {"held": _share(v), "n": len(v)} for k, v in sorted(kinds.items())},
        }
        out.append(row)
    return out


def _share(values: Sequence[bool]) -> float:
    return round(sum(values) / len(values), 4) if values else float("nan")


def _examples(teaches: Sequence[Teach], policy: Any) -> dict[str, str]:
    """One reason per dataset, kind, size and decision, as the gate writes it (for the docs)."""
    out: dict[str, str] = {}
    for t in teaches:
        verdict, reason = decision(t, policy)
        out.setdefault(f"{t.dataset}, {t.kind}, {t.size} triplets: {verdict}", reason)
    return out


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces the run (every option that shapes it)."""
    parts = [
        "den3d bench gate",
        f"--data-dir {shlex.quote(str(args.data_dir))}",
        f"--sizes {args.sizes}",
        f"--worlds {args.worlds}",
        f"--teaches {args.teaches}",
        f"--base {args.base}",
        f"--base-triplets {args.base_triplets}",
        f"--seed {args.seed}",
        f"--threads {args.threads}",
    ]
    if args.no_learn:
        parts.append("--no-learn")
    if args.out:
        parts.append(f"--out {shlex.quote(str(args.out))}")
    return " ".join(parts)


def _print_rates(name: str, cells: Sequence[Mapping[str, Any]]) -> None:
    print(f"\nreport part, {name} thresholds: share of teaches held")
    rows = []
    for c in cells:
        kinds = c["by_kind"]
        rows.append(
            [
                c["dataset"],
                c["triplets"],
                f"{100 * c['mislabelled_held']:.1f} % of {c['n_mislabelled']}",
                f"{100 * c['new_held']:.1f} % of {c['n_new']}",
                f"{100 * kinds[GENUINE[1]]['held']:.1f} %" if GENUINE[1] in kinds else "-",
                f"{100 * kinds[UNJUDGED[0]]['held']:.1f} %" if UNJUDGED[0] in kinds else "-",
                (
                    f"{100 * kinds[CORRECTION]['held']:.1f} % of {kinds[CORRECTION]['n']}"
                    if CORRECTION in kinds
                    else "-"
                ),
            ]
        )
    print_table(
        [
            "dataset",
            "triplets",
            "mislabelled held (>= 95 %)",
            "new held (<= 5 %)",
            "of them look-alike",
            "another instance",
            "corrections held",
        ],
        rows,
    )
