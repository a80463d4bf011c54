"""The embedded worker of `sevln serve`: one loop in the API process that runs reflection jobs one at a time.

It finds work two ways. A finish that sees it idle reserves it and leases the new job to it inside the finish
transaction, then hands the job (with the reflection inputs it already holds) over in memory: no leasing
transaction, no re-read of the episode. Otherwise it polls SQL: a read first, so an idle poll takes no write lock.
"""

from __future__ import annotations

import asyncio
import logging
from datetime import datetime
from typing import TYPE_CHECKING

from app.core.episode import ReflectionInput
from app.db.models import JobRow
from app.workers.reflection import Lease, Outcome, ReflectionJobRunner, job_runner

if TYPE_CHECKING:
    from app.bootstrap import Resources

log = logging.getLogger(__name__)


class EmbeddedWorker:
    """Runs jobs through `runner` until stopped; also the hand-over target of finish (see JobHandoff)."""

    def __init__(self, runner: ReflectionJobRunner, *, poll_s: float) -> None:
        self.runner = runner
        self.poll_s = poll_s
        self._wakeup: asyncio.Event | None = None
        self._running = False
        self._waiting = False
        self._reserved = False
        self._handed: Lease | None = None
        self._pending_release: asyncio.Future[Outcome] | None = None

    @property
    def worker_id(self) -> str:
        return self.runner.worker_id

    async def run_forever(self, wakeup: asyncio.Event) -> None:
        """Process jobs until the runner's stop event is set; sleep until woken (a finish) or `poll_s` passes.

        Shutdown is cooperative: a running reflection is abandoned (its lease handed back) but no database
        transaction is ever cancelled half-way, which would leave SQLite's write lock held."""
        stop = self.runner.stop
        self._wakeup = wakeup
        self._running = True
        woken = False
        try:
            while not stop.is_set():
                try:
                    worked = await self._work_once(check_first=not woken)
                    woken = False
                except Exception:  # noqa: BLE001 - a broken database must not kill the worker loop
                    log.exception("reflection worker iteration failed")
                    worked = False
                if worked or stop.is_set() or self._handed is not None:
                    continue
                woken = await self._wait(wakeup, stop)
        finally:
            self._running = False
            handed, self._handed = self._handed, None
            if handed is not None:  # stopped before running it: queue it again for the next worker
                await asyncio.shield(self.runner.release(handed, ran=False))

    async def _work_once(self, *, check_first: bool) -> bool:
        """Run the job handed over, else lease and run the next due one; False when there was none."""
        handed, self._handed = self._handed, None
        if handed is not None:
            await self.runner.run_leased(handed)
            return True
        lease = await self.runner.lease(check_first=check_first)
        if lease is None:
            return False
        await self.runner.run_leased(lease)
        return True

    async def _wait(self, wakeup: asyncio.Event, stop: asyncio.Event) -> bool:
        """Sleep until a finish wakes us, we are stopped, or the poll interval passes; True when woken (a job
        was queued: lease at once, without the read check)."""
        wakeup.clear()
        waits = [asyncio.ensure_future(wakeup.wait()), asyncio.ensure_future(stop.wait())]
        self._waiting = True
        try:
            await asyncio.wait(waits, timeout=self.poll_s, return_when=asyncio.FIRST_COMPLETED)
        finally:
            self._waiting = False
            for w in waits:
                w.cancel()
        return wakeup.is_set()

    # -- hand-over: a job leased in the transaction that creates it (JobHandoff) -------------------------
    def reserve(self) -> bool:
        """Claim this worker for a job about to be created (True while it waits for work with nothing handed
        to it or claimed). The creator then leases the new row to it (`lease_new`) in its own transaction and
        hands it over in memory (`hand_over`)."""
        if not self._waiting or self._reserved or self._handed is not None or self.runner.stop.is_set():
            return False
        self._reserved = True
        return True

    def lease_new(self, job: JobRow, now: datetime) -> None:
        """Lease a job row that is being created (attempt 1) to this worker."""
        self.runner.lease_new(job, now)

    def hand_over(self, job: JobRow | None, inputs: ReflectionInput | None = None) -> None:
        """End a reservation: run the committed `job` next, with its reflection inputs (None: the creating
        transaction failed, there is nothing to run). A worker that stopped meanwhile queues the job again."""
        self._reserved = False
        if job is None:
            return
        lease = Lease(job.id, str(job.session_id), job.attempts, job.max_attempts, inputs)
        if not self._running:
            self._pending_release = asyncio.ensure_future(self.runner.release(lease, ran=False))
            return
        self._handed = lease
        if self._wakeup is not None:
            self._wakeup.set()


def embedded_worker(resources: Resources) -> EmbeddedWorker:
    """The API process's own worker, stopped by `resources.worker_stop`."""
    runner = job_runner(resources, stop=resources.worker_stop)
    return EmbeddedWorker(runner, poll_s=resources.settings.worker_poll_s)
