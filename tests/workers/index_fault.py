"""A real server process that dies between an experience's SQL commit and its index write (test_index_fault.py).

    python -m tests.workers.index_fault VAR_DIR OP     (OP: create, patch, delete, import, reflection)

It opens the app on the embedded default under VAR_DIR, prepares what OP needs, then arms the kill: the first
index sync after a commit ends the process with os._exit(137), as SIGKILL would, before anything reaches the
index. Prints the id OP wrote before it dies."""

from __future__ import annotations

import asyncio
import json
import os
import sys
from pathlib import Path
from typing import Any

from app.main import create_app
from app.services.experiences.service import ExperienceService
from app.sim.synthetic import SyntheticWorld
from tests.robot import drive, register
from tests.service import make_settings, running

WORLD = SyntheticWorld(seed=5, houses=2)
BODY: dict[str, Any] = {"landmarks": ["sofa", "lamp"], "instruction": "Walk past the sofa to the lamp."}


def arm() -> None:
    async def die(*_args: Any, **_kwargs: Any) -> int:
        os._exit(137)

    ExperienceService.sync_index = die  # type: ignore[method-assign]


async def main(var_dir: Path, op: str) -> None:
    settings = make_settings(var_dir, embedder_processes=0, experience_admission="open")
    async with running(create_app(settings)) as client:
        made = (await client.post("/v1/experiences", json={**BODY, "id": "exp_base"})).json()
        print(made["id"], flush=True)
        arm()
        if op == "create":
            print("exp_new", flush=True)
            await client.post("/v1/experiences", json={**BODY, "id": "exp_new"})
        elif op == "patch":
            await client.patch("/v1/experiences/exp_base", json={"status": "archived"})
        elif op == "delete":
            await client.delete("/v1/experiences/exp_base")
        elif op == "import":
            lines = [{**BODY, "id": f"exp_imp_{i}", "version": 1} for i in range(3)]
            body = "".join(json.dumps(x) + "\n" for x in lines)
            await client.post(
                "/v1/experiences/import", content=body, headers={"content-type": "application/x-ndjson"}
            )
        elif op == "reflection":
            episode = WORLD.episodes("synthetic:test")[0]
            await register(client, WORLD, episode.scan)
            session, _, _ = await drive(client, WORLD, episode)
            await client.post(f"/v1/sessions/{session['id']}/finish", json={"reference_path": episode.path})
            await asyncio.sleep(60)  # the embedded worker reflects, commits, and dies before indexing
    raise SystemExit(f"{op}: the process was not killed")


if __name__ == "__main__":
    asyncio.run(main(Path(sys.argv[1]), sys.argv[2]))
