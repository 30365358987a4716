"""The head's byte format (models/den/serialization.py): round trips, rejected blobs, and heads
written by the code before models/den.py became a package still loading bit for bit."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from models.den import DenHead, DenHyperParams
from models.den.serialization import safetensors_metadata
from models.errors import HeadFormatError
from models.rehearsal import InMemoryRehearsal
from tests.models.den.helpers import clusters, skip_params, small, trained_head

FIXTURES = Path(__file__).parent / "fixtures"
EXPECTED = json.loads((FIXTURES / "expected.json").read_text(encoding="utf-8"))


def test_serialisation_round_trip_gives_identical_logits() -> None:
    head, train = trained_head()
    head.expand(3)
    blob = head.to_bytes()
    again = DenHead.from_bytes(blob)
    x = train["c0"]
    assert np.array_equal(head.logits(x), again.logits(x))
    assert again.categories == head.categories
    assert again.hparams == head.hparams
    assert torch.equal(again.w2_mask, head.w2_mask)
    assert again.to_bytes() == blob


@pytest.mark.parametrize(
    "mangle",
    [
        lambda b: b[:20],
        lambda b: b"",
        lambda b: b"\x00" * 100,
        lambda b: b[:8] + b"{not json" + b[17:],
        lambda b: b[: len(b) - 7],
    ],
)
def test_corrupt_heads_are_rejected(mangle: object) -> None:
    head, _ = trained_head()
    with pytest.raises(HeadFormatError):
        DenHead.from_bytes(mangle(head.to_bytes()))  # type: ignore[operator]


def test_inconsistent_head_is_rejected() -> None:
    head, _ = trained_head()
    head.categories.append("ghost")  # one more category than output units
    with pytest.raises(HeadFormatError, match="shapes"):
        DenHead.from_bytes(head.to_bytes())


def test_a_head_without_skip_tensor_is_rejected_when_its_hparams_say_skip() -> None:
    train, _ = clusters()
    head = DenHead(48, skip_params())
    head.learn({"c0": train["c0"], "c1": train["c1"]})
    plain = DenHead(48, small())
    plain.learn({"c0": train["c0"], "c1": train["c1"]})
    # Swap metadata: a skip head's hparams over a plain head's tensors must not load.
    from safetensors.torch import load as st_load
    from safetensors.torch import save as st_save

    meta = safetensors_metadata(head.to_bytes())
    tensors = st_load(plain.to_bytes())
    forged = st_save(tensors, metadata=meta)
    with pytest.raises(HeadFormatError):
        DenHead.from_bytes(forged)


def _probe() -> np.ndarray:
    rng = np.random.default_rng(EXPECTED["probe_seed"])
    return rng.normal(0, 1, (4, EXPECTED["feature_dim"])).astype(np.float32)


@pytest.mark.parametrize("key", ["paper", "fast"])
def test_heads_written_before_the_package_split_load_identically(key: str) -> None:
    """``head_v1_*.safetensors`` were written by models/den.py (the single module, commit
    756dde8) — see fixtures/README.md. They load, describe themselves as they did, give the
    same logits, and are written back to the very same bytes."""
    want = EXPECTED["heads"][key]
    blob = (FIXTURES / want["file"]).read_bytes()
    assert hashlib.sha256(blob).hexdigest() == want["sha256"]
    head = DenHead.from_bytes(blob)
    assert head.categories == want["categories"]
    assert head.hidden_sizes == want["hidden_sizes"]
    assert head.tasks_learned == want["tasks_learned"]
    assert head.backbone_identity == want["backbone_identity"]
    assert head.hparams == DenHyperParams.from_json(want["hparams"])
    assert head.param_count() == want["param_count"]
    assert head.nonzero_param_count() == want["nonzero_param_count"]
    np.testing.assert_allclose(head.logits(_probe()), want["logits"], rtol=1e-6, atol=1e-6)
    assert head.to_bytes() == blob


def _fixture_training_data() -> dict[str, np.ndarray]:
    """The rows the fixtures were trained on (fixtures/README.md)."""
    rng = np.random.default_rng(11)
    centres = rng.normal(0, 1, (3, EXPECTED["feature_dim"]))
    names = ["mug", "Tasse à café", "bowl"]
    return {
        n: (centres[i] + rng.normal(0, 0.7, (10, EXPECTED["feature_dim"]))).astype(np.float32)
        for i, n in enumerate(names)
    }


@pytest.mark.parametrize("key", ["paper", "fast"])
def test_the_same_seed_learns_the_fixture_heads_again(key: str) -> None:
    """The package learns what the single module learned from the same data and seed."""
    want = EXPECTED["heads"][key]
    train = _fixture_training_data()
    hparams = DenHyperParams.from_json(want["hparams"])
    head = DenHead(EXPECTED["feature_dim"], hparams, backbone_identity="fixture-backbone")
    store = InMemoryRehearsal()
    head.learn({n: train[n] for n in ("mug", "Tasse à café")}, store)
    for n in ("mug", "Tasse à café"):
        store.add(n, train[n])
    report = head.learn({"bowl": train["bowl"]}, store)
    assert report.expanded and head.categories == want["categories"]
    assert head.hidden_sizes == want["hidden_sizes"]
    np.testing.assert_allclose(head.logits(_probe()), want["logits"], rtol=1e-4, atol=1e-4)
