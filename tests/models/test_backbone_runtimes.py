"""Backbone runtimes: float ones compute eager's features (same identity), int8 ones do not."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch

from models.backbone import (
    DEFAULT_RUNTIME,
    RUNTIMES,
    Backbone,
    _calibration_views,
    backbone_identity,
    build_backbone,
    cpu_computes_bf16,
    cpu_int8_kernels,
    identity_equivalent_runtime,
    int8_reduce_range,
    resolve_runtime,
)
from models.errors import BackboneUnavailableError, InvalidInputError
from models.fusion import ViewFusion
from models.views import ViewTriplet, stack_tensors

PREPROCESSING = "test-views-v1:size=128"
KERNELS = cpu_int8_kernels() + (":weights=int7" if int8_reduce_range(cpu_int8_kernels()) else "")
"""The kernel part of this CPU's static int8 identity."""


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # shared cores: see tests/models/test_backbone.py
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def eager() -> Backbone:
    return build_backbone(preprocessing=PREPROCESSING, runtime="eager")


def views(n: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, 128, 128, generator=gen) * 2 - 1


@pytest.mark.parametrize("runtime", ["channels-last", "torchscript", "onnxruntime", "openvino"])
def test_float_runtimes_give_eager_features_and_identity(eager: Backbone, runtime: str) -> None:
    bb = build_backbone(preprocessing=PREPROCESSING, runtime=runtime, batch_size=2)
    x = views(5, seed=3)  # 5 with batch_size 2: chunks of 2, 2, 1 (dynamic batch axis)
    np.testing.assert_allclose(bb.embed(x), eager.embed(x), rtol=1e-4, atol=1e-4)
    assert bb.identity == eager.identity and bb.runtime == runtime
    assert bb.embed(torch.zeros(0, 3, 128, 128)).shape == (0, 1280)
    assert not RUNTIMES[runtime].changes_features


def test_static_int8_changes_the_features_and_so_the_identity(eager: Backbone) -> None:
    calibration = views(8, seed=4)
    bb = build_backbone(
        preprocessing=PREPROCESSING, runtime="onnxruntime-int8-static", calibration=calibration
    )
    x = views(3, seed=5)
    out = bb.embed(x)
    assert out.shape == (3, 1280) and out.dtype == np.float32 and np.isfinite(out).all()
    # Its own calibration views are named by their digest: other views, another function.
    assert bb.identity.startswith(
        f"{eager.identity}:runtime=onnxruntime-int8-static:calibration=sha256-"
    )
    assert not np.allclose(out, eager.embed(x), atol=1e-3)  # hence the identity change


def test_static_int8_calibrates_on_rendered_shapes_by_default(eager: Backbone) -> None:
    bb = build_backbone(preprocessing=PREPROCESSING, runtime="onnxruntime-int8-static")
    assert bb.identity == (
        f"{eager.identity}:runtime=onnxruntime-int8-static:calibration=shapes-v1:kernels={KERNELS}"
    )
    # The default calibration views are real rendered inputs (depth views of shapes, mostly
    # background), deterministic, and what the fusion feeds the network.
    calibration = _calibration_views(128, bb.fusion)
    assert calibration.shape == (32, 3, 128, 128)
    assert torch.equal(calibration, _calibration_views(128, bb.fusion))
    assert float(calibration.min()) == -1.0 and float(calibration.max()) > 0.5
    per_view = _calibration_views(128, ViewFusion("per-view-max-colour"))
    assert per_view.shape == (32, 3, 128, 128)
    assert torch.equal(per_view[:, 0], per_view[:, 1])  # a grey view copied to 3 channels
    # Closer to float32 than the random views int8 used to be calibrated on.
    x = torch.stack([stack_tensors([t])[0] for t in rendered_triplets(4)])
    rand = build_backbone(
        preprocessing=PREPROCESSING,
        runtime="onnxruntime-int8-static",
        calibration=torch.rand(32, 3, 128, 128, generator=torch.Generator().manual_seed(0)) * 2 - 1,
    )
    ref = eager.embed(x)
    assert cosine(bb.embed(x), ref).mean() > cosine(rand.embed(x), ref).mean()


def test_int8_kernels_name_the_integer_arithmetic_of_this_cpu(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import models.backbone.runtimes as backbone

    def kernels(machine: str, flags: str | None) -> str:
        cpuinfo = tmp_path / "cpuinfo"
        if flags is None:
            cpuinfo.unlink(missing_ok=True)
        else:
            cpuinfo.write_text(f"processor\t: 0\nflags\t\t: {flags}\n")
        real_open = open
        monkeypatch.setattr(backbone.platform, "machine", lambda: machine)
        monkeypatch.setattr(
            "builtins.open",
            lambda path, *a, **k: real_open(cpuinfo if path == "/proc/cpuinfo" else path, *a, **k),
        )
        backbone.cpu_int8_kernels.cache_clear()
        try:
            return backbone.cpu_int8_kernels()
        finally:
            monkeypatch.undo()
            backbone.cpu_int8_kernels.cache_clear()

    assert kernels("x86_64", "fpu avx2 avx512f avx512_vnni") == "vnni"
    assert kernels("x86_64", "fpu avx2 avx_vnni") == "vnni"
    assert kernels("x86_64", "fpu avx2 avx512f avx512bw") == "avx2"  # saturating pairs
    assert kernels("x86_64", None) == "avx2"  # unknown: the kind that differs
    assert kernels("aarch64", None) == "aarch64"


def test_int8_weights_are_7_bit_where_pair_sums_saturate(monkeypatch: pytest.MonkeyPatch) -> None:
    """On "avx2" CPUs static int8 asks the quantiser for 7-bit weights, so that a pair of
    uint8 x int8 products (summed in saturating 16 bits there) stays in range, and the identity
    says so; VNNI and other CPUs keep 8-bit weights and the bare kernel name."""
    from onnxruntime import quantization as oq

    import models.backbone as backbone
    from models.backbone import runtimes

    assert [int8_reduce_range(k) for k in ("avx2", "vnni", "aarch64")] == [True, False, False]
    assert 255 * 64 * 2 < 2**15 <= 255 * 128 * 2  # why 7 bits suffice and 8 do not
    seen: list[bool] = []
    real = oq.quantize_static

    def spy(*args: object, **kwargs: object) -> None:
        seen.append(bool(kwargs.get("reduce_range")))
        real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(oq, "quantize_static", spy)
    for name in ("avx2", "vnni"):
        monkeypatch.setattr(runtimes, "cpu_int8_kernels", lambda name=name: name)
        bb = build_backbone(
            preprocessing=PREPROCESSING,
            runtime="onnxruntime-int8-static",
            calibration=views(4, seed=6),
        )
        suffix = ":kernels=avx2:weights=int7" if name == "avx2" else ":kernels=vnni"
        assert bb.identity.endswith(suffix)
        assert backbone._runtime_identity("onnxruntime-int8-static").endswith(suffix)
    assert seen == [True, False]


def rendered_triplets(n: int) -> list[ViewTriplet]:
    from models.evaluation.synthetic import FAMILIES, instance_points

    families = list(FAMILIES)[-n:]  # other shapes than the calibration's first ones
    return [ViewTriplet.from_points(instance_points(f, 7, 1), image_size=128) for f in families]


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))


@pytest.mark.skipif(not cpu_computes_bf16(), reason="this CPU has no bfloat16 instructions")
def test_openvino_bf16_is_close_to_float32_but_a_different_identity(eager: Backbone) -> None:
    bb = build_backbone(preprocessing=PREPROCESSING, runtime="openvino-bf16", batch_size=2)
    x = views(5, seed=6)
    out, ref = bb.embed(x), eager.embed(x)
    assert out.shape == (5, 1280) and out.dtype == np.float32 and np.isfinite(out).all()
    cosine = np.sum(out * ref, axis=1) / np.linalg.norm(out, axis=1) / np.linalg.norm(ref, axis=1)
    assert cosine.min() > 0.99  # bfloat16 rounding, not another function
    assert not np.allclose(out, ref, atol=1e-3)  # but more than float32 rounding: the identity
    assert bb.identity == f"{eager.identity}:runtime=openvino-bf16"
    assert identity_equivalent_runtime("openvino-bf16") == "openvino-bf16"


def test_openvino_threads_each_get_their_own_request() -> None:
    bb = build_backbone(preprocessing=PREPROCESSING, runtime="openvino")
    inputs = [views(2, seed=10 + i) for i in range(4)]
    alone = [bb.embed(x) for x in inputs]
    with ThreadPoolExecutor(4) as pool:
        together = list(pool.map(bb.embed, inputs * 3))
    for i, out in enumerate(together):
        np.testing.assert_allclose(out, alone[i % 4], rtol=1e-5, atol=1e-5)


def test_openvino_bf16_refuses_a_cpu_without_bf16(monkeypatch: pytest.MonkeyPatch) -> None:
    import openvino as ov

    from models import backbone

    real = ov.Core.get_property

    def no_bf16(self: ov.Core, device: str, name: str) -> object:
        value = real(self, device, name)
        return [v for v in value if v != "BF16"] if name == "OPTIMIZATION_CAPABILITIES" else value

    monkeypatch.setattr(ov.Core, "get_property", no_bf16)
    backbone.cpu_computes_bf16.cache_clear()  # asks the (patched) CPU plugin again
    try:
        assert not cpu_computes_bf16()
        with pytest.raises(BackboneUnavailableError, match="needs a CPU with bfloat16"):
            build_backbone(preprocessing=PREPROCESSING, runtime="openvino-bf16")
    finally:
        backbone.cpu_computes_bf16.cache_clear()


def test_auto_is_bf16_only_where_the_cpu_computes_it(monkeypatch: pytest.MonkeyPatch) -> None:
    from models.backbone import runtimes

    for has_bf16, expected in ((True, "openvino-bf16"), (False, "onnxruntime")):
        monkeypatch.setattr(runtimes, "cpu_computes_bf16", lambda has=has_bf16: has)
        assert resolve_runtime("auto") == expected
        assert identity_equivalent_runtime("auto") == identity_equivalent_runtime(expected)
        identity, _ = backbone_identity(preprocessing=PREPROCESSING, runtime="auto")
        assert identity == backbone_identity(preprocessing=PREPROCESSING, runtime=expected)[0]
    assert resolve_runtime("onnxruntime") == "onnxruntime" and resolve_runtime(None) is None


def test_auto_without_openvino_is_float32_onnxruntime(monkeypatch: pytest.MonkeyPatch) -> None:
    from models import backbone

    monkeypatch.setitem(sys.modules, "openvino", None)
    backbone.cpu_computes_bf16.cache_clear()
    try:
        assert resolve_runtime("auto") == "onnxruntime"
    finally:
        backbone.cpu_computes_bf16.cache_clear()


def test_missing_openvino_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "openvino", None)
    with pytest.raises(BackboneUnavailableError, match="pip install openvino onnx"):
        build_backbone(preprocessing=PREPROCESSING, runtime="openvino")


def test_default_and_legacy_channels_last_flag() -> None:
    assert DEFAULT_RUNTIME == "channels-last"
    bb = build_backbone(preprocessing=PREPROCESSING)
    assert bb.runtime == "channels-last" and bb.channels_last
    plain = build_backbone(preprocessing=PREPROCESSING, channels_last=False)
    assert plain.runtime == "eager" and not plain.channels_last


def test_unknown_runtime_is_explained() -> None:
    with pytest.raises(
        BackboneUnavailableError,
        match=r"unknown backbone runtime 'tensorrt'.*"
        r"onnxruntime",
    ):
        build_backbone(preprocessing=PREPROCESSING, runtime="tensorrt")
    with pytest.raises(BackboneUnavailableError, match="unknown backbone runtime"):
        identity_equivalent_runtime("tensorrt")


def test_identity_equivalent_runtime_avoids_exports_only_when_features_are_equal() -> None:
    assert identity_equivalent_runtime("onnxruntime") == DEFAULT_RUNTIME
    assert identity_equivalent_runtime("compile") == DEFAULT_RUNTIME
    assert identity_equivalent_runtime("onnxruntime-int8-static") == "onnxruntime-int8-static"


def test_missing_onnxruntime_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import now raises ImportError
    with pytest.raises(BackboneUnavailableError, match="pip install onnxruntime onnx"):
        build_backbone(preprocessing=PREPROCESSING, runtime="onnxruntime")


def test_backbone_identity_matches_a_built_backbone_without_building_one(eager: Backbone) -> None:
    assert backbone_identity(preprocessing=PREPROCESSING) == (eager.identity, 1280)
    assert backbone_identity(preprocessing=PREPROCESSING, runtime="onnxruntime") == (
        eager.identity,
        1280,
    )
    int8, _ = backbone_identity(preprocessing=PREPROCESSING, runtime="onnxruntime-int8-static")
    assert int8 == (
        f"{eager.identity}:runtime=onnxruntime-int8-static:calibration=shapes-v1:kernels={KERNELS}"
    )
    default, _ = backbone_identity()  # views' preprocessing identity, as build_backbone
    assert default == build_backbone(runtime="eager").identity
    with pytest.raises(BackboneUnavailableError, match="unknown backbone runtime"):
        backbone_identity(runtime="tensorrt")
    with pytest.raises(BackboneUnavailableError, match="unknown backbone"):
        backbone_identity("resnet50")


def per_view_triplets(n: int, seed: int) -> list[ViewTriplet]:
    rng = np.random.default_rng(seed)
    return [
        ViewTriplet(
            views=rng.integers(0, 256, (3, 128, 128), dtype=np.uint8),
            image_size=128,
            colour=rng.integers(0, 256, (3, 128, 128, 3), dtype=np.uint8),
        )
        for _ in range(n)
    ]


@pytest.mark.parametrize("runtime", ["eager", "onnxruntime"])
def test_per_view_fusion_embeds_3n_views_in_one_call_and_pools_them(
    eager: Backbone, runtime: str
) -> None:
    """5 triplets = 15 views through one embed call (chunks of 4: 4, 4, 4, 3 on ONNX's dynamic
    batch axis), max-pooled per triplet, equal to embedding each view alone."""
    bb = build_backbone(runtime=runtime, batch_size=4, fusion="per-view-max-colour")
    triplets = per_view_triplets(5, seed=6)
    out = bb.embed_triplets(triplets)
    assert out.shape == (5, 1280) and out.dtype == np.float32
    for t, row in zip(triplets, out, strict=True):
        assert t.colour is not None
        singles = torch.from_numpy(np.moveaxis(t.colour, -1, 1).astype(np.float32) / 127.5 - 1)
        np.testing.assert_allclose(row, eager.embed(singles).max(axis=0), rtol=1e-4, atol=1e-4)
    assert "fuse=view-max" in bb.identity and "rgb=as-is" in bb.identity
    assert backbone_identity(runtime=runtime, fusion="per-view-max-colour")[0] == bb.identity
    with pytest.raises(InvalidInputError, match=r"\(B, 3, 3, 128, 128\)"):
        bb.embed_fused(torch.zeros(2, 1, 3, 128, 128))


def test_stacked_is_the_default_fusion_and_keeps_the_old_identity(eager: Backbone) -> None:
    stacked = build_backbone(runtime="eager")
    assert stacked.fusion.name == "stacked"
    assert backbone_identity(fusion="stacked") == backbone_identity()
    assert "order=v0,v1,v2" in stacked.identity and "fuse=" not in stacked.identity
    triplets = per_view_triplets(2, seed=7)
    np.testing.assert_allclose(
        stacked.embed_triplets(triplets), stacked.embed(stack_tensors(triplets)), atol=1e-6
    )
    with pytest.raises(BackboneUnavailableError, match="unknown view fusion"):
        build_backbone(fusion="per-view-median")
