"""The active head of an API process: load, validate and warm a version, then swap atomically.

A recognize in flight keeps the :class:`LoadedHead` it read, so a swap never changes the head
under it. A version that fails to load is remembered and not retried in a loop; the old head
stays in service.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from models.den import DenHead
from models.errors import HeadFormatError
from models.novelty import NoveltyModel
from storage import model_repository
from storage.errors import StorageError

if TYPE_CHECKING:
    from service.runtime.pipelines import Pipeline, ServingPipelines

log = logging.getLogger("den3d.registry")


@dataclass(frozen=True)
class LoadedHead:
    version: int
    head: DenHead
    novelty: NoveltyModel | None = None  # None: a version learned before novelty existed
    #: The feature pipeline the head reads when it is not the configured one: a version learned
    #: before an upgrade changed the pipeline, served with its own until its successor is active.
    pipeline: Pipeline | None = None


def load_novelty(blob: bytes, sha256: str | None, head: DenHead) -> NoveltyModel:
    """Decode a version's novelty model and check it belongs to ``head``; HeadFormatError if not."""
    check_digest(blob, sha256)
    novelty = NoveltyModel.from_bytes(blob)
    if novelty.feature_dim != head.feature_dim or novelty.categories != list(head.categories):
        raise HeadFormatError("the novelty model does not match the head's categories/features")
    return novelty


def check_digest(blob: bytes, sha256: str | None) -> None:
    """HeadFormatError unless ``blob`` hashes to the digest recorded when it was stored.

    Catches a head damaged in storage (a bad disk, a half-copied restore, a hand-edited row)
    even where the damage leaves a well-formed safetensors file with different numbers.
    """
    if sha256 is not None and hashlib.sha256(blob).hexdigest() != sha256:
        raise HeadFormatError(
            "stored head bytes do not match their recorded SHA-256: the blob was damaged "
            "after it was written"
        )


def load_head(
    blob: bytes, *, feature_identity: str, feature_dim: int, sha256: str | None = None
) -> DenHead:
    """Decode and validate a head for this process's backbone; HeadFormatError if unusable.

    ``sha256`` (the digest stored with the version) is checked first when given.
    """
    check_digest(blob, sha256)
    head = DenHead.from_bytes(blob)
    if head.feature_dim != feature_dim:
        raise HeadFormatError(
            f"head expects {head.feature_dim}-d features, the backbone gives {feature_dim}"
        )
    if head.backbone_identity != feature_identity:
        raise HeadFormatError(
            "head was trained on features of another backbone/preprocessing "
            f"({head.backbone_identity!r}); this service uses {feature_identity!r}"
        )
    if not head.is_trained:
        raise HeadFormatError("head has fewer than two categories")
    # Warm (the first real request should not pay for lazy allocations) and check that the
    # weights give finite probabilities: NaN/inf weights parse fine and answer nonsense.
    probe = np.random.default_rng(0).standard_normal((2, feature_dim)).astype(np.float32)
    probe[0] = 0.0
    if not np.isfinite(head.predict(probe)).all():
        raise HeadFormatError("head weights give non-finite outputs (NaN or infinity)")
    return head


class HeadRegistry:
    """Holds the active head and follows the database's active-version pointer.

    With ``pipelines``, an active version of another feature pipeline that today's code still
    builds is served with that pipeline (service/runtime/pipelines.py) instead of being rejected;
    the
    pipelines the new head does not read are released when it is swapped in.
    """

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        *,
        feature_identity: str,
        feature_dim: int,
        poll_s: float,
        pipelines: ServingPipelines | None = None,
    ) -> None:
        self._sessions = session_factory
        self._pipelines = pipelines
        self._identity = feature_identity
        self._dim = feature_dim
        self._poll_s = poll_s
        self._current: LoadedHead | None = None
        self._rejected: set[int] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.last_error: str | None = None
        self.db_ok = False

    @property
    def current(self) -> LoadedHead | None:
        return self._current

    def refresh(self) -> bool:
        """Check the active pointer once; swap if it moved. Returns True when it swapped."""
        with self._lock:
            try:
                with self._sessions() as session:
                    active = model_repository.get_active(session)
                    if not self.db_ok and self.last_error is not None:
                        log.info("database reachable again")
                    self.db_ok = True
                    if active is None:
                        if self._current is not None:
                            log.warning("active version pointer is gone; keeping the loaded head")
                        return False
                    version = active.version
                    if self._current is not None and self._current.version == version:
                        return False
                    if version in self._rejected:
                        return False
                    row = model_repository.get_version(session, version)
                    blob, digest = bytes(row.head), row.head_sha256
                    head_identity = str(row.backbone_identity)
                    novelty_blob = None if row.novelty is None else bytes(row.novelty)
                    novelty_digest = row.novelty_sha256
            except StorageError as exc:
                if self.db_ok:
                    log.warning("database unavailable (%s); keeping the loaded head", exc)
                self.db_ok = False
                self.last_error = str(exc)
                return False
            identity, dim, pipeline = self._identity, self._dim, None
            if head_identity != self._identity and self._pipelines is not None:
                pipeline = self._pipelines.for_identity(head_identity)
                if pipeline is not None:
                    identity, dim = pipeline.identity, pipeline.backbone.feature_dim
            try:
                head = load_head(blob, feature_identity=identity, feature_dim=dim, sha256=digest)
                novelty = (
                    None
                    if novelty_blob is None
                    else load_novelty(novelty_blob, novelty_digest, head)
                )
            except HeadFormatError as exc:
                self._rejected.add(version)
                self.last_error = f"version {version} rejected: {exc}"
                log.error("not activating version %s: %s", version, exc)
                return False
            old = self._current.version if self._current else None
            self._current = LoadedHead(version, head, novelty, pipeline)
            self.last_error = None
            if self._pipelines is not None:
                self._pipelines.release_except(identity)
            log.info("active head %s -> %s (%d categories)", old, version, head.num_categories)
            return True

    def start(self) -> None:
        """Follow the pointer in a daemon thread every ``poll_s`` seconds."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="den3d-registry", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def _run(self) -> None:
        while not self._stop.wait(self._poll_s):
            try:
                self.refresh()
            except Exception:  # a poller that dies silently would freeze the version
                log.exception("registry refresh failed")
