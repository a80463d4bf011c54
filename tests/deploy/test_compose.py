"""docker-compose.yml, checked as compose would read it (docker is not available here): the scaled topology's
services exist, start in order, point at each other on the right ports, answer their health checks and run
the programs the image built from the repository's Dockerfile installs. Each mutation test breaks one thing in
the parsed file and asserts the checker reports it, so the check of the real file cannot pass vacuously."""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import pytest

from .compose_check import (
    COMPOSE_FILE,
    REPO_ROOT,
    UP_ENV,
    Dockerfile,
    InterpolationError,
    check_compose,
    interpolate,
    load_compose,
)


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return load_compose()


def test_the_compose_file_is_sound(compose: dict[str, Any]) -> None:
    assert check_compose(compose) == []


def test_the_scaled_services_and_their_wiring(compose: dict[str, Any]) -> None:
    """The values the checker accepted, spelled out: what `docker compose up --build` starts."""
    services = compose["services"]
    assert {"api", "worker", "chroma", "postgres", "redis"} <= set(services)
    env = services["api"]["environment"]
    assert env["SEVLN_DATABASE_URL"] == "postgresql+psycopg://sevln:sevln@postgres:5432/sevln"
    assert env["SEVLN_CHROMA_URL"] == "http://chroma:8000"
    assert env["SEVLN_QUEUE_URL"] == env["SEVLN_EVENTS_URL"] == "redis://redis:6379/0"
    assert env["SEVLN_API_KEYS"] == UP_ENV["SEVLN_API_KEYS"]
    assert services["worker"]["environment"]["SEVLN_DATABASE_URL"] == env["SEVLN_DATABASE_URL"]
    assert services["api"]["deploy"]["replicas"] == 2
    assert services["api"]["ports"] == ["127.0.0.1:8001-8002:8000"]


def test_interpolation_follows_compose() -> None:
    env = {"SET": "x", "EMPTY": ""}
    assert interpolate("${SET}-${UNSET}-$$SET-$SET", env) == "x--$SET-x"
    assert interpolate("${EMPTY:-d} ${EMPTY-d} ${UNSET-d}", env) == "d  d"
    assert interpolate({"k": ["${SET:?needed}"]}, env) == {"k": ["x"]}
    with pytest.raises(InterpolationError, match="UNSET is missing a value: needed"):
        interpolate("${UNSET:?needed}", env)
    with pytest.raises(InterpolationError, match="EMPTY"):
        interpolate("${EMPTY:?needed}", env)


def test_compose_refuses_to_start_without_api_keys() -> None:
    with pytest.raises(InterpolationError, match="SEVLN_API_KEYS"):
        load_compose(COMPOSE_FILE, env={})


def test_the_compose_services_and_the_image_refuse_to_run_without_keys(compose: dict[str, Any]) -> None:
    """Open mode (no keys: everyone is admin) only where someone asks for it, never in a container."""
    for name in ("api", "worker", "sevln"):
        assert compose["services"][name]["environment"]["SEVLN_REQUIRE_KEYS"] == "true", name
    assert Dockerfile.parse((REPO_ROOT / "Dockerfile").read_text()).env["SEVLN_REQUIRE_KEYS"] == "true"


def test_a_postgres_password_from_the_environment_reaches_both_sides() -> None:
    doc = load_compose(COMPOSE_FILE, env={**UP_ENV, "POSTGRES_PASSWORD": "s3cret"})
    assert "sevln:s3cret@postgres" in doc["services"]["api"]["environment"]["SEVLN_DATABASE_URL"]
    assert check_compose(doc) == []


def test_the_dockerfile_is_parsed_for_what_compose_relies_on() -> None:
    df = Dockerfile.parse((REPO_ROOT / "Dockerfile").read_text())
    assert df.cmd == ["sevln", "serve"]
    assert df.healthcheck
    assert "TORCH_INDEX_URL" in df.args
    assert df.env["SEVLN_PORT"] == "8000" and df.env["SEVLN_HOST"] == "0.0.0.0"
    assert {"pyproject.toml", "app", "bench"} <= set(df.copy_sources)


# -- each mutation breaks one thing; the checker must say so -------------------------------------------------------


def _svc(doc: dict[str, Any], name: str) -> dict[str, Any]:
    return doc["services"][name]


def _set_env(name: str, key: str, value: str) -> Callable[[dict[str, Any]], None]:
    def mutate(doc: dict[str, Any]) -> None:
        # a copy: api and worker share the anchored mapping in the file
        _svc(doc, name)["environment"] = {**_svc(doc, name)["environment"], key: value}

    return mutate


def _rename_dependency(doc: dict[str, Any]) -> None:
    deps = _svc(doc, "api")["depends_on"]
    deps["postgress"] = deps.pop("postgres")


def _drop_redis_healthcheck(doc: dict[str, Any]) -> None:
    del _svc(doc, "redis")["healthcheck"]


def _typo_in_setting_name(doc: dict[str, Any]) -> None:
    env = dict(_svc(doc, "worker")["environment"])
    env["SEVLN_DATABSE_URL"] = env.pop("SEVLN_DATABASE_URL")
    _svc(doc, "worker")["environment"] = env


def _cycle(doc: dict[str, Any]) -> None:
    _svc(doc, "postgres")["depends_on"] = {"api": {"condition": "service_started"}}


def _set(path: tuple[str, ...], value: Any) -> Callable[[dict[str, Any]], None]:
    def mutate(doc: dict[str, Any]) -> None:
        node = doc
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = copy.deepcopy(value)

    return mutate


def _delete(path: tuple[str, ...]) -> Callable[[dict[str, Any]], None]:
    def mutate(doc: dict[str, Any]) -> None:
        node = doc
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]

    return mutate


MUTATIONS: list[Any] = [
    pytest.param(
        _rename_dependency, "api depends on 'postgress', which is not a service", id="depends-on-typo"
    ),
    pytest.param(
        _set_env("api", "SEVLN_DATABASE_URL", "postgresql+psycopg://sevln:sevln@postgre:5432/sevln"),
        "api's SEVLN_DATABASE_URL points at 'postgre', which is not a service",
        id="database-host-typo",
    ),
    pytest.param(
        _set_env("worker", "SEVLN_CHROMA_URL", "http://chroma:8001"),
        "worker's SEVLN_CHROMA_URL asks chroma on port 8001, but chroma listens on 8000",
        id="chroma-port",
    ),
    pytest.param(
        _set_env("api", "SEVLN_QUEUE_URL", "redis://postgres:5432/0"),
        "api's SEVLN_QUEUE_URL points at postgres, which runs postgres, not redis",
        id="queue-at-postgres",
    ),
    pytest.param(
        _set_env("api", "SEVLN_EVENTS_URL", "http://redis:6379"),
        "api's SEVLN_EVENTS_URL uses http://",
        id="events-scheme",
    ),
    pytest.param(
        _set_env("api", "SEVLN_DATABASE_URL", "sqlite+aiosqlite:////data/sevln.db"),
        "api's SEVLN_DATABASE_URL uses sqlite+aiosqlite://",
        id="database-not-shared",
    ),
    pytest.param(
        _set_env("worker", "SEVLN_DATABASE_URL", "postgresql+psycopg://sevln:wrong@postgres:5432/sevln"),
        "worker's SEVLN_DATABASE_URL has the password 'wrong', but postgres is set up with 'sevln'",
        id="database-password",
    ),
    pytest.param(
        _typo_in_setting_name,
        "worker sets SEVLN_DATABSE_URL, which is not a setting",
        id="setting-name-typo",
    ),
    pytest.param(
        _delete(("services", "api", "environment", "SEVLN_CHROMA_URL")),
        "api does not set SEVLN_CHROMA_URL",
        id="url-missing",
    ),
    pytest.param(
        _set_env("api", "SEVLN_EMBEDDED_WORKER", "true"),
        "api runs the embedded worker beside the worker service",
        id="embedded-worker-on",
    ),
    pytest.param(
        _set_env("api", "SEVLN_PORT", "eighty"),
        "api's settings are invalid: ('port',)",
        id="port-not-a-number",
    ),
    pytest.param(
        _delete(("services", "redis")),
        "the scaled topology has no redis service",
        id="service-missing",
    ),
    pytest.param(
        _drop_redis_healthcheck,
        "api waits for redis to be healthy, but redis has no health check",
        id="healthcheck-missing",
    ),
    pytest.param(
        _set(
            ("services", "chroma", "healthcheck", "test"),
            ["CMD", "curl", "-f", "http://127.0.0.1:9000/api/v2/heartbeat"],
        ),
        "chroma's health check asks port 9000, but it listens on 8000",
        id="healthcheck-port",
    ),
    pytest.param(
        _set(
            ("services", "api", "healthcheck", "test"),
            [
                "CMD",
                "python",
                "-c",
                "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/ready')",
            ],
        ),
        "api's health check asks /ready, which the API does not serve",
        id="healthcheck-path",
    ),
    pytest.param(
        _set(
            ("services", "worker", "healthcheck", "test"),
            ["CMD", "redis-cli", "-h", "redis", "exists", "arq:health"],
        ),
        "worker's health check does not read arq's key 'sevln:reflection:health-check'",
        id="worker-healthcheck-key",
    ),
    pytest.param(
        _set(("services", "worker", "command"), ["sevln", "work"]),
        "worker runs ['sevln', 'work'] instead of `sevln worker`",
        id="worker-command",
    ),
    pytest.param(
        _set(("services", "chroma", "command"), "chromadb run --path /data/chroma --port 8000"),
        "chroma runs 'chromadb', which the image built from the repository does not install",
        id="chroma-executable",
    ),
    pytest.param(
        _set(("services", "chroma", "command"), ["chroma", "run", "--path", "/tmp/chroma", "--port", "8000"]),
        "chroma writes /tmp/chroma, which is on no named volume",
        id="chroma-data-off-volume",
    ),
    pytest.param(
        _set(("services", "api", "build"), {"context": "./app"}),
        "api builds from app/Dockerfile, which does not exist",
        id="build-context",
    ),
    pytest.param(
        _delete(("services", "worker", "build")),
        "worker does not build its image from the repository's Dockerfile",
        id="build-missing",
    ),
    pytest.param(
        _set(("services", "worker", "build"), {"context": ".", "args": {"TORCH_INDEX": "x"}}),
        "worker passes build arg TORCH_INDEX, which Dockerfile does not declare",
        id="build-arg",
    ),
    pytest.param(
        _set(("services", "worker", "build"), {"context": ".", "dockerfile": "Dockerfile.gpu"}),
        "worker builds from Dockerfile.gpu, which does not exist",
        id="dockerfile-name",
    ),
    pytest.param(
        _set(("services", "redis", "volumes"), ["redis-dta:/data"]),
        "redis mounts the volume 'redis-dta', which the file does not declare",
        id="undeclared-volume",
    ),
    pytest.param(
        _set(("services", "api", "deploy", "replicas"), 3),
        "api runs 3 replicas on 2 published host port(s)",
        id="replicas-beyond-ports",
    ),
    pytest.param(
        _set(("services", "api", "ports"), ["127.0.0.1:8001-8002:9000"]),
        "api publishes container port 9000, but it listens on 8000",
        id="published-port",
    ),
    pytest.param(
        _set(("services", "postgres", "profiles"), ["db"]),
        "api depends on postgres, which only starts with profiles ['db']",
        id="dependency-in-profile",
    ),
    pytest.param(_cycle, "dependency cycle: ", id="dependency-cycle"),
]


@pytest.mark.parametrize(("mutate", "expected"), MUTATIONS)
def test_a_broken_compose_file_is_reported(
    compose: dict[str, Any], mutate: Callable[[dict[str, Any]], None], expected: str
) -> None:
    doc = copy.deepcopy(compose)
    mutate(doc)
    problems = check_compose(doc)
    assert any(expected in p for p in problems), problems


def test_a_dockerfile_that_copies_a_missing_path_is_reported(compose: dict[str, Any]) -> None:
    real = (REPO_ROOT / "Dockerfile").read_text()
    broken = real.replace("COPY app ./app", "COPY sevln ./sevln")
    assert broken != real
    problems = check_compose(
        compose, read=lambda path: broken if path.name == "Dockerfile" else path.read_text()
    )
    assert any(
        p.startswith("Dockerfile copies sevln, which is not in the build context") for p in problems
    ), problems


def test_a_dockerfile_that_leaves_out_an_installed_package_is_reported(compose: dict[str, Any]) -> None:
    real = (REPO_ROOT / "Dockerfile").read_text()
    broken = real.replace("COPY bench ./bench\n", "")
    assert broken != real
    problems = check_compose(
        compose, read=lambda path: broken if path.name == "Dockerfile" else path.read_text()
    )
    assert any(p.startswith("Dockerfile does not copy the package bench/") for p in problems), problems
