"""Input limits shared by the learning core and the service's settings, with no heavy imports.

:mod:`service.settings` takes its defaults from here: importing :mod:`models.views` would load
torch into every CLI command that only reads settings.
"""

from __future__ import annotations

MAX_CATEGORY_NAME = 64
"""Longest category name (label), in characters: the head's names, every request's ``label``
(:mod:`service.api.schemas`) and the ``categories.name`` column (``storage.tables``, which keeps an
equal copy because storage never imports models; a test holds the two equal)."""
DEFAULT_MIN_POINTS = 32
"""Fewer points than this give a meaningless principal frame and mostly empty views."""
DEFAULT_MAX_POINTS = 500_000
"""Bounds the work per request; a segmented object from a depth camera has far fewer points."""
