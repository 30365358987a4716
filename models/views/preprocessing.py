"""The name of the preprocessing a triplet went through (:func:`preprocessing_identity`,
stored next to cached features), with its version and the view fusions it names."""

from __future__ import annotations

from models.views.images import DEFAULT_IMAGE_SIZE, check_image_size

PREPROCESSING_VERSION = "v1"
"""Bump whenever any preprocessing detail changes: cached features keyed by the old one go stale."""

VIEW_FUSIONS = (
    "stacked",
    "per-view-mean",
    "per-view-max",
    "per-view-mean-colour",
    "per-view-max-colour",
)
"""How the three views reach the backbone (:class:`models.fusion.ViewFusion`): ``stacked`` is the
paper's (three grey views as the channels of one image, one pass); ``per-view-POOL[-colour]``
embeds each view on its own (grey copied to three channels, or its colour) and pools the three
features element-wise (mean or max)."""


def preprocessing_identity(image_size: int = DEFAULT_IMAGE_SIZE, fusion: str = "stacked") -> str:
    """Name every preprocessing detail that changes the tensor, for storage next to cached features.

    Two triplets whose identities are equal went through the same pipeline; any change to it must
    change :data:`PREPROCESSING_VERSION` (and so this string). ``fusion`` (one of
    :data:`VIEW_FUSIONS`) is part of it: ``stacked`` gives the string every store written before
    fusions existed holds (``order=v0,v1,v2``: the views are the channels in that order); a
    per-view fusion says ``fuse=view-max`` / ``fuse=view-mean`` instead of the order, which its
    symmetric pooling ignores, and a colour one ``rgb=as-is`` instead of ``grey=bt601``
    (point-cloud depth views stay grey, copied to the three channels). The tokens are as long as
    the ones they replace, so a backbone identity with an int8 runtime suffix stays under the
    256 characters storage keeps.
    """
    size = check_image_size(image_size)
    mode = check_view_fusion(fusion)
    pixels = "rgb=as-is" if mode.endswith("-colour") else "grey=bt601"
    pooling = "max" if mode.startswith("per-view-max") else "mean"
    views = "order=v0,v1,v2" if mode == "stacked" else f"fuse=view-{pooling}"
    return (
        f"views-{PREPROCESSING_VERSION}:{pixels};alpha=black;exif=transpose;"
        f"fit=pad-square-center0;resize=bilinear-aa;size={size};range=[-1,1];{views};"
        "points=pca-skew-rh-zbuf-near255"
    )


def check_view_fusion(fusion: str) -> str:
    """Return ``fusion`` if it is one of :data:`VIEW_FUSIONS`, else raise ``ValueError``."""
    if fusion not in VIEW_FUSIONS:
        raise ValueError(f"unknown view fusion {fusion!r}; known: {', '.join(VIEW_FUSIONS)}")
    return fusion
