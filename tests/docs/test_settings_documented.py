"""Every setting is documented in the configuration page's table (docs/configuration.md), by the
variable an operator sets (``DEN3D_...``), so a knob never exists only in the code."""

from __future__ import annotations

import re
from pathlib import Path

from service.settings import Settings, env_name

CONFIGURATION = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"


def documented_variables() -> set[str]:
    """The variables a table row of the configuration page names in its first cell."""
    first_cells = [
        line.split("|")[1]
        for line in CONFIGURATION.read_text(encoding="utf-8").splitlines()
        if line.startswith("| `DEN3D_")
    ]
    return set(re.findall(r"DEN3D_[A-Z0-9_]+", " ".join(first_cells)))


def test_every_setting_has_a_configuration_row() -> None:
    documented = documented_variables()
    missing = [
        env_name(field) for field in Settings.model_fields if env_name(field) not in documented
    ]
    assert missing == [], f"docs/configuration.md's table lacks {missing}"


def test_every_documented_variable_is_a_setting() -> None:
    settings = {env_name(field) for field in Settings.model_fields}
    assert documented_variables() - settings == set()
