"""Searching a fleet's experiences by what a robot is told (`POST /v1/experiences/search`)."""

from __future__ import annotations

import asyncio

from sqlalchemy import select

from app.core.experience import Experience
from app.core.retrieval import ExperienceRetriever
from app.db.models import ExperienceRow
from app.services.errors import Unavailable
from app.services.experiences.index_sync import IndexSync
from app.services.experiences.rows import to_experience
from app.services.experiences.schemas import SearchHit, SearchIn
from app.services.principal import Principal


class Search(IndexSync):
    """The nearest active experiences to a query, as SQL holds them now."""

    async def search(self, body: SearchIn, principal: Principal) -> list[SearchHit]:
        landmarks = body.landmarks if body.landmarks else await self.agent.extract_landmarks(body.query)
        fleet = principal.fleet

        def run(retriever: ExperienceRetriever) -> list[tuple[Experience, float]]:
            return retriever.index.query(retriever.query_vector(landmarks, body.query), body.k)

        try:
            hits = await asyncio.to_thread(run, await self.retrievers.get(fleet))
        except Exception as exc:  # noqa: BLE001
            raise Unavailable(f"The experience index is unavailable ({type(exc).__name__}: {exc}).") from exc
        if not hits:
            return []
        async with self.db() as db:
            rows = (
                (
                    await db.execute(
                        select(ExperienceRow).where(
                            ExperienceRow.fleet_id == fleet, ExperienceRow.id.in_([e.id for e, _ in hits])
                        )
                    )
                )
                .scalars()
                .all()
            )
        current = {r.id: to_experience(r) for r in rows}
        return [
            SearchHit(experience=current[e.id], similarity=sim)
            for e, sim in hits
            if e.id in current and current[e.id].status == "active"
        ]
