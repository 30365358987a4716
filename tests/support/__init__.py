"""Helpers shared by more than one test module: no test module imports from another.

- :mod:`tests.support.db`: throw-away SQLite and PostgreSQL databases (URLs, migrated engines).
- :mod:`tests.support.server`: a real ``den3d serve`` on loopback (:class:`Server`) and the API
  keys it is started with.
- :mod:`tests.support.security`: the API keys of the security tests' server processes.
- :mod:`tests.support.teaching`: teach and learn a few categories in-process.
- :mod:`tests.support.browser`: Debian's headless chromium, the module-scoped ``chromium``
  fixture (registered for tests/service in its conftest) and ``watch`` for a page's errors.
- :mod:`tests.support.cli`: walk every argument of the ``den3d`` command line.
- :mod:`tests.support.imports`: what a source file imports, for the layout checks.

Nothing here is collected as a test (no ``test_*.py`` files).
"""
