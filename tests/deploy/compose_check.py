"""A semantic check of docker-compose.yml and the Dockerfile it builds: what `docker compose config` would
refuse, and what would start but not work (a URL at a host or port no service answers on, a health check on
the wrong port or path, a command the image does not have).

Docker is not available here, so this reads the files: `load_compose` parses the YAML (anchors and `<<` merges
included) and interpolates `${VAR}`, `${VAR:-default}` and `${VAR:?error}` the way compose does;
`check_compose` returns every problem it finds as a sentence (an empty list means the file is sound).
"""

from __future__ import annotations

import json
import re
import shlex
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import yaml
from pydantic import ValidationError

REPO_ROOT = Path(__file__).resolve().parents[2]
COMPOSE_FILE = REPO_ROOT / "docker-compose.yml"
# How docs/deployment.md starts the scaled topology.
# keys of at least 32 characters, as SEVLN_API_KEYS requires
UP_ENV = {
    "SEVLN_API_KEYS": ",".join(
        f"{role}-secret-padded-to-thirty-two-characters:{role}" for role in ("robot", "viewer", "admin")
    )
}
SCALED_SERVICES = ("api", "worker", "chroma", "postgres", "redis")
URL_SETTINGS = ("SEVLN_DATABASE_URL", "SEVLN_CHROMA_URL", "SEVLN_QUEUE_URL", "SEVLN_EVENTS_URL")
CONDITIONS = {"service_started", "service_healthy", "service_completed_successfully"}
LOOPBACK = {"127.0.0.1", "localhost", "::1"}


class InterpolationError(ValueError):
    """A `${VAR:?message}` whose variable is unset (compose refuses the file)."""


# -- parsing ---------------------------------------------------------------------------------------------------

_VAR = re.compile(
    r"\$(?:\$|\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}|(?P<bare>[A-Za-z_][A-Za-z0-9_]*))"
)


def interpolate(value: Any, env: Mapping[str, str]) -> Any:
    """Compose's variable substitution over every string value (mapping keys are left alone)."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def one(match: re.Match[str]) -> str:
        if match.group(0) == "$$":
            return "$"
        name = match.group("name") or match.group("bare")
        op, arg = match.group("op"), match.group("arg") or ""
        current = env.get(name)
        unset = current is None or (op is not None and op.startswith(":") and current == "")
        if op in (":-", "-"):
            return arg if unset else str(current)
        if op in (":?", "?"):
            if unset:
                raise InterpolationError(f"required variable {name} is missing a value: {arg}")
            return str(current)
        return "" if current is None else current

    return _VAR.sub(one, value)


def load_compose(path: Path = COMPOSE_FILE, env: Mapping[str, str] = UP_ENV) -> dict[str, Any]:
    """The compose file as compose sees it after parsing and interpolation."""
    doc = yaml.safe_load(path.read_text())
    if not isinstance(doc, dict):
        raise ValueError(f"{path.name} is not a mapping")
    return interpolate(doc, env)


@dataclass
class Dockerfile:
    """The instructions of a Dockerfile this check cares about."""

    args: set[str] = field(default_factory=set)
    env: dict[str, str] = field(default_factory=dict)
    copy_sources: list[str] = field(default_factory=list)
    cmd: list[str] | None = None
    healthcheck: bool = False

    @classmethod
    def parse(cls, text: str) -> Dockerfile:
        out = cls()
        joined = re.sub(
            r"\\\n", " ", "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("#"))
        )
        for line in joined.splitlines():
            word, _, rest = line.strip().partition(" ")
            word, rest = word.upper(), rest.strip()
            if word == "ARG":
                out.args.add(rest.split("=", 1)[0])
            elif word == "ENV":
                out.env.update(tok.split("=", 1) for tok in shlex.split(rest) if "=" in tok)
            elif word == "COPY":
                parts = [p for p in shlex.split(rest) if not p.startswith("--")]
                out.copy_sources.extend(parts[:-1])
            elif word == "CMD":
                out.cmd = json.loads(rest) if rest.startswith("[") else ["/bin/sh", "-c", rest]
            elif word == "HEALTHCHECK":
                out.healthcheck = not rest.upper().startswith("NONE")
        return out


# -- the model of one service ------------------------------------------------------------------------------------


@dataclass
class Service:
    name: str
    spec: dict[str, Any]
    dockerfile: Dockerfile | None  # when it is built from one in the repository

    @property
    def profiles(self) -> list[str]:
        return list(self.spec.get("profiles") or [])

    @property
    def command(self) -> list[str]:
        cmd = self.spec.get("command")
        if cmd is None:
            return list(self.dockerfile.cmd or []) if self.dockerfile else []
        return shlex.split(cmd) if isinstance(cmd, str) else [str(c) for c in cmd]

    @property
    def environment(self) -> dict[str, str]:
        """The container's environment: the image's ENV under the service's `environment`."""
        raw = self.spec.get("environment") or {}
        if isinstance(raw, list):
            raw = dict(item.split("=", 1) if "=" in item else (item, "") for item in raw)
        base = dict(self.dockerfile.env) if self.dockerfile else {}
        return base | {str(k): "" if v is None else str(v) for k, v in raw.items()}

    @property
    def depends_on(self) -> dict[str, str]:
        raw = self.spec.get("depends_on") or {}
        if isinstance(raw, list):
            return {str(name): "service_started" for name in raw}
        return {str(name): (cfg or {}).get("condition", "service_started") for name, cfg in raw.items()}

    @property
    def has_healthcheck(self) -> bool:
        hc = self.spec.get("healthcheck")
        if hc is not None:
            test = hc.get("test")
            return not hc.get("disable") and bool(test) and test != ["NONE"]
        return bool(self.dockerfile and self.dockerfile.healthcheck)

    @property
    def healthcheck_text(self) -> str:
        test = (self.spec.get("healthcheck") or {}).get("test") or []
        return test if isinstance(test, str) else " ".join(str(t) for t in test)

    @property
    def image(self) -> str:
        return str(self.spec.get("image") or "")

    def runs(self, *argv: str) -> bool:
        return self.command[: len(argv)] == list(argv)

    @property
    def kind(self) -> str | None:
        """postgres, redis, chroma, api or worker: what answers in this container."""
        image = self.image.split("/")[-1].split(":")[0]
        if image in ("postgres", "redis") and not self.spec.get("build"):
            return image
        if self.runs("chroma", "run"):
            return "chroma"
        if self.runs("sevln", "serve"):
            return "api"
        if self.runs("sevln", "worker"):
            return "worker"
        return None

    def option(self, flag: str) -> str | None:
        cmd = self.command
        for i, tok in enumerate(cmd):
            if tok == flag and i + 1 < len(cmd):
                return cmd[i + 1]
            if tok.startswith(flag + "="):
                return tok.split("=", 1)[1]
        return None

    @property
    def port(self) -> int | None:
        """The port the server inside listens on (None: not known, or not a number)."""
        kind = self.kind
        if kind == "postgres":
            value: Any = self.environment.get("PGPORT") or 5432
        elif kind == "redis":
            value = self.option("--port") or 6379
        elif kind == "chroma":
            value = self.option("--port") or 8000
        elif kind == "api":
            from app.settings import Settings

            value = (
                self.option("--port")
                or self.environment.get("SEVLN_PORT")
                or Settings.model_fields["port"].default
            )
        else:
            return None
        return int(value) if str(value).isdigit() else None

    @property
    def replicas(self) -> int:
        return int((self.spec.get("deploy") or {}).get("replicas", 1))


def _published(entry: Any) -> tuple[str | None, list[int], int]:
    """(host ip, published host ports, container port) of one `ports` entry."""
    if isinstance(entry, dict):
        published = str(entry.get("published") or "")
        ip, target = entry.get("host_ip"), int(entry["target"])
    else:
        text = str(entry).split("/")[0]
        parts = text.rsplit(":", 2)
        target = int(parts[-1])
        published = parts[-2] if len(parts) >= 2 else ""
        ip = parts[0] if len(parts) == 3 else None
    if not published:
        return ip, [], target
    low, _, high = published.partition("-")
    return ip, list(range(int(low), int(high or low) + 1)), target


# -- the check -----------------------------------------------------------------------------------------------------


def check_compose(
    doc: dict[str, Any],
    root: Path = REPO_ROOT,
    *,
    read: Callable[[Path], str] = lambda p: p.read_text(),
) -> list[str]:
    """Every problem of the parsed, interpolated compose document (an empty list: none)."""
    problems: list[str] = []
    raw_services = doc.get("services")
    if not isinstance(raw_services, dict) or not raw_services:
        return ["the file defines no services"]
    volumes = set((doc.get("volumes") or {}).keys())

    services: dict[str, Service] = {}
    builds: dict[str, tuple[str, Any]] = {}
    for name, spec in raw_services.items():
        spec = spec or {}
        dockerfile = None
        if "build" in spec:
            dockerfile = _check_build(name, spec, root, read, problems)
            if spec.get("image"):
                first = builds.setdefault(spec["image"], (name, spec["build"]))
                if first[1] != spec["build"]:
                    problems.append(
                        f"{name} and {first[0]} tag different builds as the same image {spec['image']}"
                    )
        elif not spec.get("image"):
            problems.append(f"{name} has neither an image nor a build")
        services[name] = Service(name, spec, dockerfile)

    for name in SCALED_SERVICES:
        if name not in services:
            problems.append(f"the scaled topology has no {name} service")
        elif services[name].profiles:
            problems.append(
                f"{name} is in profiles {services[name].profiles}: a plain `docker compose up` skips it"
            )

    if "api" in services and services["api"].replicas < 2:
        problems.append(
            f"api runs {services['api'].replicas} replica(s): the scaled topology has two API processes"
        )

    expected = {"api": ("sevln", "serve"), "worker": ("sevln", "worker"), "chroma": ("chroma", "run")}
    for name, argv in expected.items():
        if name in services and not services[name].runs(*argv):
            problems.append(f"{name} runs {services[name].command} instead of `{' '.join(argv)}`")

    for name in ("api", "worker"):
        if name in services and services[name].dockerfile is None and "build" not in services[name].spec:
            problems.append(f"{name} does not build its image from the repository's Dockerfile (no build)")

    scripts = _console_scripts(root)
    for svc in services.values():
        _check_service(svc, services, volumes, scripts, root, problems)
    _check_cycles(services, problems)
    return problems


def _check_build(
    name: str, spec: dict[str, Any], root: Path, read: Callable[[Path], str], problems: list[str]
) -> Dockerfile | None:
    build = spec["build"]
    build = {"context": build} if isinstance(build, str) else dict(build)
    context = (root / str(build.get("context", "."))).resolve()
    path = context / str(build.get("dockerfile", "Dockerfile"))
    if not path.is_file():
        problems.append(
            f"{name} builds from {path.relative_to(root) if path.is_relative_to(root) else path}, which does not exist"
        )
        return None
    dockerfile = Dockerfile.parse(read(path))
    args = build.get("args") or {}
    names = args.keys() if isinstance(args, dict) else [a.split("=", 1)[0] for a in args]
    for arg in names:
        if arg not in dockerfile.args:
            problems.append(f"{name} passes build arg {arg}, which {path.name} does not declare")
    for src in dockerfile.copy_sources:
        if not (context / src).exists():
            problems.append(f"{path.name} copies {src}, which is not in the build context {context.name}")
    for package in _packages(root):
        if package not in dockerfile.copy_sources:
            problems.append(
                f"{path.name} does not copy the package {package}/, which `pip install .` installs (and whose "
                "entry points the image's sevln loads)"
            )
    return dockerfile


def _packages(root: Path) -> list[str]:
    """Top-level packages the wheel installs ([tool.setuptools.packages.find] include patterns)."""
    import tomllib

    find = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    return sorted({pattern.rstrip("*").split(".")[0] for pattern in find.get("include", [])})


def _console_scripts(root: Path) -> dict[str, str]:
    """Executable name → the distribution that installs it (what `pip install .` puts on the image's PATH)."""
    import tomllib

    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    own = {script: project["name"] for script in project.get("scripts", {})}
    deps = {
        re.split(r"[\s<>=!~\[;]", d, maxsplit=1)[0].lower().replace("_", "-") for d in project["dependencies"]
    }
    found = {}
    for ep in entry_points(group="console_scripts"):
        dist = (ep.dist.name if ep.dist else "").lower().replace("_", "-")
        if dist in deps:
            found.setdefault(ep.name, dist)
    return found | own


def _check_service(
    svc: Service,
    services: dict[str, Service],
    volumes: set[str],
    scripts: dict[str, str],
    root: Path,
    problems: list[str],
) -> None:
    name = svc.name
    # dependencies
    for dep, condition in svc.depends_on.items():
        target = services.get(dep)
        if target is None:
            problems.append(f"{name} depends on {dep!r}, which is not a service")
            continue
        if condition not in CONDITIONS:
            problems.append(f"{name} waits for {dep} with the unknown condition {condition!r}")
        if condition == "service_healthy" and not target.has_healthcheck:
            problems.append(f"{name} waits for {dep} to be healthy, but {dep} has no health check")
        if target.profiles and not set(target.profiles) & set(svc.profiles):
            problems.append(f"{name} depends on {dep}, which only starts with profiles {target.profiles}")
    # health
    if not svc.has_healthcheck:
        problems.append(f"{name} has no health check")
    test = (svc.spec.get("healthcheck") or {}).get("test")
    if isinstance(test, list) and test and test[0] not in ("CMD", "CMD-SHELL", "NONE"):
        problems.append(f"{name}'s health check test starts with {test[0]!r}, not CMD, CMD-SHELL or NONE")
    _check_health_target(svc, root, problems)
    # the program it runs
    if svc.spec.get("build") and svc.command and svc.command[0] not in {*scripts, "python", "sh", "/bin/sh"}:
        problems.append(
            f"{name} runs {svc.command[0]!r}, which the image built from the repository does not install"
        )
    # volumes
    for entry in svc.spec.get("volumes") or []:
        source = entry.get("source") if isinstance(entry, dict) else str(entry).split(":")[0]
        kind = entry.get("type", "volume") if isinstance(entry, dict) else None
        named = source and not source.startswith((".", "/", "~")) and kind in (None, "volume")
        if named and source not in volumes:
            problems.append(f"{name} mounts the volume {source!r}, which the file does not declare")
    _check_data_on_volume(svc, volumes, problems)
    # published ports
    for entry in svc.spec.get("ports") or []:
        _ip, host_ports, target = _published(entry)
        if svc.port is not None and target != svc.port:
            problems.append(f"{name} publishes container port {target}, but it listens on {svc.port}")
        if svc.replicas > 1 and len(host_ports) < svc.replicas:
            problems.append(
                f"{name} runs {svc.replicas} replicas on {len(host_ports)} published host port(s)"
            )
    if svc.replicas < 1:
        problems.append(f"{name} runs {svc.replicas} replicas")
    if svc.kind in ("api", "worker"):
        _check_sevln(svc, services, problems)


def _check_health_target(svc: Service, root: Path, problems: list[str]) -> None:
    """A health check over HTTP must ask the port the service listens on, at a path it serves."""
    for url in re.findall(r"https?://[^\s'\"]+", svc.healthcheck_text):
        parts = urlsplit(url)
        if parts.hostname not in LOOPBACK:
            continue
        if svc.port is not None and (parts.port or 80) != svc.port:
            problems.append(f"{svc.name}'s health check asks port {parts.port}, but it listens on {svc.port}")
        if svc.kind == "api":
            paths = json.loads((root / "openapi" / "openapi.json").read_text())["paths"]
            if parts.path not in paths:
                problems.append(f"{svc.name}'s health check asks {parts.path}, which the API does not serve")


def _check_data_on_volume(svc: Service, volumes: set[str], problems: list[str]) -> None:
    """A stateful service keeps what it writes in a named volume, or `docker compose down` loses it."""
    data_dir = {
        "postgres": svc.environment.get("PGDATA") or "/var/lib/postgresql/data",
        "redis": "/data",
        "chroma": svc.option("--path") or "./chroma",
    }.get(svc.kind or "")
    if data_dir is None:
        return
    for entry in svc.spec.get("volumes") or []:
        source, target = (
            (entry.get("source"), entry.get("target"))
            if isinstance(entry, dict)
            else str(entry).split(":")[:2]
        )
        if source in volumes and (data_dir == target or data_dir.startswith(target.rstrip("/") + "/")):
            return
    problems.append(f"{svc.name} writes {data_dir}, which is on no named volume")


def _check_sevln(svc: Service, services: dict[str, Service], problems: list[str]) -> None:
    """The service's own settings: known names, valid values, and URLs at services that answer there."""
    from app.settings import Settings

    env = svc.environment
    known = {f"SEVLN_{f.upper()}" for f in Settings.model_fields}
    for key in env:
        if key.startswith("SEVLN_") and key not in known:
            problems.append(f"{svc.name} sets {key}, which is not a setting (Settings ignores it)")
    values = {k[len("SEVLN_") :].lower(): v for k, v in env.items() if k in known and v != ""}
    try:
        settings = _isolated_settings()(**values)
    except ValidationError as exc:
        problems.append(
            f"{svc.name}'s settings are invalid: {exc.errors()[0]['loc']} {exc.errors()[0]['msg']}"
        )
        return

    scaled = not svc.profiles
    wanted = {
        "SEVLN_DATABASE_URL": ("postgres", ("postgresql",)),
        "SEVLN_CHROMA_URL": ("chroma", ("http", "https")),
        "SEVLN_QUEUE_URL": ("redis", ("redis", "rediss")),
        "SEVLN_EVENTS_URL": ("redis", ("redis", "rediss")),
    }
    for key, (kind, schemes) in wanted.items():
        url = env.get(key, "")
        if not url:
            if scaled:
                problems.append(f"{svc.name} does not set {key}: its processes would each keep their own")
            continue
        _check_url(svc, key, url, kind, schemes, services, problems)

    if svc.kind == "worker" and not settings.queue_url:
        problems.append(f"{svc.name} runs `sevln worker` without SEVLN_QUEUE_URL (it refuses to start)")
    if svc.kind == "api":
        host = svc.option("--host") or settings.host
        if host not in LOOPBACK and settings.open_mode:
            problems.append(f"{svc.name} binds {host} without SEVLN_API_KEYS (`sevln serve` refuses)")
        has_worker = any(
            s.kind == "worker" and set(s.profiles) == set(svc.profiles) for s in services.values()
        )
        if has_worker and settings.embedded_worker:
            problems.append(
                f"{svc.name} runs the embedded worker beside the worker service (set SEVLN_EMBEDDED_WORKER=false)"
            )
    if svc.kind == "worker" and not svc.profiles:
        from arq.constants import health_check_key_suffix

        from app.services.jobs.queues import QUEUE_NAME

        key = QUEUE_NAME + health_check_key_suffix
        if key not in svc.healthcheck_text:
            problems.append(f"{svc.name}'s health check does not read arq's key {key!r}")


def _isolated_settings() -> type:
    """app.settings.Settings reading nothing but its arguments (no environment, no .env file)."""
    from pydantic_settings import SettingsConfigDict

    from app.settings import Settings

    class FromComposeOnly(Settings):
        model_config = SettingsConfigDict(
            env_prefix="SEVLN_COMPOSE_CHECK_UNUSED_", env_file=None, extra="ignore"
        )

    return FromComposeOnly


def _check_url(
    svc: Service,
    key: str,
    url: str,
    kind: str,
    schemes: tuple[str, ...],
    services: dict[str, Service],
    problems: list[str],
) -> None:
    parts = urlsplit(url)
    scheme = parts.scheme.split("+")[0]
    if scheme not in schemes:
        problems.append(f"{svc.name}'s {key} uses {parts.scheme}://, not one of {', '.join(schemes)}")
        return
    host = parts.hostname or ""
    target = services.get(host)
    if target is None:
        problems.append(f"{svc.name}'s {key} points at {host!r}, which is not a service")
        return
    if target.kind != kind:
        problems.append(
            f"{svc.name}'s {key} points at {host}, which runs {target.kind or 'something else'}, not {kind}"
        )
        return
    port = parts.port or {"http": 80, "https": 443, "redis": 6379, "rediss": 6379, "postgresql": 5432}.get(
        scheme
    )
    if port != target.port:
        problems.append(f"{svc.name}'s {key} asks {host} on port {port}, but {host} listens on {target.port}")
    if svc.depends_on.get(host) != "service_healthy":
        problems.append(f"{svc.name} uses {host} ({key}) without waiting for it to be healthy")
    if kind == "postgres":
        penv = target.environment
        user = penv.get("POSTGRES_USER") or "postgres"
        expected = (user, penv.get("POSTGRES_PASSWORD"), penv.get("POSTGRES_DB") or user)
        got = (parts.username, parts.password, parts.path.lstrip("/"))
        for what, want, have in zip(("user", "password", "database"), expected, got, strict=True):
            if want != have:
                problems.append(
                    f"{svc.name}'s {key} has the {what} {have!r}, but {host} is set up with {want!r}"
                )
    if kind == "redis" and parts.path.strip("/") and not parts.path.strip("/").isdigit():
        problems.append(f"{svc.name}'s {key} names the Redis database {parts.path!r}, not a number")


def _check_cycles(services: dict[str, Service], problems: list[str]) -> None:
    state: dict[str, int] = {}

    def visit(name: str, trail: list[str]) -> None:
        if state.get(name) == 2 or name not in services:
            return
        if state.get(name) == 1:
            cycle = trail[trail.index(name) :] + [name]
            problems.append(f"dependency cycle: {' -> '.join(cycle)}")
            return
        state[name] = 1
        for dep in services[name].depends_on:
            visit(dep, [*trail, name])
        state[name] = 2

    for name in services:
        visit(name, [])
