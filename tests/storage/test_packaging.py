"""Migrations run from an installed copy of the package, not only from the source tree."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import storage

# What a wheel ships of storage: its modules plus pyproject's package-data patterns.
SHIPPED = ("*.py", "alembic.ini", "migrations/*.py", "migrations/versions/*.py")


def test_run_migrations_from_an_installed_copy(tmp_path: Path) -> None:
    source = Path(storage.__file__).parent
    site = tmp_path / "site"
    for pattern in SHIPPED:
        for path in source.glob(pattern):
            target = site / "storage" / path.relative_to(source)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, target)
    database = tmp_path / "data" / "den3d.db"
    script = (
        "import storage.db as db, sqlalchemy as sa; "
        f"db.run_migrations({f'sqlite:///{database}'!r}); "
        "print(db.__file__); "
        f"print(sorted(sa.inspect(db.make_engine({f'sqlite:///{database}'!r})).get_table_names()))"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    # cwd is elsewhere, so nothing can be found relative to the source checkout.
    done = subprocess.run(
        [sys.executable, "-c", script],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    module_path, tables = done.stdout.strip().splitlines()
    assert Path(module_path).is_relative_to(site)
    assert "examples" in tables and "alembic_version" in tables
