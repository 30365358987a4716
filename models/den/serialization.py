"""A head as bytes: safetensors with the six weight tensors, the W2 mask (uint8), the skip
weights when ``input_skip``, and one JSON metadata entry. No pickle.

The byte format is ``den3d-head-v1``; heads stored in databases are in it, so it does not
change (tests/models/den/fixtures holds heads written before the package split).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from models.den.analytic import AnalyticTerm
from models.den.params import DenHyperParams
from models.den.weights import TRAINED, DenWeights
from models.errors import HeadFormatError

FORMAT_VERSION = "den3d-head-v1"


@dataclass
class HeadRecord:
    """What a head blob holds: what :func:`encode` writes and :func:`decode` validates."""

    feature_dim: int
    hparams: DenHyperParams
    backbone_identity: str
    categories: list[str]
    tasks_learned: int
    weights: DenWeights
    """The network; ``wx`` has zero columns without ``input_skip``."""
    analytic_term: AnalyticTerm | None = None
    """The analytic term's statistics (``analytic`` 'ridge' or 'lda'; None when it has none
    yet). They are stored under the ``ridge_*`` keys whichever rule reads them."""


def encode(head: HeadRecord) -> bytes:
    """The head's bytes; the same head always gives the same bytes (sha256)."""
    meta = {
        "format": FORMAT_VERSION,
        "feature_dim": str(head.feature_dim),
        "categories": json.dumps(head.categories),
        "hparams": json.dumps(head.hparams.to_json()),
        "backbone_identity": head.backbone_identity,
        "tasks_learned": str(head.tasks_learned),
    }
    weights = head.weights
    tensors = {n: getattr(weights, n).contiguous() for n in TRAINED}
    tensors["w2_mask"] = weights.w2_mask.to(torch.uint8).contiguous()
    if weights.has_skip:
        tensors["wx"] = weights.wx.contiguous()
    if head.analytic_term is not None:
        tensors.update(head.analytic_term.tensors())
    # One metadata key: safetensors stores metadata in a hash map, so several keys would come
    # out in a random order and the same head would not always give the same bytes (sha256).
    return bytes(st_save(tensors, metadata={"den3d": json.dumps(meta, sort_keys=True)}))


def decode(blob: bytes) -> HeadRecord:
    """Parse and validate a blob written by :func:`encode`; raise HeadFormatError if bad."""
    try:
        meta = safetensors_metadata(blob)
        tensors = st_load(blob)
    except HeadFormatError:
        raise
    except Exception as exc:  # safetensors raises several unrelated types on garbage
        raise HeadFormatError(f"head blob is not a valid safetensors file: {exc}") from exc
    if meta.get("format") != FORMAT_VERSION:
        raise HeadFormatError(
            f"unsupported head format {meta.get('format')!r}; expected {FORMAT_VERSION}"
        )
    try:
        feature_dim = int(meta["feature_dim"])
        categories = json.loads(meta["categories"])
        hparams = DenHyperParams.from_json(json.loads(meta["hparams"]))
        tasks = int(meta.get("tasks_learned", "0"))
    except (KeyError, ValueError, TypeError) as exc:
        raise HeadFormatError(f"head metadata is incomplete or invalid: {exc}") from exc
    expected = {*TRAINED, "w2_mask"}
    if hparams.input_skip:
        expected.add("wx")
    ridge_keys = {"ridge_gram", "ridge_sums", "ridge_counts"}
    # A head that adopted the analytic term stores it from its next task on.
    if hparams.analytic != "none" and ridge_keys & set(tensors):
        expected |= ridge_keys
    if set(tensors) != expected:
        raise HeadFormatError(f"head tensors {sorted(tensors)} != {sorted(expected)}")
    if not isinstance(categories, list) or not all(isinstance(c, str) for c in categories):
        raise HeadFormatError("head categories must be a list of strings")
    if len(set(categories)) != len(categories):
        raise HeadFormatError("head categories contain duplicates")
    _check_tensors(tensors, feature_dim, len(categories), hparams.input_skip)
    term = None
    if "ridge_gram" in expected:
        term = AnalyticTerm.from_tensors(
            {k: tensors.pop(k) for k in sorted(ridge_keys)},
            feature_dim,
            len(categories),
            hparams.analytic_lambda,
            hparams.analytic_rule,
        )
    tensors["w2_mask"] = tensors["w2_mask"].to(torch.bool)
    if not hparams.input_skip:
        tensors["wx"] = torch.zeros((len(categories), 0))
    backbone = meta.get("backbone_identity", "")
    weights = DenWeights(**tensors)
    return HeadRecord(feature_dim, hparams, backbone, categories, tasks, weights, term)


def _check_tensors(
    tensors: dict[str, torch.Tensor], feature_dim: int, c: int, input_skip: bool
) -> None:
    """Shapes consistent with each other, ``feature_dim`` and ``c`` categories; weights finite
    float32."""
    w1, b1, w2, b2, wo, bo = (tensors[n] for n in TRAINED)
    h1, h2 = w1.shape[0], w2.shape[0]
    shapes_ok = (
        w1.shape == (h1, feature_dim)
        and b1.shape == (h1,)
        and w2.shape == (h2, h1)
        and b2.shape == (h2,)
        and wo.shape == (c, h2)
        and bo.shape == (c,)
        and tensors["w2_mask"].shape == (h2, h1)
        and (not input_skip or tensors["wx"].shape == (c, feature_dim))
    )
    if not shapes_ok:
        raise HeadFormatError("head tensor shapes are inconsistent with each other")
    for n in sorted(set(tensors) - {"w2_mask"}):
        t = tensors[n]
        if t.dtype != torch.float32 or not torch.isfinite(t).all():
            raise HeadFormatError(f"head tensor {n} is not finite float32")


def safetensors_metadata(blob: bytes) -> dict[str, str]:
    """Read the ``den3d`` metadata of a safetensors buffer (the header is 8-byte length + JSON)."""
    if len(blob) < 8:
        raise HeadFormatError("head blob is truncated")
    (n,) = struct.unpack("<Q", blob[:8])
    if n <= 0 or 8 + n > len(blob):
        raise HeadFormatError("head blob header length is invalid")
    try:
        header = json.loads(blob[8 : 8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise HeadFormatError(f"head blob header is not JSON: {exc}") from exc
    meta = header.get("__metadata__") if isinstance(header, dict) else None
    if not isinstance(meta, dict) or "den3d" not in meta:
        raise HeadFormatError("head blob has no den3d metadata")
    try:
        inner = json.loads(meta["den3d"])
    except (TypeError, json.JSONDecodeError) as exc:
        raise HeadFormatError(f"head metadata is not JSON: {exc}") from exc
    if not isinstance(inner, dict):
        raise HeadFormatError("head metadata is not a JSON object")
    return {str(k): str(v) for k, v in inner.items()}
