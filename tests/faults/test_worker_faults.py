"""The learning worker under real signals: kill -9 mid-job, SIGTERM, several workers at once.

Every test runs on SQLite and on PostgreSQL with real ``den3d worker`` processes; the state to
start from is taught and learned in this process (see ``conftest.Seeder``).
"""

from __future__ import annotations

import functools
import time

import pytest

from models.backbone import Backbone
from service.faults import FAULTS_ENV
from service.runtime.registry import load_head
from tests.faults.conftest import DbState, Fleet, Seeder, db_state, head_blob
from tests.faults.processes import wait_until
from tests.service.conftest import ADMIN

pytestmark = [pytest.mark.faults, pytest.mark.timeout(240)]


def settled(seeder: Seeder, identity: str, job_id: str, timeout: float = 120) -> DbState:
    """Wait until ``job_id`` has finished; the database state then."""

    def done() -> DbState | None:
        state = db_state(seeder.sessions(), identity)
        return state if state.job(job_id).status in ("succeeded", "failed") else None

    state = wait_until(done, timeout, f"job {job_id} to finish", every=0.2)
    assert state is not None
    return state


def test_kill9_while_committing_a_version_then_restart_learns_everything_once(
    fleet: Fleet, seeder: Seeder, backbone: Backbone
) -> None:
    identity = backbone.identity
    seeder.teach(0)
    seeder.teach(1)
    v1 = seeder.learn()
    job_id = seeder.teach(2)

    # Worker 1 learns, inserts the version, moves the pointer... and stalls before COMMIT.
    doomed = fleet.worker("worker-1", env={FAULTS_ENV: "worker.writing=sleep:120"})
    doomed.wait_log("TEST FAULT worker.writing reached")
    during = db_state(seeder.sessions(), identity)
    assert during.active == v1 and [v.version for v in during.versions] == [v1]
    assert doomed.kill9() == -9

    after = db_state(seeder.sessions(), identity)
    job = after.job(job_id)
    assert (job.status, job.attempts) == ("running", 1)  # its lease has not run out yet
    assert after.active == v1 and [v.version for v in after.versions] == [v1]
    assert after.stored == {"cat0": 3, "cat1": 3, "cat2": 3}
    assert after.learned == {"cat0": 3, "cat1": 3}
    # Whatever a reader sees is a whole, valid head.
    load_head(
        head_blob(seeder.sessions(), v1),
        feature_identity=identity,
        feature_dim=backbone.feature_dim,
    )

    # A fresh worker re-claims the job once the lease expires and finishes it.
    rescuer = fleet.worker("worker-2")
    final = settled(seeder, identity, job_id)
    job = final.job(job_id)
    assert job.status == "succeeded", job.error
    assert job.attempts == 2 and str(job.worker_id).endswith(f":{rescuer.pid}")
    made = [v for v in final.versions if v.job_id == job_id]
    assert len(made) == 1, "the job produced exactly one version"
    v2 = made[0]
    assert job.result_version == v2.version and final.active == v2.version
    assert v2.parent_version == v1 and sorted(v2.categories) == ["cat0", "cat1", "cat2"]
    assert final.pending == 0 and final.learned == final.stored
    head = load_head(
        head_blob(seeder.sessions(), v2.version),
        feature_identity=identity,
        feature_dim=backbone.feature_dim,
    )
    assert head.num_categories == 3
    assert f"claimed job {job_id}" in rescuer.log()


def test_sigterm_mid_job_finishes_the_job_then_exits_cleanly(
    fleet: Fleet, seeder: Seeder, backbone: Backbone
) -> None:
    seeder.teach(0)
    seeder.teach(1)
    v1 = seeder.learn()
    job_id = seeder.teach(2)
    worker = fleet.worker(env={FAULTS_ENV: "worker.learned=sleep:2"})
    worker.wait_log("TEST FAULT worker.learned reached")
    t0 = time.monotonic()
    assert worker.terminate(timeout=60) == 0
    assert "finishing the current job" in worker.log()
    state = db_state(seeder.sessions(), backbone.identity)
    job = state.job(job_id)
    assert (job.status, job.attempts) == ("succeeded", 1), job.error
    assert state.active == job.result_version and job.result_version != v1
    assert state.pending == 0
    # An idle worker stops at once.
    idle = fleet.worker("idle-worker")
    t1 = time.monotonic()
    assert idle.terminate(timeout=30) == 0
    assert time.monotonic() - t1 < 10, "an idle worker should stop within a poll"
    assert time.monotonic() - t0 < 120


def test_three_workers_claim_each_job_once_and_learn_one_version_at_a_time(
    fleet: Fleet, seeder: Seeder, backbone: Backbone
) -> None:
    seeder.teach(0)
    seeder.teach(1)
    v1 = seeder.learn()
    # Slow every job down a little so the next teach arrives while one runs.
    workers = fleet.workers(3, env={FAULTS_ENV: "worker.learned=sleep:1"})
    jobs = []

    def claimed(job_id: str) -> bool:
        return bool(db_state(seeder.sessions(), backbone.identity).job(job_id).status != "queued")

    for category in (2, 3, 4, 5):
        job_id = seeder.teach(category, variants=(0, 1))
        jobs.append(job_id)
        # Wait for a claim, so the next teach needs a new job (a queued one would coalesce).
        wait_until(functools.partial(claimed, job_id), 60, f"a worker to claim {job_id}")

    def idle() -> DbState | None:
        state = db_state(seeder.sessions(), backbone.identity)
        busy = [j for j in state.jobs if j.status in ("queued", "running")]
        return state if not busy and state.pending == 0 else None

    state: DbState = wait_until(idle, 150, "all jobs to finish", every=0.3)  # type: ignore[assignment]
    learn_jobs = [j for j in state.jobs if j.id in jobs]
    assert len(learn_jobs) == 4
    assert all(j.status == "succeeded" and j.attempts == 1 for j in state.jobs), [
        (j.status, j.attempts, j.error) for j in state.jobs
    ]
    # Serialised: every version is a child of the one before it, never two of one parent.
    # (started_at/finished_at cannot show it: they are stamped before the row lock is taken.)
    chain = [v for v in state.versions if v.version != v1]
    assert [v.parent_version for v in chain] == [v1, *[v.version for v in chain[:-1]]]
    assert len({v.job_id for v in chain}) == len(chain)  # one version per job
    # A job whose examples an earlier job already learned (coalesced into it) succeeds
    # naming that earlier job's version: nothing is lost (state.learned == state.stored
    # below), every version comes from some job, and no job names a version outside the chain.
    produced = {j.result_version for j in learn_jobs if j.result_version is not None}
    assert produced == {v.version for v in chain} and produced
    assert state.active == chain[-1].version
    assert sorted(chain[-1].categories) == [f"cat{i}" for i in range(6)]
    assert state.learned == state.stored
    owners = {str(j.worker_id).rsplit(":", 1)[-1] for j in learn_jobs}
    assert owners <= {str(w.pid) for w in workers}


def test_a_rollback_during_a_job_is_kept_and_the_job_relearns_on_it(
    fleet: Fleet, seeder: Seeder, backbone: Backbone
) -> None:
    seeder.teach(0)
    seeder.teach(1)
    v1 = seeder.learn()
    seeder.teach(2)
    v2 = seeder.learn()
    job_id = seeder.teach(3)
    worker = fleet.worker(env={FAULTS_ENV: "worker.learned=sleep:2"})
    worker.wait_log("TEST FAULT worker.learned reached")  # learning on v2...
    r = seeder.client.post(f"/v1/models/{v1}/activate", headers=ADMIN)  # ...an admin rolls back
    assert r.status_code == 200, r.text
    state = settled(seeder, backbone.identity, job_id)
    job = state.job(job_id)
    assert job.status == "succeeded" and job.attempts == 1, job.error  # re-queue refunds it
    assert "re-queued to learn on the new active version" in worker.log()
    (made,) = [v for v in state.versions if v.job_id == job_id]
    assert made.parent_version == v1 and made.version > v2
    assert sorted(made.categories) == ["cat0", "cat1", "cat3"]  # cat2 stays rolled back
    assert state.active == made.version and state.pending == 0
