"""API keys with roles. Keys are kept only as SHA-256 digests and compared in constant time."""

from __future__ import annotations

import hashlib
import hmac
from typing import Annotated

from fastapi import Depends, Request

from service.errors import AuthError, ForbiddenError
from service.settings import ROLES, Settings

_RANK = {role: i for i, role in enumerate(ROLES)}


class KeyRing:
    """Digests of the configured keys and their roles; never holds a key in clear."""

    def __init__(self, settings: Settings) -> None:
        self.open = settings.open_access
        self._digests = [(_digest(key), role) for key, role in settings.keys.items()]

    def role_of(self, key: str) -> str | None:
        """The role of ``key``, checking every entry so timing does not reveal which matched."""
        probe = _digest(key)
        found: str | None = None
        for digest, role in self._digests:
            if hmac.compare_digest(probe, digest):
                found = role
        return found


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode("utf-8")).digest()


def require(role: str):  # type: ignore[no-untyped-def]
    """A dependency that admits a bearer key whose role is at least ``role``."""

    def check(request: Request) -> str:
        ring: KeyRing = request.app.state.keyring
        if ring.open:
            return "admin"
        header = request.headers.get("authorization", "")
        scheme, _, key = header.partition(" ")
        if scheme.lower() != "bearer" or not key.strip():
            raise AuthError("missing API key: send 'Authorization: Bearer <key>'")
        have = ring.role_of(key.strip())
        if have is None:
            raise AuthError("unknown API key")
        if _RANK[have] < _RANK[role]:
            raise ForbiddenError(f"this operation needs the '{role}' role; the key has '{have}'")
        return have

    return check


ReadRole = Annotated[str, Depends(require("read"))]
TeachRole = Annotated[str, Depends(require("teach"))]
AdminRole = Annotated[str, Depends(require("admin"))]
