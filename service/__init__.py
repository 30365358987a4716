"""den3d's service: the HTTP API, settings, the learning worker and the ``den3d`` CLI."""

#: den3d's version, the one string the package metadata (pyproject.toml reads it), the HTTP
#: API (``/openapi.json``'s ``info.version``) and ``den3d --version`` give.
__version__ = "0.1.0"
