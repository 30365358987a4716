"""Write the app's OpenAPI document to ``openapi.yaml`` (the checked-in contract)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import yaml

from service.api.app import create_app
from service.settings import Settings


def openapi_document() -> dict[str, Any]:
    """The OpenAPI document of an app built with default settings (no I/O happens)."""
    return create_app(Settings(database_url="sqlite://")).openapi()


def render() -> str:
    return yaml.safe_dump(openapi_document(), sort_keys=True, allow_unicode=True, width=100)


def main() -> int:
    target = Path(sys.argv[1] if len(sys.argv) > 1 else "openapi.yaml")
    target.write_text(render(), encoding="utf-8")
    print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
