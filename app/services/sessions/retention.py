"""Retention of step observations (SEVLN_STEP_OBSERVATION_RETENTION_DAYS): a sweep that replaces observations
older than the setting by `{"expired": true}`, a batch per short transaction, so stored steps cannot grow
without bound. The step's decision and response stay (replays and the dashboard read those)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from datetime import timedelta

from app.db.engine import Database
from app.db.models import utcnow
from app.services.sessions import repository as repo
from app.settings import Settings

log = logging.getLogger(__name__)
SWEEP_BATCH = 500


async def sweep_observations(db: Database, settings: Settings) -> int:
    """Expire every observation past the retention (none when it is 0); how many were expired."""
    days = settings.step_observation_retention_days
    if days <= 0:
        return 0
    before = utcnow() - timedelta(days=days)
    total = 0
    while True:
        async with db() as session:  # read first: a sweep with nothing to do never takes the write lock
            ids = await repo.expirable_steps(session, before, limit=SWEEP_BATCH)
        if ids:
            async with db.begin() as session:
                await repo.expire_observations(session, ids)
        total += len(ids)
        if len(ids) < SWEEP_BATCH:
            return total
        await asyncio.sleep(0)  # between batches, let the requests waiting for the write lock go first


async def run_retention(db: Database, settings: Settings, stop: asyncio.Event) -> None:
    """Sweep at start-up and then every SEVLN_RETENTION_SWEEP_S until `stop` is set."""
    while not stop.is_set():
        try:
            if expired := await sweep_observations(db, settings):
                log.info("retention: expired the observations of %d steps", expired)
        except Exception:  # noqa: BLE001 - an unreachable database must not end the loop
            log.exception("retention sweep failed; retrying at the next interval")
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), timeout=settings.retention_sweep_s)
