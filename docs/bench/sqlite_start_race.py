"""Scratch probe: four threads migrating one brand-new SQLite file at the same moment.

Counts the trials in which any of them failed ("database is locked"): the concurrent start-up
race of ``storage/db.py`` (switching a new file to WAL). From the repository root:

    .venv/bin/python docs/bench/sqlite_start_race.py [TRIALS]
"""

from __future__ import annotations

import sys
import tempfile
import threading

from storage.db import make_engine, run_migrations

STARTERS = 4


def trial() -> bool:
    """One race on a fresh file; True when a starter failed."""
    url = f"sqlite:///{tempfile.mkdtemp()}/den3d.db"
    barrier = threading.Barrier(STARTERS)
    errors: list[BaseException] = []

    def start() -> None:
        engine = make_engine(url)
        try:
            barrier.wait()
            run_migrations(engine)
        except BaseException as exc:  # a probe: count every failure
            errors.append(exc)
        finally:
            engine.dispose()

    threads = [threading.Thread(target=start) for _ in range(STARTERS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return bool(errors)


def main() -> None:
    trials = int(sys.argv[1]) if len(sys.argv) > 1 else 30
    failed = sum(trial() for _ in range(trials))
    print(f"{failed} of {trials} trials had a start-up fail")


if __name__ == "__main__":
    main()
