"""Point-cloud bodies (raw float32, ``.npy`` or JSON) turned into points, with 4xx errors that
say why."""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi import Request
from starlette.concurrency import run_in_threadpool

from service.api.http_input import check_point_count, parse_json, points_from_json, require_media
from service.api.routers.common import (
    JSON,
)
from service.errors import Unprocessable
from service.settings import Settings

OCTET = "application/octet-stream"


NPY = "application/x-npy"


CLOUD_MEDIA = (OCTET, NPY, JSON)


_FLOAT32_TRIPLE = 12  # bytes per point in the raw format


def cloud_body(json_schema: dict[str, Any]) -> dict[str, Any]:
    binary = {"schema": {"type": "string", "format": "binary"}}
    return {
        "requestBody": {
            "required": True,
            "description": (
                "one object's N x 3 points: raw little-endian float32 (x, y, z per point), "
                "a .npy file (float or integer (N, 3), or a structured array with x, y, z "
                "fields), or JSON"
            ),
            "content": {OCTET: binary, NPY: binary, JSON: {"schema": json_schema}},
        }
    }


@dataclass
class CloudBody:
    points: np.ndarray  # (N, 3) float64
    label: str | None = None
    top_k: int | None = None


def points_from_raw(raw: bytes, settings: Settings) -> np.ndarray:
    """Little-endian float32 x, y, z per point; N is the body length / 12."""
    if len(raw) % _FLOAT32_TRIPLE:
        raise Unprocessable(
            f"body is {len(raw)} bytes, not a multiple of 12: send N x 3 little-endian float32"
        )
    check_point_count(len(raw) // _FLOAT32_TRIPLE, settings)
    return np.frombuffer(raw, dtype="<f4").reshape(-1, 3).astype(np.float64)


def points_from_npy(raw: bytes, settings: Settings) -> np.ndarray:
    """A ``.npy`` file, header checked before any data is read; never unpickled."""
    buf = io.BytesIO(raw)
    try:
        version = np.lib.format.read_magic(buf)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(buf)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(buf)
        else:
            raise Unprocessable(f"unsupported .npy format version {version}; save with numpy")
    except Unprocessable:
        raise
    except Exception as exc:
        # The header is a Python literal parsed by ast.literal_eval: hostile bytes raise
        # ValueError, SyntaxError, TokenError, MemoryError... all of them mean "not a .npy".
        # Their text is not repeated: it can hold the parser's objects and heap addresses.
        raise Unprocessable(
            "not a .npy file: its header is not a valid .npy header (write it with numpy.save)"
        ) from exc
    if dtype.hasobject:
        raise Unprocessable("object arrays are not accepted: send a float (N, 3) array")
    names = dtype.names or ()
    if names:
        fields: dict[str, Any] = dict(dtype.fields or {})
        if (
            not {"x", "y", "z"} <= set(names)
            or len(shape) != 1
            or any(fields[n][0].shape != () or fields[n][0].kind not in "fiu" for n in "xyz")
        ):
            raise Unprocessable(
                "a structured array needs numeric scalar fields x, y, z and shape (N,); got "
                f"{dtype} and shape {shape}"
            )
    elif len(shape) != 2 or shape[1] != 3:
        raise Unprocessable(f"expected an (N, 3) array of points, got shape {shape}")
    if not names and dtype.kind not in "fiu":
        raise Unprocessable(f"points must be floats or integers, got dtype {dtype}")
    check_point_count(int(shape[0]), settings)
    try:
        array = np.load(io.BytesIO(raw), allow_pickle=False)
    except Exception as exc:  # the same zoo, from the same header parser
        raise Unprocessable(
            "cannot read the .npy data: it is truncated or does not match its header"
        ) from exc
    if names:
        array = np.stack([array["x"], array["y"], array["z"]], axis=1)
    return np.asarray(array, dtype=np.float64)


async def read_cloud(request: Request, settings: Settings, model: type[Any]) -> CloudBody:
    mt = require_media(request, CLOUD_MEDIA)
    if mt == JSON:
        raw = await request.body()
        # Each point is one "[": a cheap upper bound that refuses a 3M-point body at once
        # instead of after seconds of parsing (the exact count is checked after parsing).
        rough = raw.count(b"[") - 1
        if rough > settings.max_cloud_points:
            check_point_count(rough, settings)
        body = await run_in_threadpool(parse_json, raw, model)
        points = await run_in_threadpool(points_from_json, body.points, settings)
        return CloudBody(points, getattr(body, "label", None), getattr(body, "top_k", None))
    raw = await request.body()
    parse = points_from_raw if mt == OCTET else points_from_npy
    return CloudBody(await run_in_threadpool(parse, raw, settings))
