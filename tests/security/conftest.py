"""The service fixtures (an isolated app per test, on SQLite and PostgreSQL) for tests/security."""

from tests.service.conftest import database_url, make_client  # noqa: F401  (pytest fixtures)
