"""The frozen ImageNet CNN that turns a view triplet into one feature vector.

The three grey views of an object arrive stacked as the three input channels, (B, 3, S, S) in
[-1, 1]; the backbone returns float32 (B, feature_dim) features for the DEN head. It is never
trained here: every module is in eval mode, gradients are off and inference runs under
``torch.inference_mode``.

Weights are only ever read from local files (nothing is downloaded at run time), with
``torch.load(weights_only=True)`` and a strict key/shape check, and the file's SHA-256 goes into
:attr:`Backbone.identity` so that a head trained on one backbone is never silently used with
features from another.

Speed: channels_last is about 1.5x faster than NCHW on CPU for these networks, hence
``channels_last=True`` by default. On busy cores several intra-op threads can be many times
slower than one (OpenMP spin-waiting), so ``num_threads=1`` is the safe choice there.
``den3d bench backbone`` measures a machine (docs/benchmarks.md).

Runtimes (:data:`RUNTIMES`): the same frozen network can run as plain eager torch, eager in
channels_last (the library default), a frozen TorchScript trace, ``torch.compile``, or an ONNX
Runtime session exported at build time from the loaded torch module (no files downloaded or
shipped), in float32 or int8, or that same export compiled by OpenVINO, in float32 or (on CPUs with
AMX / AVX-512 BF16) bfloat16. ``den3d bench backbone`` compares them (latency and top-1 agreement
with eager); the table is in docs/benchmarks.md. Float32 runtimes agree with eager to ~1e-5 and keep
the identity; int8 and bfloat16 runtimes compute different features, so their name goes into the
identity. OpenVINO's runtime sends nothing anywhere (its telemetry lives in the ``ovc`` model
converter, which den3d does not use).

View fusion (:mod:`models.fusion`): a backbone is built for one fusion, named in its identity.
:meth:`Backbone.embed` is the raw network on (N, 3, S, S) inputs; :meth:`Backbone.embed_fused`
takes the fusion's (B, V, 3, S, S) batch, runs all B * V inputs through one call (the three views
of a per-view fusion are batched, in every runtime, ONNX included) and pools them to (B, D).

The modules, by responsibility:

* :mod:`~models.backbone.architectures`: the CNN families (:data:`ARCHITECTURES`) and the
  backbone specs that name them;
* :mod:`~models.backbone.weights`: weights files read, hashed, checked and loaded;
* :mod:`~models.backbone.runtimes`: the runtimes (:data:`RUNTIMES`), the ONNX export, int8
  quantisation and its calibration views, OpenVINO, and the CPU probes;
* :mod:`~models.backbone.identity`: feature identities (:func:`backbone_identity`);
* :mod:`~models.backbone.extractor`: :class:`Backbone` and :func:`build_backbone`.
"""

from models.backbone.architectures import (
    ARCHITECTURES,
    BACKBONE_SPECS,
    DEFAULT_BACKBONE,
    EFFICIENTNET_LITE0_SHA256,
    Architecture,
    EfficientNetFeatures,
    ImageNetStandardise,
    parse_backbone_spec,
)
from models.backbone.extractor import Backbone, build_backbone
from models.backbone.identity import _runtime_identity as _runtime_identity
from models.backbone.identity import backbone_identity
from models.backbone.runtimes import (
    AUTO_RUNTIME,
    DEFAULT_RUNTIME,
    RUNTIMES,
    Runtime,
    cpu_computes_bf16,
    cpu_int8_kernels,
    identity_equivalent_runtime,
    int8_reduce_range,
    resolve_runtime,
)
from models.backbone.runtimes import _calibration_views as _calibration_views
from models.backbone.weights import load_imagenet_classifier
from models.errors import BackboneUnavailableError

__all__ = [
    "ARCHITECTURES",
    "AUTO_RUNTIME",
    "BACKBONE_SPECS",
    "DEFAULT_BACKBONE",
    "DEFAULT_RUNTIME",
    "EFFICIENTNET_LITE0_SHA256",
    "RUNTIMES",
    "Architecture",
    "Backbone",
    "BackboneUnavailableError",
    "EfficientNetFeatures",
    "ImageNetStandardise",
    "Runtime",
    "backbone_identity",
    "build_backbone",
    "cpu_computes_bf16",
    "cpu_int8_kernels",
    "identity_equivalent_runtime",
    "int8_reduce_range",
    "load_imagenet_classifier",
    "parse_backbone_spec",
    "resolve_runtime",
]
