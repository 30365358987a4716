"""service/runtime/job_watch.py: one look-up for every waiting request, waking only the finished
ones."""

from __future__ import annotations

import asyncio
from collections.abc import Collection

import pytest

from service.runtime.job_watch import JobWatch


class FakeJobs:
    def __init__(self) -> None:
        self.ended: set[str] = set()
        self.lookups: list[list[str]] = []
        self.broken = False

    def finished(self, ids: Collection[str]) -> set[str]:
        self.lookups.append(sorted(ids))
        if self.broken:
            raise RuntimeError("database is down")
        return self.ended & set(ids)


def test_many_waiters_share_each_look_up_and_wake_when_their_job_ends() -> None:
    jobs = FakeJobs()
    watch = JobWatch(jobs.finished, interval_s=0.01)

    async def scenario() -> tuple[list[bool], list[bool]]:
        a = [asyncio.create_task(watch.wait("a", 5.0)) for _ in range(50)]
        b = [asyncio.create_task(watch.wait("b", 0.3)) for _ in range(50)]
        await asyncio.sleep(0.05)
        assert watch.waiting == 100
        jobs.ended.add("a")
        done_a = await asyncio.wait_for(asyncio.gather(*a), timeout=1.0)
        done_b = await asyncio.gather(*b)  # b never ends: they time out
        return done_a, done_b

    done_a, done_b = asyncio.run(scenario())
    assert done_a == [True] * 50 and done_b == [False] * 50
    assert watch.waiting == 0
    assert jobs.lookups and all(ids in (["a", "b"], ["b"]) for ids in jobs.lookups)
    # about one look-up per interval for all 100 waiters, not one per waiter
    assert len(jobs.lookups) < 0.3 / 0.01 + 10


def test_a_finished_job_wakes_its_waiter_within_the_interval() -> None:
    jobs = FakeJobs()
    watch = JobWatch(jobs.finished, interval_s=0.02)

    async def scenario() -> float:
        loop = asyncio.get_running_loop()
        task = asyncio.create_task(watch.wait("j", 5.0))
        await asyncio.sleep(0.1)
        ended_at = loop.time()
        jobs.ended.add("j")
        assert await task
        return loop.time() - ended_at

    assert asyncio.run(scenario()) < 0.5  # bounded by the interval, not a 0.5 s back-off


def test_a_database_error_lets_waiters_time_out(caplog: pytest.LogCaptureFixture) -> None:
    jobs = FakeJobs()
    jobs.broken = True
    watch = JobWatch(jobs.finished, interval_s=0.01)
    assert asyncio.run(watch.wait("j", 0.1)) is False
    assert "could not look up" in caplog.text and watch.waiting == 0


def test_each_event_loop_has_its_own_poller() -> None:
    # A test client may run each request on a new loop: a waiter on the second loop must not
    # depend on the first loop's (finished) poller.
    jobs = FakeJobs()
    watch = JobWatch(jobs.finished, interval_s=0.01)
    assert asyncio.run(watch.wait("x", 0.05)) is False
    jobs.ended.add("x")
    assert asyncio.run(watch.wait("x", 1.0)) is True
