"""The per-version cache of navigation graphs: built once per (fleet, id, version), the current version read each
time (so a replacement is seen at once), earlier versions still readable, fleets apart."""

from __future__ import annotations

from pathlib import Path

from app.db.engine import Database, create_engine
from app.db.migrate import upgrade_head
from app.db.models import EnvironmentRow, EnvironmentVersionRow, utcnow
from app.services.environments.graphs import EnvironmentGraphs

NODES = [{"id": "a", "position": [0.0, 0.0, 0.0]}, {"id": "b", "position": [3.0, 4.0, 0.0]}]


def _version(fleet: str, version: int, nodes: list[dict], edges: list[list[str]]) -> EnvironmentVersionRow:
    return EnvironmentVersionRow(
        fleet_id=fleet, environment_id="env", version=version, nodes=nodes, edges=edges, created_by="test"
    )


async def test_a_replaced_environment_is_rebuilt_and_an_unknown_one_is_none(tmp_path: Path) -> None:
    engine = create_engine(f"sqlite+aiosqlite:///{tmp_path / 'g.db'}")
    await upgrade_head(engine)
    db = Database(engine)
    graphs = EnvironmentGraphs(size=4)
    try:
        now = utcnow()
        async with db.begin() as session:
            session.add(
                EnvironmentRow(
                    fleet_id="default",
                    id="env",
                    nodes=NODES,
                    edges=[["a", "b"]],
                    created_at=now,
                    updated_at=now,
                )
            )
            session.add(_version("default", 1, NODES, [["a", "b"]]))
        async with db() as session:
            first = await graphs.get(session, "default", "env")
            again = await graphs.get(session, "default", "env")
            assert first is not None and again is first  # cached for this version
            assert first.distance("a", "b") == 5.0
            assert await graphs.get(session, "default", "nope") is None
            assert await graphs.get(session, "north", "env") is None  # another fleet has no such environment
        nodes = [*NODES, {"id": "c", "position": [3.0, 4.0, 2.0]}]
        edges = [["a", "b"], ["b", "c"]]
        async with db.begin() as session:
            row = await session.get(EnvironmentRow, ("default", "env"))
            assert row is not None
            row.nodes, row.edges, row.version = nodes, edges, 2
            session.add(_version("default", 2, nodes, edges))
        async with db() as session:
            current = await graphs.current(session, "default", "env")
            old = await graphs.at(session, "default", "env", 1)
            assert await graphs.at(session, "default", "env", 3) is None
        assert current is not None and current[0] == 2
        replaced = current[1]
        assert replaced is not first and "c" in replaced and replaced.distance("a", "c") == 7.0
        assert old is first and "c" not in old
    finally:
        await engine.dispose()
