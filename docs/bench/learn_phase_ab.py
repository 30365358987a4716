"""A/B: one learning task of the ``fast`` head at N categories, with the
output-layer phase training every skip row or only the task's (``output_skip_rows``) and Adam's
multi-tensor or fused kernel (``adam``); one torch thread, as the worker.

A head is grown over N random clustered 1,280-d categories (5 rows each, replay capped at 128
categories as the service) with 10 steps per phase, to be quick, then each variant learns
category N+1 with the preset's 100 steps per phase, alternating, REPS times. Prints the phase
seconds and head sha256 of the first round and the median seconds per variant.

    .venv/bin/python docs/bench/learn_phase_ab.py 100 4
"""

import hashlib
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from models.den.head import DenHead
from models.den.params import DenHyperParams
from models.den.training import warm_up
from models.rehearsal import InMemoryRehearsal

VARIANTS = {
    "all rows, foreach": {"output_skip_rows": "all", "adam": "foreach"},
    "task rows": {"output_skip_rows": "targets", "adam": "foreach"},
    "fused": {"output_skip_rows": "all", "adam": "fused"},
    "task rows + fused": {"output_skip_rows": "targets", "adam": "fused"},
}


def grown_head(n: int) -> tuple[DenHead, InMemoryRehearsal, dict[str, np.ndarray]]:
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(n + 1, 1280)).astype(np.float32)

    def rows(c: int) -> np.ndarray:
        return np.abs(centres[c] + 0.6 * rng.normal(size=(5, 1280))).astype(np.float32)

    base = dict(VARIANTS["all rows, foreach"])
    head = DenHead(1280, DenHyperParams.fast(replay_categories=128, steps_per_phase=10, **base))
    store = InMemoryRehearsal()
    first = {"c0": rows(0), "c1": rows(1)}
    head.learn(first)
    for name, r in first.items():
        store.add(name, r)
    for c in range(2, n):
        r = rows(c)
        head.learn({f"c{c}": r}, store)
        store.add(f"c{c}", r)
    head.hparams = DenHyperParams.fast(replay_categories=128, **base)
    return head, store, {f"c{n}": rows(n)}


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 100
    reps = int(sys.argv[2]) if len(sys.argv) > 2 else 4
    torch.set_num_threads(1)
    warm_up()
    head, store, task = grown_head(n)
    seconds: dict[str, list[float]] = {k: [] for k in VARIANTS}
    for rep in range(reps):
        for name, values in VARIANTS.items():
            h = head.clone()
            h.hparams = replace(head.hparams, **values)
            t0 = time.perf_counter()
            report = h.learn(task, store)
            seconds[name].append(time.perf_counter() - t0)
            if rep == 0:
                phases = {p.name: round(p.seconds, 3) for p in report.phases}
                digest = hashlib.sha256(h.to_bytes()).hexdigest()[:8]
                print(f"{name:20s} {seconds[name][-1]:.3f} s  {phases}  sha256 {digest}...")
    print(f"median seconds per task at {n} categories, {reps} alternating rounds:")
    for name, values in seconds.items():
        print(f"  {name:20s} {statistics.median(values):.3f}")


if __name__ == "__main__":
    main()
