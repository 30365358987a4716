"""``DEN3D_DEN_OPTIONS``: head hyper-parameters set on top of the preset (``DEN3D_DEN_PRESET``).

The value is a JSON object whose keys are fields of :class:`models.den.DenHyperParams`, for
example ``{"hidden": [512, 256], "tau": 0}``: every new head starts at 512 + 256 hidden units
and never expands (the fixed-size head ``den3d bench scale`` compares the growing one with).
Each value is checked against the field's type and the head's own rules at start-up, and a bad
one stops the process with a message naming the variable, the key and the value.

The options shape new heads. A stored head keeps its own values unless they are today's apart
from the kernels (:meth:`DenHyperParams.following`), so a head learned before the options were
set, or under other ones, goes on as it was learned.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, fields, replace
from typing import Any, Literal

from pydantic import TypeAdapter, ValidationError

from models.den import DenHyperParams

VARIABLE = "DEN3D_DEN_OPTIONS"
#: Fields another setting owns: the options must not contradict it.
OWNED_ELSEWHERE = {"seed": "DEN3D_LEARN_SEED", "replay_categories": "DEN3D_REPLAY_CATEGORIES"}

Preset = Literal["fast", "paper"]


def preset(name: Preset, seed: int) -> DenHyperParams:
    """The preset's hyper-parameters with ``seed``."""
    if name == "paper":
        return DenHyperParams.paper(seed=seed)
    return DenHyperParams.fast(seed=seed)


def hyper_parameters(name: Preset, seed: int, options: str) -> DenHyperParams:
    """The preset's hyper-parameters with ``options`` (the variable's text) applied over them;
    ValueError naming the variable and the bad key or value when they do not fit."""
    return with_options(preset(name, seed), parse_options(options))


def parse_options(text: str) -> dict[str, Any]:
    """The JSON object of ``text`` (empty: no options); ValueError when it is not one, or when a
    key is not a hyper-parameter the options may set."""
    if not text.strip():
        return {}
    try:
        options = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{VARIABLE} is not valid JSON: {exc}") from None
    if not isinstance(options, dict):
        raise ValueError(
            f"{VARIABLE} must be a JSON object such as "
            f'{{"hidden": [512, 256], "tau": 0}}, not a {type(options).__name__}'
        )
    known = {f.name for f in fields(DenHyperParams)}
    for key in options:
        if key in OWNED_ELSEWHERE:
            raise ValueError(f"{VARIABLE}: {key!r} is set by {OWNED_ELSEWHERE[key]}, not here")
        if key not in known:
            allowed = ", ".join(sorted(known - set(OWNED_ELSEWHERE)))
            raise ValueError(f"{VARIABLE}: unknown key {key!r} (the head's are: {allowed})")
    return options


def with_options(base: DenHyperParams, options: Mapping[str, Any]) -> DenHyperParams:
    """``base`` with ``options`` (keys checked by :func:`parse_options`) applied, each value
    validated against its field's type (a JSON list for ``hidden`` becomes its tuple) and then
    the head's own rules (``DenHyperParams.__post_init__``)."""
    if not options:
        return base
    try:
        checked = _ADAPTER.validate_python({**asdict(base), **options})
    except ValidationError as exc:
        raise ValueError(_describe(exc, options)) from None
    return replace(base, **{key: getattr(checked, key) for key in options})


def _describe(exc: ValidationError, options: Mapping[str, Any]) -> str:
    problems = []
    for error in exc.errors(include_url=False, include_input=False):
        loc = error.get("loc") or ()
        message = str(error.get("msg", "invalid value")).removeprefix("Value error, ")
        if loc and str(loc[0]) in options:
            key = str(loc[0])
            if len(loc) > 1:  # an element of a sequence (``hidden``)
                missing = error.get("type") == "missing"
                message = "too few elements" if missing else f"element {loc[1]}: {message}"
            problems.append(f"{key}={json.dumps(options[key])}: {message}")
        else:  # a rule across fields (or of one field's value) the head itself checks
            problems.append(f"{message} (with {json.dumps(dict(options))})")
    return f"{VARIABLE}: " + "; ".join(problems)


_ADAPTER: TypeAdapter[DenHyperParams] = TypeAdapter(DenHyperParams)
