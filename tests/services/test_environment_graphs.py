"""The per-version cache of navigation graphs: built once per `updated_at`, replaced when the environment is."""

from __future__ import annotations

from datetime import timedelta
from pathlib import Path

from app.db.engine import Database, create_engine
from app.db.migrate import upgrade_head
from app.db.models import EnvironmentRow, utcnow
from app.services.environments.graphs import EnvironmentGraphs

NODES = [{"id": "a", "position": [0.0, 0.0, 0.0]}, {"id": "b", "position": [3.0, 4.0, 0.0]}]


async def test_a_replaced_environment_is_rebuilt_and_an_unknown_one_is_none(tmp_path: Path) -> None:
    engine = create_engine(f"sqlite+aiosqlite:///{tmp_path / 'g.db'}")
    await upgrade_head(engine)
    db = Database(engine)
    graphs = EnvironmentGraphs(size=2)
    try:
        now = utcnow()
        async with db.begin() as session:
            session.add(
                EnvironmentRow(id="env", nodes=NODES, edges=[["a", "b"]], created_at=now, updated_at=now)
            )
        async with db() as session:
            first = await graphs.get(session, "env")
            again = await graphs.get(session, "env")
            assert first is not None and again is first  # cached for this version
            assert first.distance("a", "b") == 5.0
            assert await graphs.get(session, "nope") is None
        nodes = [*NODES, {"id": "c", "position": [3.0, 4.0, 2.0]}]
        async with db.begin() as session:
            row = await session.get(EnvironmentRow, "env")
            assert row is not None
            row.nodes, row.edges, row.updated_at = nodes, [["a", "b"], ["b", "c"]], now + timedelta(seconds=1)
        async with db() as session:
            replaced = await graphs.get(session, "env")
        assert replaced is not None and replaced is not first and "c" in replaced
        assert replaced.distance("a", "c") == 7.0
    finally:
        await engine.dispose()
