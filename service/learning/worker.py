"""The learning worker: claims queued jobs and turns pending examples into a new model version.

It runs as its own process (``den3d worker``, or started by ``den3d serve``) so learning never
competes with recognize inside one interpreter. One job = one task for the head: every example
pending when the job starts, coalesced. Examples taught while it runs wait for the next job.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import time
import traceback
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, cast

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from models.den import DenHead, DenHyperParams
from models.den.reports import LearningReport
from models.den.training import warm_up
from models.errors import HeadFormatError
from models.novelty import BankBlock, NoveltyModel, NoveltyParams
from models.rehearsal import InMemoryRehearsal
from service.faults import fault_point
from service.learning import den_options, upgrade
from service.learning.gating import GatePolicy, Recognized, decide, evaluate, recognize_new
from service.learning.wake import WakeListener
from service.observability.tracing import OFF, Tracing
from service.runtime.registry import check_digest, load_novelty
from service.settings import Settings
from storage import (
    category_repository,
    change_repository,
    example_repository,
    job_repository,
    model_repository,
    worker_repository,
)
from storage.errors import LeaseLostError, StorageError
from storage.example_repository import PendingExamples
from storage.rehearsal import DatabaseRehearsal
from storage.tables import ChangeKind, Decision, JobKind, JobOutcome, WorkerState

log = logging.getLogger("den3d.worker")

#: Heartbeat rows of workers not seen for this long are deleted by the next worker's prune.
PRUNE_DEAD_WORKERS_AFTER_S = 24 * 3600.0


def hyper_parameters(settings: Settings) -> DenHyperParams:
    """The preset's hyper-parameters with ``DEN3D_DEN_OPTIONS`` over them (new heads)."""
    return den_options.hyper_parameters(
        settings.den_preset, settings.learn_seed, settings.den_options
    )


class LearningWorker:
    """Claims jobs from the database; safe to run several (claims are exclusive)."""

    def __init__(
        self,
        settings: Settings,
        session_factory: sessionmaker[Session],
        *,
        feature_identity: str,
        feature_dim: int,
        worker_id: str | None = None,
        tracing: Tracing = OFF,
    ) -> None:
        self.settings = settings
        self.tracing = tracing
        self.sessions = session_factory
        self.identity = feature_identity
        self.dim = feature_dim
        self.worker_id = worker_id or f"{socket.gethostname()}:{os.getpid()}"
        self.stop_event = threading.Event()
        #: The wake pipe of a worker ``den3d serve`` started (service/learning/wake.py); None: poll
        # only.
        self.wake: WakeListener | None = None
        self.jobs_done = 0
        self.current_job: str | None = None
        self._pruned = False
        self._held_rows: dict[str, np.ndarray] = {}  # held-out example id -> features
        self._written: tuple[int, bytes, NoveltyModel] | None = None  # the last version written
        self._upgrade_checked = False  # whether a pipeline upgrade was looked for (once)

    # ------------------------------------------------------------------ loop
    def run_forever(self) -> None:
        presence = _Heartbeat(self._presence_beat, self.settings.worker_heartbeat_s)
        self._presence_beat()  # visible before the first poll, not a heartbeat later
        presence.start()
        warm_up()  # torch's first-step imports, before a client waits on the first job
        log.info("worker %s started", self.worker_id)
        try:
            while not self.stop_event.is_set():
                try:
                    worked = self.run_once()
                except StorageError as exc:
                    log.warning("database unavailable (%s); retrying", exc)
                    worked = False
                    self.stop_event.wait(2.0)
                if not worked:
                    self._idle(self.settings.worker_poll_s)
        finally:
            presence.stop()
            self._leave()
        log.info("worker %s stopped", self.worker_id)

    def _idle(self, timeout_s: float) -> None:
        """Wait for the next poll: up to ``timeout_s``, less when ``den3d serve`` wakes this
        worker because it queued a job (service/learning/wake.py), or when asked to stop."""
        if self.wake is not None and not self.wake.eof:
            self.wake.wait(timeout_s)  # a stop signal lands here too, after at most timeout_s
        else:
            self.stop_event.wait(timeout_s)

    def _presence_beat(self) -> None:
        """Tell the fleet this worker is alive, and whether it is learning (never raises)."""
        job_id = self.current_job
        try:
            with self.sessions.begin() as session:
                worker_repository.beat(
                    session,
                    self.worker_id,
                    host=socket.gethostname(),
                    pid=os.getpid(),
                    state=WorkerState.BUSY.value if job_id else WorkerState.IDLE.value,
                    job_id=job_id,
                )
                if not self._pruned:
                    worker_repository.prune(session, PRUNE_DEAD_WORKERS_AFTER_S)
                    self._pruned = True
        except Exception as exc:  # the database may be down; the loop reports that itself
            log.debug("worker heartbeat not recorded: %s", exc)

    def _leave(self) -> None:
        """A clean stop removes this worker's heartbeat, so it stops counting at once."""
        try:
            with self.sessions.begin() as session:
                worker_repository.remove(session, self.worker_id)
        except Exception as exc:
            log.warning("could not remove the heartbeat of worker %s: %s", self.worker_id, exc)

    def install_signal_handlers(self) -> None:
        def stop(signum: int, _frame: Any) -> None:
            log.info("signal %s: finishing the current job, then stopping", signum)
            self.stop_event.set()

        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)

    def run_once(self) -> bool:
        """Claim and run one job; False when there was none."""
        if not self._upgrade_checked:
            self._queue_pipeline_upgrade()
        with self.sessions.begin() as session:
            retired = job_repository.fail_retired_jobs(session)
            if retired:
                log.warning("failed %d queued job(s) of a kind no worker runs", retired)
            # serial: one learning job at a time across all workers (children of one version)
            job = job_repository.claim_next_job(
                session,
                self.worker_id,
                lease_seconds=self.settings.job_lease_s,
                kinds=(JobKind.LEARN.value,),
                serial=True,
            )
            if job is None:
                return False
            job_id, kind = str(job.id), str(job.kind)
        log.info("claimed job %s (%s)", job_id, kind)
        self.current_job = job_id
        beat = _Heartbeat(self._heartbeat(job_id), self.settings.job_lease_s / 3)
        beat.start()
        attributes = {"den3d.job_id": job_id, "den3d.job_kind": kind}
        with self.tracing.span("den3d.job", **attributes) as span:
            span.set_attribute("den3d.outcome", "failed")  # until it ends otherwise
            return self._run_claimed(job_id, beat, span)

    def _run_claimed(self, job_id: str, beat: _Heartbeat, span: Any) -> bool:
        try:
            outcome = self._learn(job_id)
        except LeaseLostError:
            log.warning("lost the lease on job %s; another worker will finish it", job_id)
            span.set_attribute("den3d.outcome", "lease lost")
            return True
        except _ActiveMoved as moved:
            # Someone activated another version while we learned on the old one: learning the
            # same examples again on the version now active keeps that choice (a rollback
            # stays rolled back) instead of overwriting it with a child of the old one.
            log.warning("job %s: %s; re-queued to learn on the new active version", job_id, moved)
            beat.stop()
            with self.sessions.begin() as session:
                job_repository.requeue(session, job_id, self.worker_id)
            span.set_attribute("den3d.outcome", "re-queued")
            return True
        except Exception as exc:
            log.exception("job %s failed", job_id)
            beat.stop()
            with self.sessions.begin() as session:
                job_repository.finish_job(
                    session,
                    job_id,
                    self.worker_id,
                    status="failed",
                    error=f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=5)}",
                )
            return True
        finally:
            beat.stop()
            self.current_job = None
        log.info("job %s done: %s", job_id, outcome)
        span.set_attribute("den3d.outcome", outcome)
        self.jobs_done += 1
        return True

    def _heartbeat(self, job_id: str) -> Callable[[], None]:
        def beat() -> None:
            with self.sessions.begin() as session:
                job_repository.heartbeat(
                    session, job_id, self.worker_id, lease_seconds=self.settings.job_lease_s
                )

        return beat

    def _queue_pipeline_upgrade(self) -> None:
        """Queue a learn job when the active version reads another feature pipeline than this
        worker's and no version was learned for this one since (service/learning/upgrade.py): its
        job
        re-embeds the kept originals and learns a head on them, gated like any other."""
        with self.sessions.begin() as session:
            active = model_repository.get_active(session)
            self._upgrade_checked = True
            if active is None:
                return
            identity = model_repository.version_identity(session, active.version)
            if identity is None or identity == self.identity:
                return
            if model_repository.newest_of_identity(session, self.identity, above=active.version):
                return  # an earlier attempt was held: the next teach (or an admin) moves on
            job_repository.enqueue_learn_job(session, active.version)
            log.info(
                "active version %s reads another feature pipeline: queued its upgrade (re-embed "
                "the kept originals, learn and gate a head on them)",
                active.version,
            )

    def _reembed_for_upgrade(self, task: _Task) -> str | None:
        """Re-embed the kept originals with this worker's pipeline (its backbone is built for
        this job only: the worker otherwise never embeds); why not, when it must not."""
        from service.bootstrap import build_backbone
        from service.learning.reembed import reembed_examples

        assert task.upgrading is not None
        with self.sessions() as session:
            counts = example_repository.identity_counts(session)
        blocked = upgrade.blocked_reason(
            counts,
            self.identity,
            serving_version=task.upgrading.version,
            keep_setting="DEN3D_VIEW_FUSION (or DEN3D_BACKBONE_RUNTIME) as before",
        )
        if blocked is not None:
            return blocked
        if not any(c.with_views for c in counts if c.identity != self.identity):
            return None
        backbone = build_backbone(self.settings)
        if backbone.identity != self.identity:
            raise RuntimeError(
                f"the configured backbone computes {backbone.identity!r}, not this worker's "
                f"{self.identity!r}"
            )
        n = reembed_examples(self.settings, self.sessions, backbone)
        log.info("upgrade: re-embedded %d examples for %s", n, self.identity)
        return None

    def _upgrade_reference(self, task: _Task) -> DenHead | None:
        """The active head of the old pipeline as the gate scores it: on the held-out examples
        embedded again from their originals with its own pipeline; None when today's code cannot
        build that pipeline (the first version for this one is then not gated)."""
        from service.bootstrap import build_backbone
        from service.learning.reembed import embed_kept
        from service.runtime.pipelines import pipeline_settings

        assert task.upgrading is not None
        variant = pipeline_settings(self.settings, task.upgrading.identity)
        if variant is None:
            log.warning("upgrade: the active version's pipeline cannot be built; not gated")
            return None
        self._held_out()  # today's held-out rows, by id
        with self.sessions() as session:
            items = example_repository.stored_views(session, list(self._held_rows))
        ids, old = embed_kept(items, build_backbone(variant), image_size=self.settings.image_size)
        rows = {self._held_rows[i].tobytes(): f for i, f in zip(ids, old, strict=True)}
        # Typed as the gate's DenHead: it calls only categories and predict.
        return cast(DenHead, upgrade.OtherPipelineHead(task.upgrading.head, rows))

    # ------------------------------------------------------------------ one task
    def _learn(self, job_id: str) -> str:
        t0 = time.perf_counter()
        task = self._load_task()
        if task.upgrading is not None:
            blocked = self._reembed_for_upgrade(task)
            if blocked is not None:
                with self.sessions.begin() as session:
                    job_repository.finish_job(
                        session, job_id, self.worker_id, status="failed", error=blocked
                    )
                return "upgrade blocked: " + blocked
            task = self._load_task()  # every re-embedded example is pending now
        if task.changes and task.base_version is not None:
            return self._apply_changes(job_id, task, t0)
        skipped = self._skip(job_id, task)
        if skipped is not None:
            return skipped
        head = task.head
        active = head.clone() if task.base_version is not None else None
        if task.upgrading is not None:
            active = self._upgrade_reference(task)
        held = self._held_out()
        # What the active version answers for the new examples before learning them: the
        # gate's evidence for teaches too small to have held-out rows (service/learning/gating.py).
        # Not for an upgrade: every example is pending then, and the reference head reads
        # another feature pipeline.
        recognized: list[Recognized] = []
        if active is not None and task.upgrading is None:
            recognized = self._recognize_new(active, task, held)
        t_load = time.perf_counter()
        with self.tracing.span("den3d.job.learn"):
            report = self._learn_head(head, task.pending)
        t_learn = time.perf_counter()
        with self.tracing.span("den3d.job.novelty"):
            novelty, bank = self._fit_novelty(head, task.novelty, changed=set(task.pending.ids))
        blob, meta = head.to_bytes(), head.describe()
        report_dict = report.to_dict()
        report_dict["novelty_bank"] = bank
        t_novelty = report_dict["total_seconds"] = time.perf_counter() - t0
        with self.tracing.span("den3d.job.evaluate"):
            evaluation = self._evaluate(head, active, task, {}, held=held, recognized=recognized)
        # Where a job's time went (total_seconds stops before the gate's evaluation).
        report_dict["stage_seconds"] = {
            "load": round(t_load - t0, 3),
            "learn": round(t_learn - t_load, 3),
            "novelty": round(t0 + t_novelty - t_learn, 3),
            "evaluate": round(time.perf_counter() - t0 - t_novelty, 3),
        }
        decision, reason = decide(
            evaluation, self._policy(), first=active is None, admin_change=False
        )
        if task.upgrading is not None:
            decision, reason = self._gate_upgrade(head, task, decision, reason, report_dict)
        learned = _Learned(
            blob,
            meta,
            report,
            report_dict,
            novelty,
            evaluation,
            decision,
            reason,
            learned_ids=task.pending.all_ids,
        )
        with self.tracing.span("den3d.job.persist"):
            new_version = self._persist_version(job_id, task, learned)
        self._remember(new_version, learned)
        return f"version {new_version} {decision} ({', '.join(report.phase_names)})"

    def _gate_upgrade(
        self,
        head: DenHead,
        task: _Task,
        decision: str,
        reason: str,
        report: dict[str, Any],
    ) -> tuple[str, str]:
        """The gate's decision for a head learned on re-embedded examples, held where it lacks
        a category the active head serves that still has examples (they kept no originals)."""
        assert task.upgrading is not None
        report["upgrade"] = {
            "from_version": task.upgrading.version,
            "from_pipeline": task.upgrading.identity,
            "to_pipeline": self.identity,
        }
        with self.sessions() as session:
            live = category_repository.list_names(session)
        lost = upgrade.lost_categories(head, task.upgrading.head, live)
        if lost and decision == Decision.PROMOTED.value:
            shown = ", ".join(repr(c) for c in lost[:5]) + (" ..." if len(lost) > 5 else "")
            return Decision.HELD.value, (
                f"held: learned on the re-embedded examples, it lacks {shown}, which version "
                f"{task.upgrading.version} serves: no example of theirs kept its original "
                "views. Teach them again, or activate this version to drop them"
            )
        return decision, f"feature pipeline upgrade from version {task.upgrading.version}: {reason}"

    def _remember(self, version: int, learned: _Learned) -> None:
        """Keep the version just committed in memory: if it is (still) active when the next
        job starts, that job learns on from it without reading it back."""
        self._written = (version, learned.blob, learned.novelty)

    def _policy(self) -> GatePolicy:
        return GatePolicy.from_settings(self.settings)

    def _recognize_new(
        self, active: DenHead, task: _Task, held: Mapping[str, np.ndarray]
    ) -> list[Recognized]:
        """The active version's answers for the task's new examples: its pending training rows,
        and the held-out rows of categories it does not know (all of them new)."""
        rows = dict(task.pending.features)
        for name, x in held.items():
            if name not in active.categories and len(x):
                rows[name] = np.concatenate([rows[name], x]) if name in rows else x
        return recognize_new(active, task.novelty, rows)

    def _evaluate(
        self,
        head: DenHead,
        active: DenHead | None,
        task: _Task,
        rename: dict[str, str | None],
        *,
        held: Mapping[str, np.ndarray] | None = None,
        recognized: Sequence[Recognized] = (),
    ) -> dict[str, Any]:
        return evaluate(
            head,
            active,
            self._held_out() if held is None else held,
            active_version=task.started_on if active is not None else None,
            policy=self._policy(),
            rename=rename,
            recognized=recognized,
        )

    def _held_out(self) -> dict[str, np.ndarray]:
        """The gate's held-out rows per category. Their ids are listed every job (an index
        read); only rows this worker has not loaded yet are read, since a row's features never
        change under one feature identity. The cache holds exactly today's held-out rows."""
        with self.sessions() as session:
            ids = example_repository.held_out_ids(
                session, self.identity, per_category=self.settings.heldout_per_category
            )
            missing = [i for v in ids.values() for i in v if i not in self._held_rows]
            loaded = example_repository.load_rows(session, missing) if missing else {}
        for rows in loaded.values():
            self._held_rows.update(zip(rows.ids, rows.features, strict=True))
        wanted = [i for v in ids.values() for i in v]
        self._held_rows = {i: self._held_rows[i] for i in wanted if i in self._held_rows}
        out = {}
        for name, v in ids.items():
            found = [self._held_rows[i] for i in v if i in self._held_rows]
            if found:
                out[name] = np.stack(found)
        return out

    def _apply_changes(self, job_id: str, task: _Task, t0: float) -> str:
        """Forgets, renames and merges an admin asked for, applied in order to the active head;
        the categories they touch are re-fitted on their remaining training rows. The version
        goes live ungated (the admin asked); examples clients taught meanwhile are learned by
        the next job, gated as usual."""
        head, active = task.head, task.head.clone()
        rename, refit = _replay_changes(head, task.changes)
        # Only the changes read with the task are applied, and nothing is inferred from the
        # stored examples' names: a change committed while this job runs (a rename, say) would
        # make them disagree with the head; the next job applies it.
        store = DatabaseRehearsal(
            self.sessions, self.identity, exclude_pending=False, split="train"
        )
        refit = {c for c in refit if c in head.categories}
        if head.num_categories < 2:
            raise RuntimeError(
                f"the changes leave {head.num_categories} category in the head; a model needs two"
            )
        report, refit, refit_ids = self._refit_categories(head, store, refit)
        # The analytic term holds every taught row: rebuilt from the rows that remain, the
        # re-fitted categories' (merged rows wait as pending under their new name) included.
        taught = DatabaseRehearsal(self.sessions, self.identity, split="train")
        remaining = taught.sample(taught.counts(), seed=0)
        counts = store.counts()
        refit_rows = store.sample({c: counts[c] for c in refit if counts.get(c)}, seed=0)
        head.refit_analytic(InMemoryRehearsal({**remaining, **refit_rows}))
        novelty, bank = self._fit_novelty(head)  # every block drawn afresh after changes
        report_dict: dict[str, Any] = (
            report.to_dict() if report is not None else {"kind": "changes", "phases": []}
        )
        report_dict["novelty_bank"] = bank
        report_dict["changes"] = [_change_json(c) for c in task.changes]
        report_dict["refit_categories"] = sorted(refit)
        report_dict["forgotten_categories"] = sorted(
            c for c in active.categories if rename.get(c, c) is None
        )
        report_dict["total_seconds"] = time.perf_counter() - t0
        evaluation = self._evaluate(head, active, task, rename)
        decision, reason = decide(evaluation, self._policy(), first=False, admin_change=True)
        ids = ", ".join(f"#{c.id} {c.kind}" for c in task.changes)
        reason = f"{reason} ({ids})"
        learned = _Learned(
            head.to_bytes(),
            head.describe(),
            report,
            report_dict,
            novelty,
            evaluation,
            decision,
            reason,
            requested_by=", ".join(dict.fromkeys(c.requested_by for c in task.changes)),
            learned_ids=refit_ids,
        )
        new_version = self._persist_version(job_id, task, learned)
        self._remember(new_version, learned)
        return f"version {new_version}: applied {ids}"

    def _refit_categories(
        self, head: DenHead, store: DatabaseRehearsal, refit: set[str]
    ) -> tuple[LearningReport | None, set[str], list[str]]:
        """Re-fit ``refit`` on their remaining training rows: (the report, the categories that
        still had rows, their example ids)."""
        if not refit:
            return None, refit, []
        quota = dict.fromkeys(sorted(refit), self.settings.refit_rows_per_category)
        rows = store.sample(quota, seed=self.settings.learn_seed + head.tasks_learned)
        refit = set(rows)  # a category renamed since the task was read is re-fitted later
        if not refit:
            return None, refit, []
        with self.sessions() as session:
            refit_ids = [
                i
                for ids in example_repository.example_ids_by_category(
                    session, self.identity, sorted(refit), split="train"
                ).values()
                for i in ids
            ]
        report = head.learn(
            rows,
            DatabaseRehearsal(self.sessions, self.identity, split="train"),
            seed=self.settings.learn_seed + head.tasks_learned,
        )
        return report, refit, refit_ids

    def _load_task(self) -> _Task:
        """The active version's head (a fresh one on a new backbone), the pending training
        examples and the unapplied changes."""
        with self.sessions() as session:
            active = model_repository.get_active(session)
            base_version = active.version if active else None
            started_on = base_version
            head: DenHead | None = None
            novelty: NoveltyModel | None = None
            written = self._written
            if base_version is not None and written is not None and written[0] == base_version:
                # The version this worker wrote last is still active (the usual case): its
                # bytes and novelty model are at hand, not read, hashed and decoded again.
                head, novelty = DenHead.from_bytes(written[1]), written[2]
            elif base_version is not None:
                row = model_repository.get_version(session, base_version)
                try:
                    check_digest(bytes(row.head), row.head_sha256)
                    head = DenHead.from_bytes(bytes(row.head))
                except HeadFormatError as exc:
                    raise RuntimeError(f"active version {base_version} is unusable: {exc}") from exc
                if row.novelty is not None:
                    novelty = _parent_novelty(bytes(row.novelty), row.novelty_sha256, head)
            upgrading: _Upgrading | None = None
            if head is not None and (
                head.backbone_identity != self.identity or head.feature_dim != self.dim
            ):
                # A new feature pipeline: start a fresh head over the re-embedded examples,
                # gated against the active head on its own pipeline (service/learning/upgrade.py).
                assert base_version is not None
                upgrading = _Upgrading(base_version, head, head.backbone_identity)
                head, base_version, novelty = None, None, None
            # Held-out (val) rows are never trained on: only train rows are pending.
            pending = example_repository.pending_examples(session, self.identity, split="train")
            changes = [_ChangeRow.of(c) for c in change_repository.unapplied(session)]
        if head is None:
            head = DenHead(
                self.dim, hyper_parameters(self.settings), backbone_identity=self.identity
            )
        # A deployment-wide bound, not part of the head's architecture: a head learned before
        # the setting existed (or under another value) follows today's setting.
        replay = self.settings.replay_categories or None
        if head.hparams.replay_categories != replay:
            head.hparams = replace(head.hparams, replay_categories=replay)
        # A head stored by an older release of today's preset learns with today's kernels
        # (the task's skip rows only, the fused Adam: the same accuracy, less time).
        head.hparams = head.hparams.following(hyper_parameters(self.settings))
        return _Task(
            head=head,
            base_version=base_version,
            started_on=started_on,
            pending=pending,
            changes=changes,
            novelty=novelty,
            upgrading=upgrading,
        )

    def _skip(self, job_id: str, task: _Task) -> str | None:
        """Finish the job without learning when there is nothing (yet) to learn; its outcome."""
        if not task.pending.ids:
            # Its examples were pending when an earlier job started, and that job (claims are
            # serial) learned them into the version active now: name it, so a ?wait=true teach
            # can tell which version serves what it taught.
            self._finish(
                job_id,
                "succeeded",
                message=f"nothing new to train on: an earlier job learned these examples, or "
                f"they were kept as held-out evaluation rows; version {task.started_on} serves",
                outcome=JobOutcome.NOTHING_TO_LEARN,
                result_version=task.started_on,
            )
            return "nothing to learn"
        known = set(task.head.categories) | set(task.pending.ids)
        if not task.head.is_trained and len(known) < 2:
            only = ", ".join(sorted(known))
            msg = (
                f"a model needs two categories; only {only!r} has been taught so far. "
                "Teach a second category and the first model will be learned."
            )
            self._finish(
                job_id, "succeeded", message=msg, outcome=JobOutcome.WAITING_FOR_SECOND_CATEGORY
            )
            return msg
        return None

    def _learn_head(self, head: DenHead, pending: PendingExamples) -> LearningReport:
        """One DEN task over the pending examples, rehearsing the stored ones (in place)."""
        rehearsal = DatabaseRehearsal(self.sessions, self.identity, split="train")
        report = head.learn(
            pending.features, rehearsal, seed=self.settings.learn_seed + head.tasks_learned
        )
        fault_point("worker.learned")  # test-only (service/faults.py); a no-op in service
        return report

    def _persist_version(self, job_id: str, task: _Task, learned: _Learned) -> int:
        """Write the new version with its decision; if promoted, mark its examples and changes
        and activate it; finish the job: one commit."""
        with self.sessions.begin() as session:
            # Fail before writing anything if another worker took the job over meanwhile.
            job_repository.heartbeat(
                session, job_id, self.worker_id, lease_seconds=self.settings.job_lease_s
            )
            now_active = model_repository.get_active(session, lock=True)
            if (now_active.version if now_active else None) != task.started_on:
                raise _ActiveMoved(
                    f"the active version moved from {task.started_on} to "
                    f"{now_active.version if now_active else None} during the job"
                )
            meta, report_dict = learned.meta, learned.report_dict
            val_accuracy = learned.report.val_accuracy if learned.report is not None else None
            version = model_repository.add_version(
                session,
                head=learned.blob,
                parent_version=task.base_version,
                backbone_identity=self.identity,
                categories=meta["categories"],
                hidden_sizes=meta["hidden_sizes"],
                params=meta["params"],
                validation_accuracy=val_accuracy,
                report=report_dict,
                job_id=job_id,
                novelty=learned.novelty.to_bytes(),
                novelty_summary=learned.novelty.describe(),
                decision=learned.decision,
                decision_reason=learned.reason,
                evaluation=learned.evaluation,
                requested_by=learned.requested_by,
            )
            promoted = learned.decision == Decision.PROMOTED.value
            ids = learned.learned_ids
            message = None
            if promoted:
                example_repository.mark_learned(session, ids, version.version, job_id=job_id)
                change_repository.mark_applied(
                    session, [c.id for c in task.changes], version.version
                )
                model_repository.set_active(session, version.version, f"job:{job_id}")
            pruned = model_repository.prune_weights(
                session, keep_newest=self.settings.version_keep_weights
            )
            if pruned:
                log.info("retention: pruned the weights of versions %s", _ranges(pruned))
            else:
                example_repository.assign_job(session, ids, job_id)
                message = f"version {version.version} is {learned.decision}: {learned.reason}"
            leftover = set(task.pending.all_ids) - set(ids)
            if task.changes and leftover:
                # What clients taught while the changes waited is learned next, and gated.
                job_repository.enqueue_learn_job(session, version.version if promoted else None)
            job_repository.finish_job(
                session,
                job_id,
                self.worker_id,
                status="succeeded",
                result_version=version.version,
                report=report_dict,
                message=message,
                outcome=JobOutcome.LEARNED.value,
            )
            new_version = version.version
            fault_point("worker.writing")  # everything above commits together, or not at all
        return new_version

    def _fit_novelty(
        self,
        head: DenHead,
        previous: NoveltyModel | None = None,
        *,
        changed: Collection[str] = (),
    ) -> tuple[NoveltyModel, dict[str, int]]:
        """The new version's "I don't know": a bank of every category's stored examples (this
        task's too), threshold calibrated on held-out halves of it (models/novelty.py); and how
        many categories' banks were kept from ``previous`` or drawn afresh.

        A category of ``previous`` (the parent version's model) keeps its block when it has no
        ``changed`` (pending) examples and every banked example is still stored, as many as the
        bank holds: only new and changed categories are read from the database, so a version's
        bank costs what the task changed, not every category taught. The threshold is
        recalibrated on the whole bank every time."""
        params = NoveltyParams(
            kind=self.settings.novelty_kind,
            target_rate=self.settings.novelty_target_rate,
            bank_per_category=self.settings.novelty_bank_per_category,
            calibration=self.settings.novelty_calibration,
        )
        store = DatabaseRehearsal(
            self.sessions, self.identity, exclude_pending=False, split="train"
        )
        stored = store.ids(head.categories)
        kept = _kept_blocks(previous, params, stored, set(changed))
        quota = {c: params.bank_per_category for c in head.categories if c not in kept}
        drawn = store.sample_rows(
            quota, seed=self.settings.learn_seed + head.tasks_learned, ids=stored
        )
        missing = [c for c in head.categories if c not in kept and c not in drawn]
        if missing:
            raise RuntimeError(f"no stored examples for categories {missing}")
        features: dict[str, Any] = {
            c: kept[c] if c in kept else drawn[c].features for c in head.categories
        }
        ids = {c: drawn[c].ids for c in drawn}
        model = NoveltyModel.fit(features, params, ids=ids)
        return model, {"kept_categories": len(kept), "drawn_categories": len(drawn)}

    def _finish(
        self,
        job_id: str,
        status: str,
        *,
        message: str,
        outcome: JobOutcome | None = None,
        result_version: int | None = None,
    ) -> None:
        with self.sessions.begin() as session:
            job_repository.finish_job(
                session,
                job_id,
                self.worker_id,
                status=status,
                message=message,
                outcome=outcome.value if outcome else None,
                result_version=result_version,
            )


def _parent_novelty(blob: bytes, sha256: str | None, head: DenHead) -> NoveltyModel | None:
    """The active version's novelty model, to reuse its banked blocks; None (every block is
    drawn afresh) when it does not decode or does not match the head."""
    try:
        return load_novelty(blob, sha256, head)
    except HeadFormatError as exc:
        log.warning("the active version's novelty model is not reused: %s", exc)
        return None


def _kept_blocks(
    previous: NoveltyModel | None,
    params: NoveltyParams,
    stored: Mapping[str, Sequence[str]],
    changed: set[str],
) -> dict[str, BankBlock]:
    """The blocks of ``previous`` a new fit may bank as they are: scored by the same kind and
    calibration rule (a block's held-out scores are), of a category with nothing ``changed``,
    whose example ids are all still ``stored`` (a forgotten example never survives in a bank),
    and as many as a fresh draw would bank."""
    if previous is None or previous.calibration.rule != params.calibration:
        return {}
    if previous.kind != params.kind:
        return {}
    kept = {}
    for name, block in previous.blocks().items():
        if name in changed or block.ids is None or name not in stored:
            continue
        available = stored[name]
        if len(block.ids) != min(params.bank_per_category, len(available)):
            continue
        if set(block.ids) <= set(available):
            kept[name] = block
    return kept


class _ActiveMoved(Exception):
    """The active version changed (an admin activation) while a job learned on the old one."""


@dataclass(frozen=True, slots=True)
class _Task:
    """What one job learns: the head it grows and the examples it grows it with."""

    head: DenHead
    base_version: int | None  # the new version's parent; None for a fresh head
    started_on: int | None  # the version active when the job started
    pending: PendingExamples
    changes: list[_ChangeRow]  # unapplied forgets / renames / merges, oldest first
    novelty: NoveltyModel | None = None  # the active version's, whose blocks may be reused
    upgrading: _Upgrading | None = None  # the active version, when it reads another pipeline


@dataclass(frozen=True, slots=True)
class _Upgrading:
    """The active version of another feature pipeline a fresh head is learned to replace."""

    version: int
    head: DenHead
    identity: str


@dataclass(frozen=True, slots=True)
class _ChangeRow:
    """A change as the worker applies it (a detached copy of the row)."""

    id: int
    kind: str
    category: str
    target: str | None
    requested_by: str

    @classmethod
    def of(cls, row: Any) -> _ChangeRow:
        return cls(row.id, row.kind, row.category, row.target, row.requested_by)


def _replay_changes(
    head: DenHead, changes: Sequence[_ChangeRow]
) -> tuple[dict[str, str | None], set[str]]:
    """Apply renames, merges and forgotten categories to ``head`` in order: (the head's names
    before -> after, None for gone; the categories to re-fit on what is left of them)."""
    rename: dict[str, str | None] = {}

    def follow(name: str, to: str | None) -> None:
        for old, now in list(rename.items()):
            if now == name:
                rename[old] = to
        rename.setdefault(name, to)

    refit: set[str] = set()
    for change in changes:
        if change.kind == ChangeKind.RENAME.value and change.target is not None:
            if change.category in head.categories and change.target not in head.categories:
                head.rename_category(change.category, change.target)
            refit = {change.target if c == change.category else c for c in refit}
            follow(change.category, change.target)
        elif change.kind == ChangeKind.MERGE.value and change.target is not None:
            head.remove_categories([change.category])
            refit.discard(change.category)
            refit.add(change.target)
            follow(change.category, change.target)
        elif change.kind == ChangeKind.FORGET_CATEGORY.value:
            head.remove_categories([change.category])
            refit.discard(change.category)
            follow(change.category, None)
        else:  # forget_examples: re-fit the category on what is left of it
            refit.add(change.category)
    return rename, refit


def _change_json(c: _ChangeRow) -> dict[str, Any]:
    return {
        "id": c.id,
        "kind": c.kind,
        "category": c.category,
        "target": c.target,
        "requested_by": c.requested_by,
    }


@dataclass(frozen=True, slots=True)
class _Learned:
    """A learned task, serialised and ready to be written as a version."""

    blob: bytes
    meta: dict[str, Any]
    report: LearningReport | None  # None: the changes needed no training
    report_dict: dict[str, Any]  # the report as stored, with the job's total seconds
    novelty: NoveltyModel
    evaluation: dict[str, Any]
    decision: str
    reason: str
    requested_by: str | None = None
    learned_ids: list[str] = field(default_factory=list)  # the example rows it learned


class _Heartbeat:
    """Calls ``beat`` every ``every_s`` on a background thread: a job's lease, the presence row."""

    def __init__(self, beat: Callable[[], None], every_s: float) -> None:
        self._beat = beat
        self._every = every_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="den3d-heartbeat", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=5)

    def _run(self) -> None:
        while not self._stop.wait(self._every):
            try:
                self._beat()
            except Exception as exc:
                log.warning("heartbeat failed: %s", exc)


def _ranges(versions: list[int]) -> str:
    """``[1, 2, 3, 7]`` as ``1-3, 7`` (a long prune logs one short line)."""
    out: list[str] = []
    start = prev = versions[0]
    for v in [*versions[1:], None]:
        if v is not None and v == prev + 1:
            prev = v
            continue
        out.append(str(start) if start == prev else f"{start}-{prev}")
        if v is not None:
            start = prev = v
    return ", ".join(out)
