"""Feature vectors as bytes: float32, little-endian, one row per example.

Storage keeps features as opaque blobs so it never depends on torch; numpy is the common
currency with :mod:`models`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from storage.errors import IntegrityViolation

#: The on-disk dtype of every feature blob.
FEATURE_DTYPE = np.dtype("<f4")


def encode_features(vector: npt.ArrayLike) -> bytes:
    """Encode one 1-D feature vector as float32 little-endian bytes."""
    array = np.asarray(vector)
    if array.ndim != 1 or array.size == 0:
        raise IntegrityViolation(f"a feature vector must be 1-D and non-empty, got {array.shape}")
    return array.astype(FEATURE_DTYPE, copy=False).tobytes()


def decode_features(blob: bytes, dim: int) -> npt.NDArray[np.float32]:
    """Decode one blob into a writable float32 vector of length ``dim``."""
    check_feature_blob(blob, dim)
    return np.frombuffer(blob, dtype=FEATURE_DTYPE).astype(np.float32)


def check_feature_blob(blob: bytes, dim: int) -> None:
    """Raise :class:`IntegrityViolation` unless ``blob`` holds exactly ``dim`` float32 values."""
    if dim <= 0:
        raise IntegrityViolation(f"feature_dim must be positive, got {dim}")
    if len(blob) != dim * FEATURE_DTYPE.itemsize:
        raise IntegrityViolation(
            f"feature blob of {len(blob)} bytes does not hold {dim} float32 values"
        )


def stack_features(blobs: Sequence[bytes], dim: int) -> npt.NDArray[np.float32]:
    """Decode ``blobs`` (all of length ``dim``) into one ``(len(blobs), dim)`` float32 array."""
    out = np.empty((len(blobs), dim), dtype=np.float32)
    for row, blob in enumerate(blobs):
        check_feature_blob(blob, dim)
        out[row] = np.frombuffer(blob, dtype=FEATURE_DTYPE)
    return out
