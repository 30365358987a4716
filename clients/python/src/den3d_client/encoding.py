"""How views and point clouds travel: multipart triplets, base64 JSON, ``.npy`` or raw bytes.

numpy and pillow are optional. Neither is ever imported here: a numpy array or a PIL image can
only exist once its library is loaded, so the checks look in ``sys.modules`` and use what is
already there. ``.npy`` files and bytes, raw float32 bytes and encoded PNG/JPEG views need
neither library.
"""

from __future__ import annotations

import base64
import io
import json
import math
import sys
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeAlias

if TYPE_CHECKING:
    import numpy as np
    from PIL import Image

    ViewSource: TypeAlias = bytes | str | Path | Image.Image
    CloudSource: TypeAlias = np.ndarray | Sequence[Sequence[float]] | bytes | str | Path
    BatchItem: TypeAlias = Sequence[ViewSource] | np.ndarray | Sequence[Sequence[float]]
else:  # annotations only: at run time they must not import the optional libraries
    ViewSource = CloudSource = BatchItem = Any
# ViewSource: PNG/JPEG bytes, the path of such a file, or a PIL image.
# CloudSource: an (N, 3) array, rows of 3 numbers, .npy or raw little-endian float32 bytes,
# or such a file.
# BatchItem: 3 views, or the points of one object (an (N, 3) array or rows of 3 numbers).

NPY_MAGIC = b"\x93NUMPY"


def _loaded(module: str, name: str) -> type | None:
    """``module.name`` if the caller has imported ``module``; never imports it."""
    found = sys.modules.get(module)
    return getattr(found, name, None) if found is not None else None


def is_array(value: object) -> bool:
    """A numpy array (without importing numpy: an array means numpy is loaded)."""
    ndarray = _loaded("numpy", "ndarray")
    return ndarray is not None and isinstance(value, ndarray)


def _is_image(value: object) -> bool:
    image = _loaded("PIL.Image", "Image")
    return image is not None and isinstance(value, image)


def read_bytes(source: object) -> bytes:
    if isinstance(source, bytes | bytearray | memoryview):
        return bytes(source)
    if isinstance(source, str | Path):
        return Path(source).read_bytes()
    raise TypeError(f"expected bytes or a file path, got {type(source).__name__}")


def _view_bytes(view: object) -> bytes:
    if _is_image(view):
        buf = io.BytesIO()
        view.save(buf, format="PNG")  # type: ignore[attr-defined]
        return buf.getvalue()
    return read_bytes(view)


def _image_type(data: bytes) -> str:
    return "image/jpeg" if data[:3] == b"\xff\xd8\xff" else "image/png"


def views_bytes(views: Sequence[ViewSource]) -> list[bytes]:
    """Exactly three encoded views, read or encoded."""
    if isinstance(views, bytes | str | Path) or len(views) != 3:
        raise ValueError("views must be a sequence of exactly 3 images (view_0, view_1, view_2)")
    return [_view_bytes(v) for v in views]


def multipart_views(views: Sequence[ViewSource]) -> dict[str, tuple[str, bytes, str]]:
    """A view triplet as the multipart files ``view_0..2`` of ``/v1/recognize`` and ``/v1/teach``.

    The one encoder of a triplet: the clients, the benches (tooling/) and the tests use it.
    """
    return {f"view_{i}": (f"view_{i}", v, _image_type(v)) for i, v in enumerate(views_bytes(views))}


def json_examples(examples: Sequence[Sequence[ViewSource]]) -> list[dict[str, list[str]]]:
    """Triplets as the ``examples`` of a JSON ``/v1/teach`` body (base64 views)."""
    return [
        {"views": [base64.b64encode(v).decode("ascii") for v in views_bytes(e)]} for e in examples
    ]


def cloud_body(cloud: CloudSource) -> tuple[bytes, str]:
    """The body and Content-Type of a point cloud (.npy keeps the caller's dtype and shape).

    An array is saved as ``.npy`` (numpy is loaded: the caller made the array); rows of
    ``[x, y, z]`` numbers go as JSON ``{"points": [...]}`` (no numpy needed); files and bytes
    are sent as they are, as ``.npy`` when they start with its magic, else as raw
    little-endian float32.
    """
    if isinstance(cloud, Sequence) and not isinstance(cloud, str | bytes | bytearray):
        rows = [_point(row, i) for i, row in enumerate(cloud)]
        return json.dumps({"points": rows}, separators=(",", ":")).encode(), "application/json"
    if is_array(cloud):
        import numpy as np  # loaded already: the array exists

        buf = io.BytesIO()
        np.save(buf, typing.cast(np.ndarray, cloud), allow_pickle=False)
        return buf.getvalue(), "application/x-npy"
    data = read_bytes(cloud)
    return data, "application/x-npy" if data[:6] == NPY_MAGIC else "application/octet-stream"


def batch_item(item: BatchItem) -> dict[str, Any]:
    """One object of ``/v1/recognize/batch``: ``{"points": [[x, y, z], ...]}`` or ``{"views"}``.

    Points: an (N, 3) numpy array, or any sequence of 3-number rows (no numpy needed).
    """
    if is_array(item):
        shape: tuple[int, ...] = getattr(item, "shape", ())
        if len(shape) != 2 or shape[1] != 3:
            raise ValueError(f"a point-cloud item must be (N, 3), got {shape}")
        return {"points": item.astype("float64").tolist()}  # type: ignore[union-attr]
    first = item[0] if isinstance(item, Sequence) and item else None
    if isinstance(first, Sequence) and not isinstance(first, bytes | bytearray | str):
        return {"points": [_point(row, i) for i, row in enumerate(item)]}  # rows, not views
    return json_examples([item])[0]  # type: ignore[list-item]


def _point(row: Any, index: int) -> list[float]:
    if not isinstance(row, Sequence) or len(row) != 3:
        raise ValueError(f"point {index} must be 3 numbers [x, y, z], got {row!r:.60}")
    out: list[float] = []
    for v in row:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ValueError(f"point {index} must be 3 finite numbers, got {row!r:.60}")
        out.append(float(v))
    return out
