"""Point clouds become views: a segmented object's N x 3 points rendered as three orthographic
depth images along its principal axes (:func:`orthographic_views`), as OrthographicNet does."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.errors import PointCloudError
from models.limits import DEFAULT_MAX_POINTS, DEFAULT_MIN_POINTS
from models.views.images import DEFAULT_IMAGE_SIZE, check_image_size

MIN_VIEW_PIXELS = 9
"""Fewest distinct pixels (a 3x3 patch) each depth view of a cloud must cover, before splatting:
a cloud that projects to a dot in some view (a line seen end-on, two clusters) shows no shape."""

# Relative extent below which a cloud counts as a single point: float64 noise after centring is
# ~1e-16 of the coordinate magnitude, so 1e-10 still leaves ~4000 ulps per pixel at size 128.
_DEGENERATE_RELATIVE_EXTENT = 1e-10
# Standardised skewness (or tail asymmetry) below this is treated as "no preferred direction";
# a rotated copy of a cloud reproduces these statistics to ~1e-15, far inside the tolerance.
_SIGN_TOLERANCE = 1e-6
# Points per block when rotating into the principal frame: 3 x 16384 float64 = 384 KiB, in L2.
_PROJECTION_BLOCK = 16_384


def orthographic_views(
    points: ArrayLike,
    *,
    image_size: int = DEFAULT_IMAGE_SIZE,
    splat: int = 1,
    min_points: int = DEFAULT_MIN_POINTS,
    max_points: int = DEFAULT_MAX_POINTS,
    margin: float = 0.05,
) -> NDArray[np.uint8]:
    """A segmented object point cloud (N x 3) -> ``uint8`` ``(3, S, S)`` depth images.

    As in OrthographicNet (Kasaei, 2019), the views are taken along the object's own principal
    axes, so they do not depend on where the object is, how it is turned, how large it is or in
    which order its points come:

    1. **Validate**: an ``(N, 3)`` numeric array, ``min_points <= N <= max_points``, all finite,
       not all (nearly) the same point; otherwise :class:`PointCloudError`.
    2. **Frame**: centre on the centroid; axes = eigenvectors of the covariance by descending
       variance. Axes 1 and 2 point towards the positive third moment of the projections (their
       long tail); when that is ~0, towards the farther extreme point; axis 3 = axis 1 x axis 2,
       so the frame is right-handed. Every rule is intrinsic to the cloud, so a proper rotation
       of the cloud rotates the frame with it; a mirror image yields mirrored views.
    3. **Scale** isotropically so the largest extent spans ``S * (1 - 2 * margin)`` pixels, with
       the bounding box centred in each view.
    4. **Project** with a z-buffer. Each view is what a camera looking at the object would see
       (not mirrored), columns left to right and rows bottom to top:

       ========  =================  ===============  ==========================
       view      columns            rows (up)        camera on the side of
       ========  =================  ===============  ==========================
       view_0    axis 1             axis 2           +axis 3 (looks along -3)
       view_1    axis 1             axis 3           -axis 2 (looks along +2)
       view_2    axis 2             axis 3           +axis 1 (looks along -1)
       ========  =================  ===============  ==========================

       Depth is the nearest point per pixel: 255 for the nearest point of the object in that
       view, decreasing linearly with distance at 254 levels per largest extent (so depth and
       width share one scale; the farthest possible point gets 1). Background is 0.
    5. **Splat** (``splat > 0``): a square maximum filter of side ``2 * splat + 1`` pixels closes
       the gaps between sparse points, keeping the nearest depth where splats overlap.

    ``splat``, ``margin``, ``min_points``, ``max_points`` and ``image_size`` are checked as
    arguments (``ValueError``); only the points are client data.
    """
    size = check_image_size(image_size)
    _check_projection_arguments(size, splat, min_points, max_points, margin)
    cloud, magnitude = _validated_cloud(points, min_points=min_points, max_points=max_points)
    frame = _principal_coordinates(cloud, magnitude)
    return _render_depth_views(frame, size=size, splat=splat, margin=margin)


def _check_projection_arguments(
    size: int, splat: int, min_points: int, max_points: int, margin: float
) -> None:
    if isinstance(splat, bool) or not isinstance(splat, int) or not 0 <= splat <= size // 8:
        raise ValueError(f"splat must be an integer in [0, {size // 8}], got {splat!r}")
    if not 1 <= min_points <= max_points:
        raise ValueError(f"need 1 <= min_points <= max_points, got {min_points}, {max_points}")
    if not 0.0 <= margin < 0.5:
        raise ValueError(f"margin must lie in [0, 0.5), got {margin!r}")


def _validated_cloud(
    points: ArrayLike, *, min_points: int, max_points: int
) -> tuple[np.ndarray, float]:
    """The points as a numeric ``(N, 3)`` array (dtype unchanged) and their largest absolute
    coordinate, or :class:`PointCloudError`."""
    try:
        array = np.asarray(points)
    except Exception as exc:
        # Ragged lists, overflowing Python ints, objects numpy cannot coerce...
        raise PointCloudError(f"points are not a numeric array: {exc}") from exc
    if array.dtype.kind not in "iuf":
        raise PointCloudError(f"points must be integers or floats, got dtype {array.dtype}")
    if array.ndim != 2 or array.shape[1] != 3:
        raise PointCloudError(f"expected an (N, 3) array of points, got shape {array.shape}")
    count = array.shape[0]
    if count < min_points:
        raise PointCloudError(f"too few points: got {count}, need at least {min_points}")
    if count > max_points:
        raise PointCloudError(f"too many points: got {count}, the limit is {max_points}")
    # max/min propagate NaN and see inf, so a clean cloud costs no boolean N x 3 mask.
    high, low = array.max(), array.min()
    if array.dtype.kind == "f" and not (np.isfinite(high) and np.isfinite(low)):
        bad = count - int(np.count_nonzero(np.isfinite(array).all(axis=1)))
        raise PointCloudError(f"{bad} of {count} points have NaN or infinite coordinates")
    return array, max(float(high), -float(low))


def _principal_coordinates(cloud: np.ndarray, magnitude: float) -> NDArray[np.float64]:
    """The cloud in its canonical right-handed principal frame, as ``(3, N)`` float64.

    Rows are the coordinates along axes 1, 2, 3. The result carries an arbitrary positive scale
    factor, which rendering removes again.
    """
    if magnitude == 0.0:
        raise PointCloudError("degenerate point cloud: all points are identical")
    # One copy does three jobs: float64, units of the largest coordinate (squares and cubes stay
    # far from overflow when clients send 1e300, and the degeneracy test becomes relative), and
    # a (3, N) layout whose rows are contiguous. Thin products below use einsum rather than BLAS:
    # an N x 3 @ 3 x 3 matmul through threaded OpenBLAS ran 100x slower on a busy machine.
    centred = np.empty((3, cloud.shape[0]), dtype=np.float64)
    np.divide(cloud.T, magnitude, out=centred, dtype=np.float64)
    centred -= centred.mean(axis=1, keepdims=True)
    covariance = np.einsum("in,jn->ij", centred, centred) / centred.shape[1]
    _, eigenvectors = np.linalg.eigh(covariance)  # ascending eigenvalues, unit columns
    axes = np.ascontiguousarray(eigenvectors[:, ::-1])
    coords = centred  # projected in place, block by block, so the temporaries stay in cache
    for start in range(0, coords.shape[1], _PROJECTION_BLOCK):
        block = coords[:, start : start + _PROJECTION_BLOCK]
        block[...] = np.einsum("ji,jn->in", axes, block)
    extent = float(np.ptp(coords[0]))
    if not extent > _DEGENERATE_RELATIVE_EXTENT:
        raise PointCloudError(
            "degenerate point cloud: all points are (nearly) identical "
            f"(extent {extent * magnitude:.3g} at coordinates of magnitude {magnitude:.3g})"
        )
    for axis in (0, 1):
        if _preferred_sign(coords[axis]) < 0:
            axes[:, axis] *= -1.0
            coords[axis] *= -1.0
    # eigh's third vector is +-(axis 1 x axis 2); take the sign that makes the frame right-handed
    # rather than giving axis 3 a sign rule of its own. A rule of its own could leave the frame
    # left-handed, and the views would then identify an object with its mirror image; the cross
    # product commutes with proper rotations, so this choice stays rotation invariant.
    if float(np.dot(np.cross(axes[:, 0], axes[:, 1]), axes[:, 2])) < 0:
        coords[2] *= -1.0
    return coords


def _preferred_sign(projection: NDArray[np.float64]) -> float:
    """+1 or -1, intrinsic to the values: towards the long tail, else towards the farther end."""
    # einsum, not np.dot: a long ddot goes through threaded OpenBLAS, which spins on a busy box.
    count = projection.shape[0]
    second = float(np.einsum("n,n->", projection, projection)) / count
    third = float(np.einsum("n,n,n->", projection, projection, projection)) / count
    if abs(third) > _SIGN_TOLERANCE * second**1.5:
        return 1.0 if third > 0 else -1.0
    low, high = float(projection.min()), float(projection.max())
    if abs(high + low) > _SIGN_TOLERANCE * (high - low):
        return 1.0 if high > -low else -1.0
    # Symmetric along this axis, so the cloud itself offers no choice; eigh's is deterministic.
    return 1.0


# Per view: (column axis, up axis, depth axis, +1 if the camera sits on the depth axis's positive
# side). Each camera's right x up points at it, so no view is a mirror image.
_VIEW_LAYOUT: tuple[tuple[int, int, int, float], ...] = (
    (0, 1, 2, 1.0),
    (0, 2, 1, -1.0),
    (1, 2, 0, 1.0),
)


def _render_depth_views(
    coords: NDArray[np.float64], *, size: int, splat: int, margin: float
) -> NDArray[np.uint8]:
    """Z-buffer ``(3, N)`` principal coordinates into three ``size x size`` depth images.

    Every pass over the points goes through one reused scratch row: at 500k points each fresh
    temporary costs megabytes of page faults and memory traffic.
    """
    count = coords.shape[1]
    low = coords.min(axis=1)
    high = coords.max(axis=1)
    largest = float((high - low).max())
    scale = size * (1.0 - 2.0 * margin) / largest
    offset = size / 2.0 - (low + high) / 2.0 * scale  # centres the bounding box
    scratch = np.empty(count, dtype=np.float64)
    cells = np.empty((3, count), dtype=np.int32)
    for axis in range(3):
        np.multiply(coords[axis], scale, out=scratch)
        scratch += offset[axis]
        # Pixel positions lie in [S * margin, S * (1 - margin)] up to rounding, so the truncating
        # cast is floor (a rounding-negative -1e-13 becomes 0, as clipping would make it) and
        # only the far edge, exactly S when margin is 0, needs clipping.
        cells[axis] = scratch
    np.minimum(cells, size - 1, out=cells)
    depth_step = 254.0 / largest
    depth = np.empty(count, dtype=np.uint8)
    pixel = np.empty(count, dtype=np.int32)
    views = np.zeros((3, size * size), dtype=np.uint8)
    for view, (column_axis, up_axis, depth_axis, camera_side) in enumerate(_VIEW_LAYOUT):
        nearest = float(high[depth_axis] if camera_side > 0 else -low[depth_axis])
        # Nearest point -> 255, 254 levels per largest extent, so the farthest is still >= 1.
        # The values lie in [1.5, 255.5] up to rounding: +0.5 and truncation round half up.
        np.multiply(coords[depth_axis], camera_side * depth_step, out=scratch)
        scratch += 255.5 - nearest * depth_step
        depth[:] = scratch
        np.subtract(size - 1, cells[up_axis], out=pixel)  # rows run bottom to top
        pixel *= size
        pixel += cells[column_axis]
        np.maximum.at(views[view], pixel, depth)  # z-buffer: the nearest (brightest) point wins
    images = views.reshape(3, size, size)
    lit = np.count_nonzero(views, axis=1)
    for view, pixels in enumerate(lit):
        if pixels < MIN_VIEW_PIXELS:
            raise PointCloudError(
                f"view_{view} of the cloud covers {int(pixels)} pixel(s) (at least "
                f"{MIN_VIEW_PIXELS} needed): the points are (nearly) collinear or clustered at "
                "a few spots; send the segmented object's surface points"
            )
    if splat:
        images = _max_filter(images, splat)
    return images


def _max_filter(images: NDArray[np.uint8], radius: int) -> NDArray[np.uint8]:
    """Square maximum filter of side ``2 * radius + 1`` over the last two axes (separable)."""
    out = images.copy()
    for axis in (1, 2):
        source = out.copy()
        length = source.shape[axis]
        for shift in range(1, min(radius, length - 1) + 1):
            head = [slice(None)] * 3
            tail = [slice(None)] * 3
            head[axis] = slice(shift, None)
            tail[axis] = slice(None, -shift)
            np.maximum(out[tuple(head)], source[tuple(tail)], out=out[tuple(head)])
            np.maximum(out[tuple(tail)], source[tuple(head)], out=out[tuple(tail)])
    return out
