"""Turning HTTP bodies (multipart or JSON) into view bytes, with 4xx errors that say why."""

from __future__ import annotations

import base64
import binascii
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from fastapi import Request
from pydantic import BaseModel, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from service.errors import PayloadTooLarge, ServiceError, Unprocessable, UnsupportedMediaType
from service.settings import Settings

M = TypeVar("M", bound=BaseModel)

VIEW_FIELDS = ("view_0", "view_1", "view_2")


@dataclass
class ParsedBody:
    fields: dict[str, str]
    examples: list[list[bytes]]  # each: three encoded views


def media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


async def read_json(request: Request, model: type[M]) -> M:
    """Read (size-limited by ``BodyLimit`` while it streams) and validate a JSON body.

    Parsing runs on a worker thread, so a large body never freezes the event loop, and through
    pydantic-core's parser, which is several times faster than ``json`` and refuses absurd
    nesting (a 100,000-deep array) with an error instead of a ``RecursionError``.
    """
    raw = await request.body()
    if not raw.strip():
        raise Unprocessable("body is empty: send a JSON object")
    return await run_in_threadpool(parse_json, raw, model)


def parse_json(raw: bytes, model: type[M]) -> M:
    """Validate ``raw`` JSON as ``model``; every failure is a 422 naming the first problem."""
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        first = exc.errors(include_input=False)[0]
        if first["type"] == "json_invalid":
            raise Unprocessable(f"body is not valid JSON: {first['msg']}") from None
        where = ".".join(str(p) for p in first["loc"]) or "body"
        raise Unprocessable(f"{where}: {first['msg']}") from None
    except RecursionError:  # defensive: pydantic-core has its own limit, far below Python's
        raise Unprocessable("body is not valid JSON: nested too deeply") from None


def image_too_large(where: str, max_bytes: int) -> PayloadTooLarge:
    """The 413 for one encoded view over ``max_bytes`` (``Settings.max_image_bytes``), checked
    while the body is read, before any decoding."""
    return PayloadTooLarge(f"{where}: image larger than {max_bytes} bytes")


def decode_b64_views(views: list[str], max_bytes: int, where: str = "views") -> list[bytes]:
    if len(views) != 3:
        raise Unprocessable(
            f"{where}: expected exactly 3 views (view_0, view_1, view_2), got {len(views)}"
        )
    out = []
    for i, item in enumerate(views):
        if len(item) > (max_bytes * 4) // 3 + 8:
            raise image_too_large(f"{where}[{i}]", max_bytes)
        try:
            out.append(base64.b64decode(item, validate=True))
        except (binascii.Error, ValueError) as exc:
            raise Unprocessable(f"{where}[{i}]: not valid base64 ({exc})") from exc
    return out


async def read_multipart(request: Request, max_bytes: int) -> ParsedBody:
    """Multipart with files view_0..view_2 (one example) and plain text fields."""
    try:
        form = await request.form(max_files=8, max_fields=16)
    except ServiceError:
        raise  # 413 from BodyLimit while the parser streamed the body
    except Exception as exc:  # the parser raises several types on malformed bodies
        raise Unprocessable(f"malformed multipart body: {exc}") from exc
    fields: dict[str, str] = {}
    files: dict[str, bytes] = {}
    try:
        for name, value in form.multi_items():
            if isinstance(value, UploadFile):
                if name not in VIEW_FIELDS:
                    raise Unprocessable(f"unexpected file field {name!r}; send {VIEW_FIELDS}")
                if name in files:
                    raise Unprocessable(f"file field {name!r} sent twice")
                data = await value.read(max_bytes + 1)
                if len(data) > max_bytes:
                    raise image_too_large(name, max_bytes)
                files[name] = data
            else:
                if name in fields:  # which one would count is the client's guess: refuse
                    raise Unprocessable(f"field {name!r} sent twice")
                fields[name] = str(value)
    finally:
        await form.close()
    missing = [f for f in VIEW_FIELDS if f not in files]
    if missing:
        raise Unprocessable(
            f"expected exactly 3 views as files {', '.join(VIEW_FIELDS)}; missing {missing}"
        )
    return ParsedBody(fields=fields, examples=[[files[f] for f in VIEW_FIELDS]])


def require_media(request: Request, allowed: tuple[str, ...]) -> str:
    mt = media_type(request)
    if mt not in allowed:
        raise UnsupportedMediaType(
            f"Content-Type {mt or '(none)'!r} is not supported here; use one of {list(allowed)}"
        )
    return mt


def int_field(value: str | int | None, name: str, default: int) -> int:
    if value is None or value == "":
        return default
    try:
        return int(value)
    except (TypeError, ValueError) as exc:
        raise Unprocessable(f"{name} must be an integer, got {value!r}") from exc


def check_point_count(count: int, settings: Settings) -> None:
    if count > settings.max_cloud_points:
        raise PayloadTooLarge(
            f"too many points: got {count}, the limit is {settings.max_cloud_points} "
            "(downsample the cloud, e.g. a voxel grid)"
        )
    if count < settings.min_cloud_points:
        raise Unprocessable(
            f"too few points: got {count}, need at least {settings.min_cloud_points} "
            "(is the object segmented correctly?)"
        )


def points_from_json(rows: list[list[float]], settings: Settings) -> np.ndarray:
    check_point_count(len(rows), settings)
    if any(len(row) != 3 for row in rows):
        bad = next(i for i, row in enumerate(rows) if len(row) != 3)
        raise Unprocessable(f"points[{bad}]: expected [x, y, z], got {len(rows[bad])} values")
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)
