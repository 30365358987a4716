"""How den3d keeps the views it was shown: the client's original encoded images (an ``npz`` of
their bytes, so a new backbone or view fusion can re-embed them exactly), or, where there are
no originals (rendered point clouds, large uploads of a recognition), the S x 3S grey montage
of the preprocessed views. Examples carry their media type; recognitions are told apart by
the blob's first bytes (an npz is a zip archive)."""

from __future__ import annotations

import hashlib
import io
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence

import numpy as np

VIEWS_MEDIA_TYPE = "application/x-den3d-views+npz"
MONTAGE_MEDIA_TYPE = "image/png;den3d-montage=3"
_ZIP_MAGIC = b"PK\x03\x04"


def media_type_of(blob: bytes) -> str:
    """A kept recognition's views: originals (npz) or a montage (PNG)."""
    return VIEWS_MEDIA_TYPE if blob[:4] == _ZIP_MAGIC else MONTAGE_MEDIA_TYPE


def pack_views(originals: Sequence[bytes]) -> bytes:
    """The client's original encoded views, kept so a new backbone can re-embed them."""
    buf = io.BytesIO()
    arrays = {f"view_{i}": np.frombuffer(b, dtype=np.uint8) for i, b in enumerate(originals)}
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def unpack_views(blob: bytes, media_type: str | None) -> list[bytes]:
    """Inverse of :func:`pack_views`; a montage PNG (from ``correct``) is split into 3 views."""
    if media_type == MONTAGE_MEDIA_TYPE:
        from PIL import Image

        img = np.asarray(Image.open(io.BytesIO(blob)).convert("L"))
        side = img.shape[0]
        out = []
        for i in range(3):
            part = io.BytesIO()
            Image.fromarray(img[:, i * side : (i + 1) * side]).save(part, format="PNG")
            out.append(part.getvalue())
        return out
    with np.load(io.BytesIO(blob), allow_pickle=False) as data:
        return [data[f"view_{i}"].tobytes() for i in range(len(data.files))]


#: Height of each view in an example's montage (``GET /v1/examples/{id}/views.png``).
MONTAGE_SIDE = 128


#: Montages of kept originals held in memory (each a few tens of KB), newest use last.
MONTAGE_CACHE_SIZE = 256


class MontageCache:
    """Montages by the SHA-256 of the kept blob: a view page shown again, or polled, costs a
    dictionary lookup instead of decoding three originals again."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._lock = threading.Lock()
        self._pngs: OrderedDict[bytes, bytes] = OrderedDict()
        self.built = 0  # montages actually rendered (tests)

    def get(self, blob: bytes, build: Callable[[], bytes]) -> bytes:
        key = hashlib.sha256(blob).digest()
        with self._lock:
            png = self._pngs.get(key)
            if png is not None:
                self._pngs.move_to_end(key)
                return png
        png = build()
        with self._lock:
            self.built += 1
            self._pngs[key] = png
            while len(self._pngs) > self.size:
                self._pngs.popitem(last=False)
        return png


MONTAGES = MontageCache(MONTAGE_CACHE_SIZE)


def montage_png(blob: bytes, media_type: str | None) -> bytes:
    """Three kept views side by side as one PNG; a stored montage is returned as it is.

    Rendered once per kept blob (:data:`MONTAGES`); JPEG originals are decoded at the least
    DCT reduction that still gives the montage's height.
    """
    if media_type is not None and media_type.startswith("image/png"):
        return blob
    return MONTAGES.get(blob, lambda: _render_montage(blob, media_type))


def _render_montage(blob: bytes, media_type: str | None) -> bytes:
    from PIL import Image

    tiles = []
    for raw in unpack_views(blob, media_type):
        opened = Image.open(io.BytesIO(raw))
        side = (max(1, opened.width * MONTAGE_SIDE // max(1, opened.height)), MONTAGE_SIDE)
        opened.draft("RGB", side)  # JPEG: decode at the least reduction still this large
        img = opened.convert("RGB")
        width = max(1, round(img.width * MONTAGE_SIDE / max(1, img.height)))
        tiles.append(img.resize((width, MONTAGE_SIDE)))
    out = Image.new("RGB", (sum(t.width for t in tiles), MONTAGE_SIDE))
    x = 0
    for t in tiles:
        out.paste(t, (x, 0))
        x += t.width
    buf = io.BytesIO()
    out.save(buf, format="PNG")
    return buf.getvalue()
