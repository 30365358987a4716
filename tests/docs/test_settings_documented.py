"""Every setting is documented in README's configuration tables, by the variable an operator
sets (``DEN3D_...``), so a knob never exists only in the code."""

from __future__ import annotations

import re
from pathlib import Path

from service.settings import Settings, env_name

README = Path(__file__).resolve().parents[2] / "README.md"


def documented_variables() -> set[str]:
    """The variables a README table row names in its first cell."""
    first_cells = [
        line.split("|")[1]
        for line in README.read_text(encoding="utf-8").splitlines()
        if line.startswith("| `DEN3D_")
    ]
    return set(re.findall(r"DEN3D_[A-Z0-9_]+", " ".join(first_cells)))


def test_every_setting_has_a_readme_row() -> None:
    documented = documented_variables()
    missing = [
        env_name(field) for field in Settings.model_fields if env_name(field) not in documented
    ]
    assert missing == [], f"README's configuration table lacks {missing}"


def test_every_documented_variable_is_a_setting() -> None:
    settings = {env_name(field) for field in Settings.model_fields}
    assert documented_variables() - settings == set()
