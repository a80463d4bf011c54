"""docker-compose.yml describes the scaled topology: two API replicas, a worker, Chroma, PostgreSQL, Redis."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

COMPOSE = Path(__file__).resolve().parents[1] / "docker-compose.yml"
SCALED = ("api", "worker", "chroma", "postgres", "redis")


def _compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text())


def test_compose_names_the_scaled_services_with_health_checks_and_volumes() -> None:
    doc = _compose()
    services = doc["services"]
    assert set(SCALED) <= set(services)
    for name in SCALED:
        assert services[name].get("healthcheck", {}).get("test"), f"{name} has no health check"
        assert "profiles" not in services[name], f"{name} must start with a plain `docker compose up`"
    assert services["api"]["deploy"]["replicas"] == 2
    volumes = set(doc["volumes"])
    for name in ("chroma", "postgres", "redis"):
        mounts = [str(v).split(":")[0] for v in services[name]["volumes"]]
        assert any(m in volumes for m in mounts), f"{name} keeps its data in no named volume"


def test_api_and_worker_point_at_the_shared_engines() -> None:
    services = _compose()["services"]
    for name in ("api", "worker"):
        env = services[name]["environment"]
        assert (
            env["SEVLN_DATABASE_URL"].startswith("postgresql+psycopg://")
            and "@postgres:" in env["SEVLN_DATABASE_URL"]
        )
        assert env["SEVLN_CHROMA_URL"] == "http://chroma:8000"
        assert env["SEVLN_QUEUE_URL"].startswith("redis://redis:")
        assert env["SEVLN_EVENTS_URL"].startswith("redis://redis:")
    assert services["api"]["environment"]["SEVLN_EMBEDDED_WORKER"] == "false"
    assert services["worker"]["command"] == ["sevln", "worker"]
    assert services["chroma"]["command"][:2] == ["chroma", "run"]
    for name in ("api", "worker"):
        needs = services[name]["depends_on"]
        assert all(needs[dep]["condition"] == "service_healthy" for dep in ("postgres", "redis", "chroma"))
