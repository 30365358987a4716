"""The recognition runtime of the application core: recognize / teach / correct, callable from
REST, CLI and tests.

Routers parse HTTP into these calls; everything that decides something lives here or in the
database-only :mod:`service.runtime.catalog` (jobs, versions, categories) that this runtime holds,
every SQL statement lives in ``storage``, every learning step in ``models``.
"""

from __future__ import annotations

import hashlib
import logging
import re
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from models.backbone import Backbone
from models.den import validate_category_name
from models.errors import ImageDecodeError, LearningError
from models.views import ViewTriplet
from service.errors import Conflict, NotReadyError, Unavailable, Unprocessable
from service.faults import fault_point
from service.learning.upgrade import UpgradeStatus, upgrade_status
from service.runtime.batching import MicroBatcher
from service.runtime.catalog import Catalog, activate_version
from service.runtime.changes import ChangeDesk
from service.runtime.job_watch import JobWatch
from service.runtime.kept_views import (
    MONTAGE_MEDIA_TYPE,
    VIEWS_MEDIA_TYPE,
    pack_views,
    unpack_views,
)
from service.runtime.labels import find_lookalike
from service.runtime.labels import normalise as normalise_label
from service.runtime.pipelines import ServingPipelines
from service.runtime.recognition_log import RecognitionLog
from service.runtime.records import CategoryRecord, VersionDetail
from service.runtime.registry import HeadRegistry, LoadedHead
from service.runtime.shadow import ShadowScorer
from service.security.admission import Admission
from service.settings import Settings
from storage import (
    category_repository,
    example_repository,
    idempotency_repository,
    job_repository,
    model_repository,
)
from storage.errors import ConflictError, DuplicateRequestError, StorageError
from storage.example_repository import NewExample
from storage.features import encode_features

log = logging.getLogger("den3d.core")

LABEL_RE = re.compile(r"^[\w][\w .,'()+/-]*$", re.UNICODE)


def validate_label(label: str) -> str:
    """Labels: 1 to ``MAX_CATEGORY_NAME`` printable characters (``validate_category_name``),
    letters/digits first, no leading/trailing space.

    Returns the label NFC-normalised: the form it is stored and compared in.
    """
    label = normalise_label(label)
    try:
        validate_category_name(label)
    except LearningError as exc:
        raise Unprocessable(f"label: {exc}") from exc
    if not LABEL_RE.match(label):
        raise Unprocessable(
            "label: use letters, digits, spaces and . , ' ( ) + / - _ (starting with a letter "
            f"or digit); got {label!r}"
        )
    return label


def _refuse_lookalike(session: Session, label: str) -> None:
    """409 for a new label that only looks different from an existing category (labels.py).

    Checked in the teach transaction under a lock that serialises new names (the SQLite write
    lock; an advisory lock on PostgreSQL), so two racing look-alikes cannot both pass.
    """
    if category_repository.get_by_name(session, label) is not None:
        return
    category_repository.lock_new_names(session)  # no concurrent look-alike can slip past
    clash = find_lookalike(label, category_repository.list_names(session))
    if clash is not None:
        raise Conflict(
            f"label {label!r} looks like the existing category {clash!r} (same letters up to "
            f"case, width or look-alike characters): teach {clash!r}, or pick a clearly "
            "different name"
        )


@dataclass
class Scored:
    label: str
    score: float


@dataclass
class RecognitionResult:
    label: str
    confidence: float
    known: bool
    novelty: float | None
    novelty_threshold: float | None
    top_k: list[Scored]
    model_version: int
    recognition_id: str | None
    timings_ms: dict[str, float]


@dataclass
class TeachResult:
    job_id: str
    category: str
    examples_stored: int
    status_code: int = 202
    replayed: bool = False
    teach_id: str | None = None  # None: a replay of an answer stored before teaches had ids

    def body(self) -> dict[str, Any]:
        return {
            "job_id": self.job_id,
            "category": self.category,
            "examples_stored": self.examples_stored,
            "teach_id": self.teach_id,
        }


class AnswerWindow:
    """How often this process answered ``known: false`` over its last ``size`` recognitions:
    the "ask rate" the dashboard and ``/readyz`` show (per process, in memory)."""

    def __init__(self, size: int = 500, on_answer: Callable[[bool], None] | None = None) -> None:
        self._answers: deque[bool] = deque(maxlen=size)
        self._lock = threading.Lock()
        self.on_answer = on_answer  # a metrics counter (the composition root's)

    def record(self, known: bool) -> None:
        with self._lock:
            self._answers.append(known)
        if self.on_answer is not None:
            self.on_answer(known)

    def unknown_rate(self) -> tuple[int, float | None]:
        """(recognitions in the window, share of them answered unknown; None when empty)."""
        with self._lock:
            n = len(self._answers)
            unknown = n - sum(self._answers)
        return n, (unknown / n if n else None)


@dataclass(frozen=True)
class RuntimeParts:
    """What a :class:`Den3dService` works with besides the database, built once at start-up
    (:func:`service.bootstrap.build_service`, the composition root) and passed in."""

    catalog: Catalog
    admission: Admission
    """Recognitions in flight and the latency budget (503 when over)."""
    recognition_log: RecognitionLog
    """Stores each answer for ``correct`` (write-behind unless recognize must not answer
    without storing)."""
    batcher: MicroBatcher
    """Concurrent recognize requests share backbone calls (service/runtime/batching.py)."""
    answers: AnswerWindow
    shadow: ShadowScorer | None = None
    """Scores candidates on live recognitions (``shadow_fraction`` > 0)."""
    pipelines: ServingPipelines | None = None
    """Other pipelines than the backbone's the active head may read (an upgrade under way)."""


class Den3dService:
    """One API process's view of den3d: a backbone, the active head and the database (its
    :attr:`catalog` answers everything that needs no backbone)."""

    def __init__(
        self,
        settings: Settings,
        backbone: Backbone,
        session_factory: sessionmaker[Session],
        registry: HeadRegistry,
        parts: RuntimeParts,
    ) -> None:
        self.settings = settings
        self.backbone = backbone
        self.sessions = session_factory
        self.registry = registry
        self.catalog = parts.catalog
        self.pipelines = parts.pipelines
        self.admission = parts.admission
        self.recognition_log = parts.recognition_log
        self.batcher = parts.batcher
        self.answers = parts.answers
        self.shadow = parts.shadow
        self.changes = ChangeDesk(session_factory, validate_label)
        self.job_watch = JobWatch(self.catalog.finished_jobs)  # ?wait=true teaches and changes
        self._upgrade: tuple[float, tuple[int, str], UpgradeStatus | None] | None = None
        self._upgrade_lock = threading.Lock()

    def close(self) -> None:
        """Finish queued recognize work and stop the micro-batching and recognition threads."""
        self.batcher.close()
        if self.pipelines is not None:
            self.pipelines.close()
        self.recognition_log.close()

    @property
    def feature_identity(self) -> str:
        return self.backbone.identity

    # ------------------------------------------------------------------ input
    def triplet_from_images(self, images: Sequence[bytes]) -> ViewTriplet:
        """Decode three encoded views (domain errors name the bad view); their colour is kept
        when the backbone's view fusion reads it, or the active head's own pipeline's does."""
        loaded = self.registry.current
        pipeline = loaded.pipeline if loaded is not None else None
        return ViewTriplet.from_images(
            list(images),
            colour=self.backbone.fusion.colour
            or (pipeline is not None and pipeline.backbone.fusion.colour),
            image_size=self.settings.image_size,
            max_pixels=self.settings.max_image_pixels,
            max_bytes=self.settings.max_image_bytes,
            min_side=self.settings.min_view_side,
            max_aspect=self.settings.max_view_aspect,
        )

    def triplet_from_points(self, points: np.ndarray) -> ViewTriplet:
        """Render a segmented object's N x 3 points as three orthographic depth views."""
        return ViewTriplet.from_points(
            points,
            image_size=self.settings.image_size,
            min_points=self.settings.min_cloud_points,
            max_points=self.settings.max_cloud_points,
        )

    def embed(self, triplets: Sequence[ViewTriplet]) -> np.ndarray:
        return self.backbone.embed_triplets(list(triplets))

    # ------------------------------------------------------------------ recognize
    def recognize(
        self,
        triplet: ViewTriplet,
        *,
        top_k: int = 3,
        decode_ms: float = 0.0,
        originals: Sequence[bytes] | None = None,
    ) -> RecognitionResult:
        """``originals``: the client's encoded views, kept (not re-encoded) with the recognition
        when they are small enough (``recognition_keep_originals_max_bytes``)."""
        return self.recognize_many(
            [triplet], top_k=top_k, decode_ms=decode_ms, originals=[originals]
        )[0]

    def recognize_many(
        self,
        triplets: Sequence[ViewTriplet],
        *,
        top_k: int = 3,
        decode_ms: float = 0.0,
        originals: Sequence[Sequence[bytes] | None] | None = None,
    ) -> list[RecognitionResult]:
        """Several objects (one camera frame's) through one backbone call, answered in order."""
        if not 1 <= top_k <= self.settings.max_top_k:
            raise Unprocessable(f"top_k must be between 1 and {self.settings.max_top_k}")
        loaded = self.registry.current
        if loaded is None:
            raise NotReadyError(self.not_ready_message())
        if not triplets:
            return []
        # The active head's own pipeline: another than the configured one while an upgrade
        # re-embeds the stored examples (service/learning/upgrade.py).
        pipeline = loaded.pipeline
        backbone = pipeline.backbone if pipeline is not None else self.backbone
        batcher = pipeline.batcher if pipeline is not None else self.batcher
        features, batch = batcher.embed(backbone.fusion.batch(list(triplets)))
        t1 = time.perf_counter()
        probs_all = loaded.head.predict(features)
        t2 = time.perf_counter()
        scores = loaded.novelty.score(features) if loaded.novelty is not None else None
        t_novelty = time.perf_counter()
        head_ms, novelty_ms = (t2 - t1) * 1000, (t_novelty - t2) * 1000
        cats = loaded.head.categories
        limit = self.settings.recognition_keep_originals_max_bytes
        results = []
        for i, (triplet, probs) in enumerate(zip(triplets, probs_all, strict=True)):
            t_item = time.perf_counter()
            order = np.argsort(-probs)
            best = int(order[0])
            confidence = float(probs[best])
            known, novelty, threshold = self._known(
                loaded, confidence, float(scores[i]) if scores is not None else None
            )
            self.answers.record(known)
            kept = originals[i] if originals is not None else None
            if kept is not None and sum(len(o) for o in kept) > limit:
                kept = None  # a large upload: keep the small montage of what was used
            rec_id = self._remember(
                features[i],
                triplet,
                cats[best],
                confidence,
                loaded.version,
                known=known,
                originals=kept,
                feature_identity=backbone.identity,
            )
            results.append(
                RecognitionResult(
                    label=cats[best],
                    confidence=confidence,
                    known=known,
                    novelty=novelty,
                    novelty_threshold=threshold,
                    top_k=[Scored(cats[int(j)], float(probs[int(j)])) for j in order[:top_k]],
                    model_version=loaded.version,
                    recognition_id=rec_id,
                    timings_ms={
                        "decode": round(decode_ms, 3),
                        # embed: the backbone call this request's views went through (shared
                        # by its batch); batch_queue: waiting for that call to start.
                        "embed": round(batch.embed_ms, 3),
                        "batch_queue": round(batch.queue_ms, 3),
                        "batch_size": batch.batch_size,
                        "head": round(head_ms, 3),
                        "novelty": round(novelty_ms, 3),
                        "store": round((time.perf_counter() - t_item) * 1000, 3),
                    },
                )
            )
        return results

    def _known(
        self, loaded: LoadedHead, confidence: float, score: float | None
    ) -> tuple[bool, float | None, float | None]:
        """(known, novelty score, its threshold) of one answer: the version's novelty model
        decides; a version learned before novelty models existed, the confidence."""
        if loaded.novelty is not None and score is not None:
            return score <= loaded.novelty.threshold, score, loaded.novelty.threshold
        return confidence >= self.settings.rejection_threshold, None, None

    def not_ready_message(self) -> str:
        rejected = self.registry.last_error
        if rejected is not None and " rejected: " in rejected:
            return (
                f"{rejected}. The learning worker re-embeds the kept originals for this "
                "service's feature pipeline and learns a head on them; `den3d reembed` does "
                "the same by hand"
            )
        return self.catalog.not_ready_message()

    def upgrade(self) -> UpgradeStatus | None:
        """Where the move to the configured feature pipeline stands while the active version
        is served with its own; None when the active head reads the configured pipeline. Read
        at most every ``learning_refresh_s`` (``/readyz`` is polled)."""
        loaded = self.registry.current
        if loaded is None or loaded.pipeline is None:
            return None
        key = (loaded.version, loaded.pipeline.identity)
        now = time.monotonic()
        with self._upgrade_lock:
            cached = self._upgrade
            fresh = cached is not None and cached[1] == key
            if cached is not None and fresh and now - cached[0] < self.settings.learning_refresh_s:
                return cached[2]
            old_fusion = loaded.pipeline.backbone.fusion.name
            keep = (
                f"DEN3D_VIEW_FUSION={old_fusion}"
                if old_fusion != self.backbone.fusion.name
                else "DEN3D_BACKBONE_RUNTIME to the runtime it was learned with"
            )
            try:
                with self.sessions() as session:
                    status: UpgradeStatus | None = upgrade_status(
                        session,
                        serving_version=loaded.version,
                        serving_pipeline=loaded.pipeline.identity,
                        target_pipeline=self.feature_identity,
                        keep_setting=keep,
                    )
            except StorageError:
                status = cached[2] if cached is not None and fresh else None
            self._upgrade = (now, key, status)
        return status

    def _remember(
        self,
        features: np.ndarray,
        triplet: ViewTriplet,
        label: str,
        conf: float,
        version: int,
        *,
        known: bool | None = None,
        originals: Sequence[bytes] | None = None,
        feature_identity: str | None = None,
    ) -> str | None:
        """Keep the recognition for ``correct``; a database outage must not fail recognize."""
        if self.settings.serve_stale_on_db_error and not self.registry.db_ok:
            # The registry's last poll found the database down: answer now rather than wait
            # for a connect/lock timeout on every request (it polls again every version_poll_s).
            return None
        rec_id = self.recognition_log.submit(
            features,
            triplet,
            label=label,
            confidence=conf,
            model_version=version,
            feature_identity=feature_identity or self.feature_identity,
            known=known,
            originals=originals,
        )
        if rec_id is None and not self.settings.serve_stale_on_db_error:
            raise Unavailable(
                "database unavailable: recognize is configured not to answer without storing "
                "the recognition"
            )
        return rec_id

    # ------------------------------------------------------------------ teach
    def teach_views(
        self,
        label: str,
        examples: Sequence[Sequence[bytes]],
        *,
        idempotency_key: str | None = None,
        request_digest: str | None = None,
    ) -> TeachResult:
        """Teach ``label`` with view triplets (three encoded images each); their originals are
        kept so a new backbone can re-embed them. Replays the stored answer for a retried key."""
        triplets = [self.triplet_from_images(views) for views in examples]
        return self._store(
            validate_label(label),
            lambda: self.embed(triplets),
            [pack_views(views) for views in examples],
            source="teach",
            views_media_type=VIEWS_MEDIA_TYPE,
            idempotency_key=idempotency_key,
            request_digest=request_digest,
        )

    def teach_cloud(
        self,
        label: str,
        points: np.ndarray,
        *,
        idempotency_key: str | None = None,
        request_digest: str | None = None,
    ) -> TeachResult:
        """Teach ``label`` with one segmented object's N x 3 points; the three rendered depth
        views are what is kept for re-embedding (as for ``correct``)."""
        triplet = self.triplet_from_points(points)
        return self._store(
            validate_label(label),
            lambda: self.embed([triplet]),
            [triplet.to_png()],
            source="teach",
            views_media_type=MONTAGE_MEDIA_TYPE,
            idempotency_key=idempotency_key,
            request_digest=request_digest,
        )

    def correct(
        self,
        label: str,
        *,
        recognition_id: str | None = None,
        views: Sequence[bytes] | None = None,
        idempotency_key: str | None = None,
        request_digest: str | None = None,
    ) -> TeachResult:
        """Store a corrected example of ``label``: a kept recognition's features (by id), or
        the three encoded views sent again."""
        if (recognition_id is None) == (views is None):
            raise Unprocessable("send exactly one of recognition_id or views")
        if views is not None:
            triplet = self.triplet_from_images(views)
            return self._store(
                validate_label(label),
                lambda: self.embed([triplet]),
                [pack_views(views)],
                source="correct",
                views_media_type=VIEWS_MEDIA_TYPE,
                idempotency_key=idempotency_key,
                request_digest=request_digest,
            )
        assert recognition_id is not None
        label = validate_label(label)
        self.recognition_log.flush()  # what this process answered is stored before lookup
        kept = self.catalog.kept_recognition(recognition_id)

        def features() -> np.ndarray:
            return kept.features

        if kept.feature_identity != self.feature_identity:
            # Answered by the active version's own pipeline during an upgrade (or by another
            # backbone): its kept views are embedded with this service's pipeline instead.
            if kept.views_png is None:
                raise Conflict(
                    "that recognition was made with another feature pipeline and kept no "
                    "views; resend views"
                )
            views_kept = unpack_views(bytes(kept.views_png), kept.views_media_type)
            triplet = ViewTriplet.from_images(
                views_kept, colour=self.backbone.fusion.colour, image_size=self.settings.image_size
            )

            def features() -> np.ndarray:
                return self.embed([triplet])

        return self._store(
            label,
            features,
            [kept.views_png],
            source="correct",
            views_media_type=kept.views_media_type,
            idempotency_key=idempotency_key,
            request_digest=request_digest,
            recognition_id=recognition_id,
        )

    def _store(
        self,
        label: str,
        features: Callable[[], np.ndarray],
        views: Sequence[bytes | None],
        *,
        source: str,
        views_media_type: str,
        idempotency_key: str | None,
        request_digest: str | None,
        recognition_id: str | None = None,
    ) -> TeachResult:
        """The one store step of every teach: a validated ``label``, one kept original per
        example in ``views`` and their ``features`` (computed only when the request is not a
        replay) become durable examples and a queued learn job, in one transaction."""
        n = len(views)
        if not n:
            raise Unprocessable("teach needs at least one example")
        if n > self.settings.max_examples_per_request:
            raise Unprocessable(
                f"at most {self.settings.max_examples_per_request} examples per request, got {n}"
            )
        digest = request_digest or ""
        if idempotency_key is not None:
            replay = self._replay(idempotency_key, source, digest)
            if replay is not None:
                return replay
        feats = features()
        every = self.settings.holdout_every
        teach_id = str(uuid.uuid4())  # this request's examples, forgotten together if asked
        try:
            with self.sessions.begin() as session:
                _refuse_lookalike(session, label)
                category = category_repository.get_or_create(session, label)
                active = model_repository.get_active(session)
                job = job_repository.enqueue_learn_job(session, active.version if active else None)
                # Every ``holdout_every``-th example of a category is held out: candidates are
                # scored on it and no version trains on it (service/learning/gating.py).
                before = example_repository.live_count(session, category.id) if every else 0
                rows = [
                    NewExample(
                        features=encode_features(f),
                        feature_dim=int(f.shape[0]),
                        feature_identity=self.feature_identity,
                        source=source,
                        split="val" if every and (before + i + 1) % every == 0 else "train",
                        views=v,
                        views_media_type=views_media_type if v is not None else None,
                        idempotency_key=idempotency_key,
                        recognition_id=recognition_id,
                        teach_id=teach_id,
                    )
                    for i, (f, v) in enumerate(zip(feats, views, strict=True))
                ]
                example_repository.add_examples(session, category, rows)
                result = TeachResult(
                    job_id=str(job.id), category=label, examples_stored=n, teach_id=teach_id
                )
                if idempotency_key is not None:
                    idempotency_repository.save(
                        session,
                        key=idempotency_key,
                        scope=source,
                        request_sha256=digest,
                        response=result.body(),
                        status_code=202,
                    )
        except IntegrityError:
            # A concurrent request with the same key won the race: answer what it answered.
            if idempotency_key is not None:
                replay = self._replay(idempotency_key, source, digest)
                if replay is not None:
                    return replay
            raise
        except DuplicateRequestError as exc:
            return _replayed(exc.response, exc.status_code)
        except ConflictError as exc:
            raise Conflict(str(exc)) from exc
        fault_point("teach.committed")  # test-only (service/faults.py); a no-op in service
        return result

    def _replay(self, key: str, scope: str, digest: str) -> TeachResult | None:
        with self.sessions() as session:
            try:
                record = idempotency_repository.get(session, key, scope, digest)
            except ConflictError as exc:
                raise Conflict(
                    f"{exc}: an Idempotency-Key must not be reused for another request"
                ) from exc
            if record is None:
                return None
            return _replayed(record.response, record.status_code)

    # ------------------------------------------------------------------ read side
    def activate(self, version: int, by: str) -> VersionDetail:
        """Point the fleet at ``version``, after proving the head loads for this backbone."""
        detail = self.catalog.activate(
            version,
            by,
            feature_identity=self.feature_identity,
            feature_dim=self.backbone.feature_dim,
        )
        self.registry.refresh()
        return detail

    def model(self, version: int) -> VersionDetail:
        """A version's detail, with this process's shadow scores of it."""
        shadow = self.shadow.score(version) if self.shadow is not None else None
        return self.catalog.model(version, shadow=shadow)

    def categories(self) -> list[CategoryRecord]:
        """The catalog's categories with their output units in the loaded head."""
        loaded = self.registry.current
        index = {c: i for i, c in enumerate(loaded.head.categories)} if loaded else {}
        return self.catalog.categories(index)

    def recognition_png(self, recognition_id: str) -> bytes:
        self.recognition_log.flush()  # what this process answered is stored before lookup
        return self.catalog.recognition_png(recognition_id)


def _replayed(response: Any, status_code: int) -> TeachResult:
    """The answer a stored (or concurrently committed) request gave, as a replay."""
    body = dict(response)
    return TeachResult(
        job_id=body["job_id"],
        category=body["category"],
        examples_stored=int(body["examples_stored"]),
        status_code=int(status_code),
        replayed=True,
        teach_id=body.get("teach_id"),
    )


def request_digest(*parts: bytes | str) -> str:
    """SHA-256 over the request's meaningful parts (for idempotency comparison)."""
    h = hashlib.sha256()
    for p in parts:
        data = p.encode("utf-8") if isinstance(p, str) else p
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


__all__ = [
    "Den3dService",
    "ImageDecodeError",
    "RecognitionResult",
    "TeachResult",
    "activate_version",
    "request_digest",
]
