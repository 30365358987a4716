"""Feature pipelines a process serves with: the configured one and, while an upgrade moves the
stored examples to it, the one the active version was learned with.

A head reads features of one identity (backbone weights, preprocessing, view fusion, runtime).
When today's settings name another pipeline than the active version's (a new default
``DEN3D_VIEW_FUSION``, an int8 runtime), today's code still builds that version's pipeline from
the same settings with another fusion or runtime: the API keeps answering with it while the
learning worker re-embeds the kept originals and learns a head on them
(service/learning/upgrade.py);
once such a head is active the old pipeline is released.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

from models.backbone import (
    RUNTIMES,
    Backbone,
    BackboneUnavailableError,
    backbone_identity,
    resolve_runtime,
)
from models.views import VIEW_FUSIONS
from service.runtime.batching import MicroBatcher
from service.settings import Settings

log = logging.getLogger("den3d.pipelines")


#: (backbone spec, image size, fusion, runtime) -> its feature identity (None: not buildable);
#: each one hashes the weights file, so an API process computes it once.
_IDENTITIES: dict[tuple[str, int, str, str | None], str | None] = {}


def _identity(settings: Settings, fusion: str, runtime: str | None) -> str | None:
    key = (settings.backbone, settings.image_size, fusion, runtime)
    if key not in _IDENTITIES:
        try:
            ident: str | None = backbone_identity(
                settings.backbone, image_size=settings.image_size, runtime=runtime, fusion=fusion
            )[0]
        except BackboneUnavailableError:
            ident = None
        _IDENTITIES[key] = ident
    return _IDENTITIES[key]


def pipeline_settings(settings: Settings, identity: str) -> Settings | None:
    """``settings`` with the view fusion (and, if need be, runtime) whose backbone computes
    features of ``identity``; None when none does (another backbone, weights or image size).

    The configured runtime is kept where it gives the same features as the one ``identity``
    names (every float runtime does), so the old pipeline runs as fast as the new one.
    """
    configured = resolve_runtime(settings.backbone_runtime)
    own = _identity(settings, settings.view_fusion, configured)
    if own is None or _weights(own) != _weights(identity):
        return None  # another backbone or weights file: no fusion or runtime makes it
    runtimes = [configured, *(r for r in RUNTIMES if r != configured)]
    for fusion in VIEW_FUSIONS:
        for runtime in runtimes:
            if _identity(settings, fusion, runtime) != identity:
                continue
            update: dict[str, object] = {"view_fusion": fusion}
            if runtime != configured:  # the configured runtime computes other features
                update["backbone_runtime"] = runtime
            return settings.model_copy(update=update)
    return None


def _weights(identity: str) -> str:
    """The part of a feature identity that names the network and its weights file."""
    return identity.split(":views-", 1)[0]


@dataclass(frozen=True)
class Pipeline:
    """A backbone other than the configured one and the micro-batcher its recognitions share."""

    backbone: Backbone
    batcher: MicroBatcher

    @property
    def identity(self) -> str:
        return self.backbone.identity


class ServingPipelines:
    """The pipelines of the versions this process serves other than the configured one."""

    def __init__(
        self,
        settings: Settings,
        configured: Backbone,
        *,
        build: Callable[[Settings], Backbone] | None = None,
    ) -> None:
        self._settings = settings
        self._configured = configured
        self._build = build or _build
        self._others: dict[str, Pipeline] = {}
        self._lock = threading.Lock()

    @property
    def configured(self) -> Backbone:
        return self._configured

    def for_identity(self, identity: str) -> Pipeline | None:
        """The pipeline computing ``identity``, built on first use; None if today's code
        cannot build it from these settings (or it is the configured one)."""
        if identity == self._configured.identity:
            return None
        with self._lock:
            if identity in self._others:
                return self._others[identity]
            variant = pipeline_settings(self._settings, identity)
            if variant is None:
                log.warning("no feature pipeline of these settings computes %r", identity)
                return None
            try:
                backbone = self._build(variant)
            except BackboneUnavailableError as exc:
                log.error("the active version's feature pipeline cannot be built: %s", exc)
                return None
            if backbone.identity != identity:
                return None
            s = self._settings
            pipeline = Pipeline(
                backbone,
                MicroBatcher(
                    backbone.embed_fused,
                    max_size=s.batch_max_size,
                    max_wait_ms=s.batch_max_wait_ms,
                ),
            )
            self._others[identity] = pipeline
        log.info(
            "serving the active version with its own feature pipeline (view fusion %s) until a "
            "head learned on %s is active",
            variant.view_fusion,
            self._settings.view_fusion,
        )
        return pipeline

    def release_except(self, identity: str | None) -> None:
        """Drop every pipeline but ``identity``'s (the active head no longer reads them)."""
        with self._lock:
            gone = [i for i in self._others if i != identity]
            released = [self._others.pop(i) for i in gone]
        for pipeline in released:
            pipeline.batcher.close()
            log.info("released the feature pipeline %s", pipeline.identity)

    def close(self) -> None:
        self.release_except(None)


def _build(settings: Settings) -> Backbone:
    from service.bootstrap import build_backbone

    return build_backbone(settings)
