"""How the frozen network runs: the runtimes (:data:`RUNTIMES`: eager, channels_last,
TorchScript, ``torch.compile``, ONNX Runtime in float32 or int8, OpenVINO in float32 or bfloat16),
the ONNX export and int8 quantisation behind them with their default calibration views, and the
probes of what this CPU computes (:func:`cpu_computes_bf16`, :func:`cpu_int8_kernels`)."""

from __future__ import annotations

import functools
import importlib
import io
import platform
import tempfile
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, cast

import numpy as np
import torch
from torch import nn

from models.errors import BackboneUnavailableError
from models.fusion import ViewFusion

_CALIBRATION_VIEWS: Final = 32
"""Inputs that calibrate static int8 when the caller gives none (:func:`_calibration_views`)."""
_CALIBRATION_NAME: Final = "shapes-v1"
"""Names that default calibration set in the feature identity; bump it when it changes."""
_CALIBRATION_SEED: Final = 12345


@dataclass(frozen=True)
class Runtime:
    """One way of executing the frozen network on CPU."""

    description: str
    changes_features: bool
    """True when the features differ beyond float rounding: the identity then names the runtime."""
    requires: str | None = None
    """The pip packages it needs beyond torch, for error messages."""


DEFAULT_RUNTIME: Final = "channels-last"
RUNTIMES: Final[dict[str, Runtime]] = {
    "eager": Runtime("torch eager, NCHW, under inference_mode", changes_features=False),
    "channels-last": Runtime(
        "torch eager, NHWC (channels_last) memory layout, under inference_mode",
        changes_features=False,
    ),
    "torchscript": Runtime(
        "torch.jit.trace + torch.jit.freeze + optimize_for_inference (channels_last)",
        changes_features=False,
    ),
    "compile": Runtime(
        "torch.compile (inductor, C++ code generated at build time; minutes on 2 cores)",
        changes_features=False,
    ),
    "onnxruntime": Runtime(
        "ONNX Runtime CPU session, float32, exported at build time from the loaded module",
        changes_features=False,
        requires="onnxruntime onnx",
    ),
    "onnxruntime-int8-dynamic": Runtime(
        "ONNX Runtime, int8 weights with dynamically quantised activations (ConvInteger)",
        changes_features=True,
        requires="onnxruntime onnx",
    ),
    "onnxruntime-int8-static": Runtime(
        "ONNX Runtime, int8 QDQ weights and activations, calibrated on the given views "
        "(by default the views of rendered synthetic shapes: _calibration_views)",
        changes_features=True,
        requires="onnxruntime onnx",
    ),
    "openvino": Runtime(
        "OpenVINO CPU plugin, float32 inference precision, compiled from the same ONNX export",
        changes_features=False,
        requires="openvino onnx",
    ),
    "openvino-bf16": Runtime(
        "OpenVINO CPU plugin, bfloat16 inference precision (AMX / AVX-512 BF16 CPUs only)",
        changes_features=True,
        requires="openvino onnx",
    ),
}
"""Runtime name -> what it is. torch's own dynamic int8 (``quantize_dynamic``) only replaces
nn.Linear/LSTM, of which the convolutional feature extractors have none, so int8 here means ONNX
Runtime's quantiser."""


AUTO_RUNTIME: Final = "auto"
"""Not a runtime but a choice of one: :func:`resolve_runtime`."""


def resolve_runtime(runtime: str | None) -> str | None:
    """``runtime``, with "auto" resolved for this machine (anything else is returned as is).

    "auto" is "openvino-bf16" where OpenVINO is installed and the CPU computes bfloat16 (AMX or
    AVX-512 BF16; about twice as fast as float32 for three views per triplet,
    docs/benchmarks.md), and
    "onnxruntime" (float32) elsewhere. The two compute different features (different
    identities), so a fleet whose machines differ must name one runtime for all of them.
    """
    if runtime != AUTO_RUNTIME:
        return runtime
    return "openvino-bf16" if cpu_computes_bf16() else "onnxruntime"


@functools.cache
def cpu_computes_bf16() -> bool:
    """Whether OpenVINO is installed and this CPU computes bfloat16 (what "openvino-bf16"
    needs and "auto" looks for)."""
    try:
        import openvino as ov
    except ImportError:
        return False
    try:
        capabilities = ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")
    except Exception:  # no CPU plugin on this build: OpenVINO cannot run here at all
        return False
    return "BF16" in capabilities


@functools.cache
def cpu_int8_kernels() -> str:
    """How ONNX Runtime's int8 convolutions add up products on this CPU, as named in the
    identity of static int8 features.

    "vnni" where an x86 CPU has AVX-512 VNNI or AVX-VNNI: exact 32-bit sums. "avx2" on other
    x86 CPUs: pairs of uint8 x int8 products are first summed in saturating 16 bits
    (VPMADDUBSW), so a large activation against a large weight can clip, and the features are
    not the ones a VNNI machine computes (ONNX Runtime's quantisation guide says as much).
    Elsewhere the machine name (``platform.machine()``), one class per architecture.
    """
    machine = platform.machine().lower()
    if machine not in ("x86_64", "amd64", "i386", "i686"):
        return machine or "unknown"
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as info:
            flags = next((line for line in info if line.startswith("flags")), "").split()
    except OSError:
        return "avx2"  # cannot tell: assume the saturating kind, the one that differs
    return "vnni" if {"avx512_vnni", "avx_vnni"} & set(flags) else "avx2"


def int8_reduce_range(kernels: str) -> bool:
    """Whether static int8 quantises its weights to 7 bits (ONNX Runtime's ``reduce_range``)
    on CPUs of this :func:`cpu_int8_kernels` class: on "avx2", where a pair of uint8 x int8
    products is summed in saturating 16 bits, 7-bit weights keep every pair sum in range
    (255 x 64 x 2 < 32768). Measured on an AVX2-only CPU (`docs/bench/int8_weight_range.py`):
    the lowest cosine of a COIL-100 test triplet's features to fp32 rose from
    0.80 with 8-bit weights to 0.94. VNNI and other classes sum exactly and keep 8 bits."""
    return kernels == "avx2"


def _unknown_runtime(runtime: str) -> BackboneUnavailableError:
    known = ", ".join((AUTO_RUNTIME, *RUNTIMES))
    return BackboneUnavailableError(f"unknown backbone runtime {runtime!r}; known: {known}")


def identity_equivalent_runtime(runtime: str) -> str:
    """The cheapest-to-build runtime whose features (and identity) equal ``runtime``'s.

    For processes that need the identity but never embed (the learning worker): float runtimes
    all share the eager identity, so they need not pay an ONNX export or a compilation.
    "auto" is resolved first (:func:`resolve_runtime`).
    """
    runtime = resolve_runtime(runtime) or DEFAULT_RUNTIME
    if runtime not in RUNTIMES:
        raise _unknown_runtime(runtime)
    return runtime if RUNTIMES[runtime].changes_features else DEFAULT_RUNTIME


def runtime_forward(
    network: nn.Module,
    runtime: str,
    *,
    name: str,
    image_size: int,
    calibration: torch.Tensor | None,
    fusion: ViewFusion,
) -> Callable[[torch.Tensor], np.ndarray]:
    """The function (B, 3, S, S) NCHW float32 -> (B, feature_dim) array for ``runtime``.

    ``network`` is the frozen module (already channels_last for the channels-last runtimes);
    ``name`` is the backbone's, for messages; ``calibration`` and ``fusion`` are used by
    static int8 (:func:`_quantize_onnx`).
    """
    net = network
    probe = torch.zeros(1, 3, image_size, image_size)
    if runtime == "eager":
        return lambda x: net(x).numpy()
    if runtime in ("channels-last", "torchscript", "compile"):
        module: Callable[[torch.Tensor], torch.Tensor] = net
        if runtime == "torchscript":
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                example = probe.contiguous(memory_format=torch.channels_last)
                traced = torch.jit.trace(net, example)
                module = torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))
        elif runtime == "compile":
            module = cast(Callable[[torch.Tensor], torch.Tensor], torch.compile(net))

        def run_channels_last(x: torch.Tensor) -> np.ndarray:
            out: np.ndarray = module(x.contiguous(memory_format=torch.channels_last)).numpy()
            return out

        return run_channels_last
    if runtime.startswith("openvino"):
        return _openvino_model(network, runtime, name=name, image_size=image_size)
    return _onnxruntime_session(
        network,
        runtime,
        name=name,
        image_size=image_size,
        calibration=calibration,
        fusion=fusion,
    )


def _runtime_module(runtime: str, module: str, what: str) -> Any:
    """``import module`` for ``runtime``, or an error naming the packages to install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise BackboneUnavailableError(
            f"backbone runtime {runtime!r} needs {what}: pip install {RUNTIMES[runtime].requires}"
        ) from exc


def _openvino_model(
    network: nn.Module, runtime: str, *, name: str, image_size: int
) -> Callable[[torch.Tensor], np.ndarray]:
    """An OpenVINO compiled model of the ONNX export; one infer request per calling thread.

    bfloat16 is only what the runtime's name says where the CPU computes it: elsewhere
    OpenVINO would silently fall back to float32 and the identity would lie, so building
    "openvino-bf16" on such a CPU raises :class:`BackboneUnavailableError`.
    """
    ov = _runtime_module(runtime, "openvino", "OpenVINO")
    precision = "bf16" if runtime == "openvino-bf16" else "f32"
    if precision == "bf16" and not cpu_computes_bf16():
        raise BackboneUnavailableError(
            "backbone runtime 'openvino-bf16' needs a CPU with bfloat16 instructions "
            "(AMX or AVX-512 BF16), which this one lacks; use 'onnxruntime' or 'openvino'"
        )
    model = _export_onnx(network, image_size, runtime)
    core = ov.Core()
    try:
        # ONNX Runtime's threads follow torch's setting, and so do OpenVINO's.
        compiled = core.compile_model(
            core.read_model(model=model, weights=b""),
            "CPU",
            {
                "INFERENCE_NUM_THREADS": torch.get_num_threads(),
                "INFERENCE_PRECISION_HINT": precision,
                "PERFORMANCE_HINT": "LATENCY",
            },
        )
    except Exception as exc:  # OpenVINO raises RuntimeError subclasses on a bad graph
        raise BackboneUnavailableError(
            f"OpenVINO cannot compile the exported {name}: {exc}"
        ) from exc
    requests = threading.local()

    def run_request(x: torch.Tensor) -> np.ndarray:
        request = getattr(requests, "request", None)
        if request is None:
            request = requests.request = compiled.create_infer_request()
        out = request.infer({0: np.ascontiguousarray(x.numpy())})[0]
        # The output tensor is the request's own buffer, overwritten by its next call.
        return np.array(out, dtype=np.float32, copy=True)

    return run_request


def _onnxruntime_session(
    network: nn.Module,
    runtime: str,
    *,
    name: str,
    image_size: int,
    calibration: torch.Tensor | None,
    fusion: ViewFusion,
) -> Callable[[torch.Tensor], np.ndarray]:
    ort = _runtime_module(runtime, "onnxruntime", "ONNX Runtime")
    model = _export_onnx(network, image_size, runtime)
    if runtime != "onnxruntime":
        model = _quantize_onnx(model, runtime, calibration, image_size, fusion)
    options = ort.SessionOptions()
    # ORT sizes its own thread pool; follow torch's setting so num_threads means the same.
    options.intra_op_num_threads = torch.get_num_threads()
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # No spin-waiting between calls: on 2 shared cores (API threads, the learning worker)
    # spinning doubled the CPU time per call (1.0 vs 0.54 s for 60 single-triplet calls).
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # ORT raises its own exception types on a bad graph
        raise BackboneUnavailableError(
            f"ONNX Runtime cannot load the exported {name}: {exc}"
        ) from exc
    input_name = session.get_inputs()[0].name

    def run_session(x: torch.Tensor) -> np.ndarray:
        out = session.run(None, {input_name: np.ascontiguousarray(x.numpy())})[0]
        return np.asarray(out, dtype=np.float32)

    return run_session


def _export_onnx(network: nn.Module, image_size: int, runtime: str) -> bytes:
    """The network as an ONNX model (bytes) with a dynamic batch axis, from the loaded weights."""
    probe = torch.zeros(1, 3, image_size, image_size)
    buffer = io.BytesIO()
    try:
        with warnings.catch_warnings():
            # The TorchScript-based exporter is deprecated in favour of dynamo=True, which needs
            # onnxscript; it is what works with the pinned torch and no extra packages.
            warnings.simplefilter("ignore")
            torch.onnx.export(
                network.to(memory_format=torch.contiguous_format),  # type: ignore[call-overload]
                (probe,),
                buffer,  # type: ignore[arg-type]  # the TorchScript exporter takes file objects
                dynamo=False,
                input_names=["views"],
                output_names=["features"],
                dynamic_axes={"views": {0: "batch"}, "features": {0: "batch"}},
                opset_version=17,
            )
    except Exception as exc:  # the exporter raises many types; all mean "cannot export"
        raise BackboneUnavailableError(
            f"cannot export the backbone to ONNX for runtime {runtime!r}: {exc}; "
            f"pip install {RUNTIMES[runtime].requires}, or use another runtime"
        ) from exc
    return buffer.getvalue()


def _calibration_views(image_size: int, fusion: ViewFusion) -> torch.Tensor:
    """The inputs (32, 3, S, S) that calibrate static int8 when the caller gives none.

    The views of rendered synthetic shapes (:mod:`models.evaluation.synthetic`, instances that
    its datasets never use), through ``fusion``, so each input looks like what the service
    feeds the network: deterministic, nothing downloaded, no user data. Calibrated on them
    instead of uniform random views, per-view int8 features of COIL-100's test viewpoints came
    within a lowest cosine of 0.977 of float32's instead of 0.916, as close as when calibrated
    on COIL-100's training views (docs/evaluation/ablation.md).
    """
    from models.evaluation.synthetic import FAMILIES, instance_points
    from models.views import ViewTriplet

    per_triplet = fusion.views_per_triplet
    count = -(-_CALIBRATION_VIEWS // per_triplet)
    families = list(FAMILIES)
    triplets = [
        ViewTriplet.from_points(
            instance_points(families[i % len(families)], 900 + i, 0, _CALIBRATION_SEED),
            image_size=image_size,
        )
        for i in range(count)
    ]
    views = fusion.batch(triplets).reshape(-1, 3, image_size, image_size)
    return views[:_CALIBRATION_VIEWS]


def _quantize_onnx(
    model: bytes,
    runtime: str,
    calibration: torch.Tensor | None,
    image_size: int,
    fusion: ViewFusion,
) -> bytes:
    """int8 version of an exported model (ORT's quantiser works on files, hence the tempdir)."""
    try:
        from onnxruntime import quantization as oq
    except ImportError as exc:
        raise BackboneUnavailableError(
            f"backbone runtime {runtime!r} needs: pip install {RUNTIMES[runtime].requires}"
        ) from exc
    with tempfile.TemporaryDirectory(prefix="den3d-onnx-") as tmp:
        plain, prepared, quantized = (Path(tmp) / n for n in ("f.onnx", "p.onnx", "q.onnx"))
        plain.write_bytes(model)
        oq.quant_pre_process(str(plain), str(prepared))
        if runtime == "onnxruntime-int8-dynamic":
            oq.quantize_dynamic(str(prepared), str(quantized), weight_type=oq.QuantType.QUInt8)
        else:
            if calibration is None:
                calibration = _calibration_views(image_size, fusion)
            views = calibration.detach().float().contiguous().numpy()

            class Views(oq.CalibrationDataReader):
                def __init__(self) -> None:
                    self.items = iter([{"views": views[i : i + 1]} for i in range(len(views))])

                def get_next(self) -> dict[str, np.ndarray] | None:
                    return next(self.items, None)

            oq.quantize_static(
                str(prepared),
                str(quantized),
                Views(),
                quant_format=oq.QuantFormat.QDQ,
                per_channel=True,
                activation_type=oq.QuantType.QUInt8,
                weight_type=oq.QuantType.QInt8,
                reduce_range=int8_reduce_range(cpu_int8_kernels()),
            )
        return quantized.read_bytes()
