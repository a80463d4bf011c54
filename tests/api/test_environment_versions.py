"""Environment graphs: registering is a robot's, replacing one is the fleet admin's, and every version is kept so
a past session's metrics name the graph they were computed on and it can be read back."""

from __future__ import annotations

from tests import house
from tests.service import AppFactory, bootstrap_keys, error_of, running, strong_key

# every key is the strong_key of its name (r1, r2, v, a): SEVLN_API_KEYS refuses short ones
KEYS = bootstrap_keys("r1:robot,r2:robot,v:viewer,a:admin")


def auth(key: str) -> dict[str, str]:
    """The header of the bootstrap key named `key`."""
    return {"Authorization": f"Bearer {strong_key(key)}"}


async def test_replacing_a_graph_needs_admin_and_keeps_the_old_version(app_factory: AppFactory) -> None:
    async with running(app_factory(api_keys=KEYS)) as client:
        graph = house.environment()
        made = await client.put("/v1/environments/scan1", json=graph, headers=auth("r1"))
        assert made.status_code == 201 and made.json()["version"] == 1
        same = await client.put("/v1/environments/scan1", json=graph, headers=auth("r2"))
        assert (
            same.status_code == 200 and same.json()["version"] == 1
        )  # the same graph again: nothing replaced

        sid = (
            await client.post(
                "/v1/sessions",
                json={"instruction": house.INSTRUCTION, "environment_id": "scan1"},
                headers=auth("r1"),
            )
        ).json()["id"]
        for i, vp in enumerate(house.REFERENCE[:2]):
            step = {"step_index": i, "observation": house.observation(vp)}
            assert (
                await client.post(f"/v1/sessions/{sid}/steps", json=step, headers=auth("r1"))
            ).status_code == 200
        finished = await client.post(
            f"/v1/sessions/{sid}/finish", json={"reference_path": house.REFERENCE}, headers=auth("r1")
        )
        metrics = finished.json()["metrics"]
        assert metrics is not None

        smaller = {
            "nodes": graph["nodes"][:-1],
            "edges": [e for e in graph["edges"] if graph["nodes"][-1]["id"] not in e],
        }
        refused = await client.put("/v1/environments/scan1", json=smaller, headers=auth("r2"))
        assert refused.status_code == 403 and error_of(refused) == "Forbidden"
        assert (await client.get("/v1/environments/scan1", headers=auth("v"))).json()["version"] == 1
        replaced = await client.put("/v1/environments/scan1", json=smaller, headers=auth("a"))
        assert replaced.status_code == 200 and replaced.json()["version"] == 2
        assert replaced.json()["node_count"] == len(graph["nodes"]) - 1

        session = (await client.get(f"/v1/sessions/{sid}", headers=auth("v"))).json()
        assert session["environment_version"] == 1 and session["metrics"] == metrics
        old = (await client.get("/v1/environments/scan1?version=1", headers=auth("v"))).json()
        assert old["version"] == 1 and old["node_count"] == len(graph["nodes"])
        assert [n["id"] for n in old["nodes"]] == [n["id"] for n in graph["nodes"]]
        missing = await client.get("/v1/environments/scan1?version=9", headers=auth("v"))
        assert missing.status_code == 404 and "version 9" in missing.json()["detail"]
