"""Write-behind storage of recognitions: recognize answers first, one thread stores afterwards.

Every recognition is kept (features, the views, label, confidence, version) so a client can
``correct`` it by id later. The views are the client's encoded originals as they came when they
are small (service/runtime/kept_views.py: nothing to encode), else a PNG montage of the preprocessed
views. Encoding a montage and one INSERT transaction are a sizeable share of a recognize request's
time, and the robot does not need them before its answer. So the request only
queues the row (with the UUID it returns) and a single writer thread stores whatever is queued
in one transaction: under load many rows per commit.

What this changes for clients, and why it is safe:

* ``correct`` / ``GET /v1/recognitions/{id}/views.png`` in the same process first wait for
  the queue to drain (:meth:`RecognitionLog.flush`), so recognize-then-correct always finds
  the row; another API process sees it a few milliseconds later.
* A crash loses at most the queued rows (milliseconds of recognitions); ``correct`` by such an
  id answers 404 "unknown or expired; send the views instead", as for an expired one.
* A full queue (database far slower than the request rate) or a database error drops the row
  with a warning (and ``den3d_recognitions_not_stored_total``), as a synchronous store did under
  ``serve_stale_on_db_error``: recognition keeps answering from the loaded head. After a failed
  write, recognitions are stored synchronously again (an answer has an id only if its row was
  kept) until one succeeds; only ids answered in the few milliseconds between an outage
  starting and the first failed write dangle (404).
  Teach data never goes this way: it is stored before 202.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import timedelta

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from models.views import ViewTriplet
from service.runtime.kept_views import pack_views
from storage import recognition_repository
from storage.errors import StorageError
from storage.features import encode_features
from storage.tables import new_id

log = logging.getLogger("den3d.recognitions")

#: Rows written per transaction at most.
MAX_ROWS_PER_COMMIT = 64


@dataclass(frozen=True)
class PendingRecognition:
    recognition_id: str
    features: np.ndarray
    triplet: ViewTriplet
    label: str
    confidence: float
    model_version: int
    feature_identity: str
    known: bool | None = None
    #: The client's encoded views, kept as they came (no encoding on the writer thread);
    #: None: keep the montage of the preprocessed views (point clouds, large uploads).
    originals: tuple[bytes, ...] | None = None


class RecognitionLog:
    """Stores recognitions on one background thread; :meth:`flush` waits for it.

    ``write_behind=False`` stores every recognition synchronously in :meth:`submit` (the
    service's mode when recognize must not answer without storing): one code path for both.
    """

    def __init__(
        self,
        sessions: sessionmaker[Session],
        *,
        ttl_s: float,
        keep: int,
        max_queue: int = 2048,
        prune_every: int = 500,
        on_drop: Callable[[], None] | None = None,
        after_write: Callable[[list[PendingRecognition]], None] | None = None,
        write_behind: bool = True,
    ) -> None:
        self.sessions = sessions
        self.write_behind = write_behind
        self.ttl_s = ttl_s
        self.keep = keep
        self.prune_every = prune_every
        self.on_drop = on_drop
        self._queue: queue.Queue[PendingRecognition | None] = queue.Queue(max_queue)
        self._since_prune = 0
        self._closed = False
        self.healthy = True
        """False from a failed write until a write succeeds: meanwhile each submission is
        stored synchronously (as without write-behind), so an answer carries an id only if its
        row was kept."""
        self.after_write = after_write
        """Called on the writer thread with each batch stored: off the request path."""
        self._thread = threading.Thread(target=self._run, name="den3d-recognitions", daemon=True)
        if write_behind:
            self._thread.start()

    # ------------------------------------------------------------------ request side
    def submit(
        self,
        features: np.ndarray,
        triplet: ViewTriplet,
        *,
        label: str,
        confidence: float,
        model_version: int,
        feature_identity: str,
        known: bool | None = None,
        originals: Sequence[bytes] | None = None,
    ) -> str | None:
        """Queue (or store) one recognition; its id, or None when it is not kept (queue full,
        closed, or a synchronous store failed)."""
        if self._closed:
            return None
        rec = PendingRecognition(
            new_id(),
            features,
            triplet,
            label,
            confidence,
            model_version,
            feature_identity,
            known,
            tuple(originals) if originals is not None else None,
        )
        if not self.write_behind or not self.healthy:
            return rec.recognition_id if self._write([rec]) else None
        try:
            self._queue.put_nowait(rec)
        except queue.Full:
            self._dropped("queue full (the database is slower than the request rate)")
            return None
        return rec.recognition_id

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Wait until every row queued so far is stored (or dropped); False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._queue.all_tasks_done:
            while self._queue.unfinished_tasks:
                left = deadline - time.monotonic()
                if left <= 0 or not self._thread.is_alive():
                    return False
                self._queue.all_tasks_done.wait(min(left, 0.1))
        return True

    @property
    def pending(self) -> int:
        return self._queue.unfinished_tasks

    def close(self, timeout_s: float = 10.0) -> None:
        """Store what is queued, then stop the thread."""
        if self._closed:
            return
        self._closed = True
        if not self.write_behind:
            return
        self.flush(timeout_s)
        self._queue.put(None)
        self._thread.join(timeout_s)

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                self._queue.task_done()
                return
            batch = [first]
            stop = False
            while len(batch) < MAX_ROWS_PER_COMMIT:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    stop = True
                    self._queue.task_done()
                    break
                batch.append(nxt)
            try:
                self._write(batch)
            finally:
                for _ in batch:
                    self._queue.task_done()
            if stop:
                return

    def _write(self, batch: list[PendingRecognition]) -> bool:
        try:
            # Off the request path: the originals as they came, else a PNG montage.
            rows = [
                (r, pack_views(r.originals) if r.originals is not None else r.triplet.to_png())
                for r in batch
            ]
            new = [
                recognition_repository.NewRecognition(
                    recognition_id=r.recognition_id,
                    features=encode_features(r.features),
                    feature_dim=int(r.features.shape[0]),
                    feature_identity=r.feature_identity,
                    views_png=png,
                    label=r.label,
                    confidence=r.confidence,
                    model_version=r.model_version,
                    known=r.known,
                )
                for r, png in rows
            ]
            with self.sessions.begin() as session:
                recognition_repository.add_many(session, new)
        except Exception as exc:  # a recognition must never fail or stop on its store
            self.healthy = False
            if isinstance(exc, StorageError):
                log.warning("%d recognition(s) not stored (database: %s)", len(batch), exc)
            else:
                log.exception("%d recognition(s) not stored", len(batch))
            if self.on_drop is not None:
                for _ in batch:
                    self.on_drop()
            return False
        self.healthy = True
        if (
            self.after_write is not None
        ):  # shadow scoring of a candidate (service/runtime/shadow.py)
            try:
                self.after_write(batch)
            except Exception:
                log.exception("shadow scoring failed")
        self._since_prune += len(batch)
        if self._since_prune >= self.prune_every:
            self._since_prune = 0
            try:
                with self.sessions.begin() as session:
                    recognition_repository.prune(
                        session, older_than=timedelta(seconds=self.ttl_s), keep_last=self.keep
                    )
            except Exception:  # pruning is retried after the next prune_every rows
                log.exception("pruning old recognitions failed")
        return True

    def _dropped(self, why: str) -> None:
        log.warning("recognition not stored: %s", why)
        if self.on_drop is not None:
            self.on_drop()
