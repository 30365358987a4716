"""The API keys the security tests start their ``den3d serve`` processes with."""

from __future__ import annotations

KEYS = "read:security-read-key-0001,teach:security-teach-key-0001,admin:security-admin-key-01"
READ_KEY = "security-read-key-0001"
