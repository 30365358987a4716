"""Domain errors raised by :mod:`models`.

Every error carries a message a client can act on. The service maps these classes to HTTP problem
responses in one place; ``models`` itself never mentions status codes.
"""

from __future__ import annotations


class Den3dError(Exception):
    """Base class of every error ``models`` raises on purpose."""


class InvalidInputError(Den3dError, ValueError):
    """The caller's data cannot be used (bad image, bad point cloud, wrong shape...)."""


class ImageDecodeError(InvalidInputError):
    """Bytes that are not a decodable PNG/JPEG image, or an array that is not an image."""


class ImageTooLargeError(InvalidInputError):
    """An image whose pixel count exceeds the configured limit (decompression-bomb guard)."""


class ViewCountError(InvalidInputError):
    """A view triplet that does not hold exactly three views."""


class PointCloudError(InvalidInputError):
    """A point cloud that is not a finite N x 3 array with enough points."""


class BackboneUnavailableError(Den3dError):
    """The feature extractor cannot be built: weights package missing, bad file, bad spec."""


class HeadFormatError(Den3dError):
    """A serialised head that is corrupt, truncated or incompatible with this code."""


class LearningError(Den3dError):
    """A learning task that cannot run as asked (e.g. fewer than two categories at the start)."""
