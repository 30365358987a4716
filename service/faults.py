"""Test-only fault injection: stall or kill a den3d process at a named point.

The fault tests (``tests/faults/``) need a process to die at an exact moment, e.g. "after the
teach transaction committed but before the answer was sent". Timing a ``kill -9`` from outside
cannot hit such a window reliably, so the code marks a few points with :func:`fault_point` and
the test starts the process with::

    DEN3D_TEST_FAULTS="teach.committed=kill"           # SIGKILL itself at that point
    DEN3D_TEST_FAULTS="worker.writing=sleep:30"         # stall there (the test sends the kill)

This is deliberately not a :class:`~service.settings.Settings` field: it is never part of a
deployment's configuration, nothing in ``docker/`` sets it, and a process that has it set logs a
loud warning each time a point fires. Without the variable :func:`fault_point` is one dict
lookup on a frozen, empty mapping.

Points (the only names accepted; anything else stops the process at the first call):

``teach.committed``
    :meth:`service.runtime.core.Den3dService.teach` after the examples, the job and the idempotency
    record were committed, before the HTTP answer is built.
``change.writing``
    Inside a forget / rename / merge transaction (service/runtime/changes.py): the examples and the
    category are changed and the change row is inserted, but nothing is committed yet.
``change.committed``
    After such a transaction committed, before the HTTP answer is built.
``worker.learned``
    :class:`service.learning.worker.LearningWorker` after the head learned, before anything is
    written.
``worker.writing``
    Inside the worker's write transaction: the new version is inserted and the active pointer
    moved, but nothing is committed yet.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import time
from functools import cache
from types import MappingProxyType
from typing import Final

log = logging.getLogger("den3d.faults")

FAULTS_ENV: Final = "DEN3D_TEST_FAULTS"
POINTS: Final = frozenset(
    {"teach.committed", "change.writing", "change.committed", "worker.learned", "worker.writing"}
)


@cache
def _plan() -> MappingProxyType[str, str]:
    """``point -> action`` parsed from the environment once per process."""
    spec = os.environ.get(FAULTS_ENV, "").strip()
    plan: dict[str, str] = {}
    for item in filter(None, (part.strip() for part in spec.split(","))):
        point, sep, action = item.partition("=")
        if not sep or point not in POINTS:
            raise ValueError(
                f"{FAULTS_ENV}: unknown fault point in {item!r}; known: {sorted(POINTS)}"
            )
        if action != "kill" and not (action.startswith("sleep:") and _seconds(action) >= 0):
            raise ValueError(
                f"{FAULTS_ENV}: action must be 'kill' or 'sleep:SECONDS', got {item!r}"
            )
        plan[point] = action
    return MappingProxyType(plan)


def _seconds(action: str) -> float:
    try:
        return float(action.removeprefix("sleep:"))
    except ValueError:
        return -1.0


def fault_point(point: str) -> None:
    """Do what ``DEN3D_TEST_FAULTS`` asks at ``point`` (usually: nothing)."""
    action = _plan().get(point)
    if action is None:
        return
    # The fault tests wait for this exact line in the process's log.
    log.warning("TEST FAULT %s reached: %s (pid %d)", point, action, os.getpid())
    sys.stderr.flush()
    if action == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(_seconds(action))
