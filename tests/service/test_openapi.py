"""openapi.yaml at the repository root is the contract: it must match the app exactly."""

from __future__ import annotations

from pathlib import Path

import yaml

from service.api.openapi_export import openapi_document

ROOT = Path(__file__).resolve().parents[2]


def test_checked_in_openapi_matches_the_app() -> None:
    checked_in = yaml.safe_load((ROOT / "openapi.yaml").read_text(encoding="utf-8"))
    assert checked_in == openapi_document(), (
        "openapi.yaml is stale: run `.venv/bin/python -m service.api.openapi_export` and commit it"
    )


def test_operation_ids_are_stable() -> None:
    doc = openapi_document()
    ops = {
        op["operationId"]
        for path in doc["paths"].values()
        for op in path.values()
        if isinstance(op, dict) and "operationId" in op
    }
    assert {
        "recognize",
        "teach",
        "correct",
        "getJob",
        "listJobs",
        "listModels",
        "getModel",
        "activateModel",
        "listCategories",
        "getRecognitionViews",
        "healthz",
        "readyz",
        "metrics",
    } <= ops


def test_every_ref_resolves() -> None:
    """A dangling ``$ref`` (a schema used by a route but missing from components) breaks
    client generators and fuzzers; the JSON bodies of recognize/teach once had them."""
    doc = openapi_document()
    schemas = doc["components"]["schemas"]
    refs: set[str] = set()

    def walk(node: object) -> None:
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str):
                refs.add(ref)
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(doc)
    assert refs, "expected some $refs"
    missing = sorted(r for r in refs if r.removeprefix("#/components/schemas/") not in schemas)
    assert not missing, missing
    assert {"RecognizeIn", "TeachIn"} <= set(schemas)
