"""What a client sends becomes a tensor: three grey views of one object, ``(3, S, S)`` in [-1, 1].

A triplet may also keep the views' colour (``ViewTriplet.colour``, ``(3, S, S, 3)`` RGB), for the
per-view colour fusions of :mod:`models.fusion`; the grey views are always there.

Two sources produce a :class:`ViewTriplet`:

* **Images** (:meth:`ViewTriplet.from_images`): three PNG/JPEG files, arrays or Pillow images,
  ``view_0, view_1, view_2`` in that order. Each is decoded to 8-bit grey (:func:`decode_image`)
  and fitted into an ``S x S`` square (:func:`to_model_input`).
* **Point clouds** (:meth:`ViewTriplet.from_points`): a segmented object as N x 3 points, rendered
  as three orthographic depth images along its principal axes (:func:`orthographic_views`), the
  way OrthographicNet (Kasaei, 2019) does.

Every detail of that pipeline that changes the numbers a backbone sees is named by
:func:`preprocessing_identity`; cached features are stored next to it, so bump
:data:`PREPROCESSING_VERSION` whenever any such detail changes.

Client data is untrusted: every failure that is the caller's fault raises a subclass of
:class:`~models.errors.InvalidInputError` with a message the caller can act on. Wrong *arguments*
from our own code (an image size that is not a multiple of 32, a negative splat) raise a plain
``ValueError``.

The modules, by responsibility:

* :mod:`~models.views.images`: view sizes, decoding images to grey (or RGB) ``uint8``, and
  fitting a view into the model's square;
* :mod:`~models.views.point_cloud`: a point cloud rendered as three orthographic depth views;
* :mod:`~models.views.triplet`: :class:`ViewTriplet` and the batch tensors made from triplets;
* :mod:`~models.views.preprocessing`: :func:`preprocessing_identity`, its version and the view
  fusions it names.
"""

from models.limits import DEFAULT_MAX_POINTS, DEFAULT_MIN_POINTS
from models.views.images import (
    DEFAULT_IMAGE_SIZE,
    DEFAULT_MAX_IMAGE_BYTES,
    DEFAULT_MAX_IMAGE_PIXELS,
    ImageSource,
    check_image_size,
    decode_image,
    decode_image_rgb,
    decoded_pixels,
    to_model_input,
)
from models.views.images import _bt601_luma as _bt601_luma
from models.views.images import jpeg_scale as jpeg_scale
from models.views.point_cloud import MIN_VIEW_PIXELS as MIN_VIEW_PIXELS
from models.views.point_cloud import _preferred_sign as _preferred_sign
from models.views.point_cloud import orthographic_views
from models.views.preprocessing import (
    PREPROCESSING_VERSION,
    VIEW_FUSIONS,
    check_view_fusion,
    preprocessing_identity,
)
from models.views.triplet import ViewTriplet, check_batchable, stack_tensors

__all__ = [
    "DEFAULT_IMAGE_SIZE",
    "DEFAULT_MAX_IMAGE_BYTES",
    "DEFAULT_MAX_IMAGE_PIXELS",
    "DEFAULT_MAX_POINTS",
    "DEFAULT_MIN_POINTS",
    "PREPROCESSING_VERSION",
    "VIEW_FUSIONS",
    "ImageSource",
    "ViewTriplet",
    "check_batchable",
    "check_image_size",
    "check_view_fusion",
    "decode_image",
    "decode_image_rgb",
    "decoded_pixels",
    "orthographic_views",
    "preprocessing_identity",
    "stack_tensors",
    "to_model_input",
]
