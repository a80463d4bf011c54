"""One settings object for the service, read from the environment (prefix SEVLN_) and an optional .env file."""

from __future__ import annotations

import os
from functools import cached_property
from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from app.core.fleet import DEFAULT_FLEET, valid_fleet_id
from app.core.observation import MAX_IMAGE

Role = Literal["robot", "viewer", "admin", "operator"]
ROLES: tuple[Role, ...] = ("robot", "viewer", "admin", "operator")
LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost", "::1", "[::1]"})
# A bootstrap key must be long enough that guessing is hopeless even where an address is not locked out
# (a valid key keeps working while its address is): 32 characters of a random alphabet are well over 128 bits.
MIN_KEY_CHARS = 32


class Settings(BaseSettings):
    """Unset URLs mean the embedded default: SQLite + Chroma PersistentClient under `var_dir`, in-process bus."""

    # hide_input_in_errors: a refused setting (SEVLN_API_KEYS, SEVLN_LLM_API_KEY) is never echoed in the error.
    model_config = SettingsConfigDict(
        env_prefix="SEVLN_", env_file=".env", extra="ignore", hide_input_in_errors=True
    )

    var_dir: Path = Path("var")
    database_url: str | None = None
    chroma_url: str | None = None
    chroma_path: Path | None = None
    queue_url: str | None = None
    events_url: str | None = None
    data_dir: Path | None = None

    api_keys: str = ""
    # Refuse to start without SEVLN_API_KEYS (open mode: every caller is admin and operator). The image and the
    # compose file set it; a developer's `sevln serve` on loopback leaves it off.
    require_keys: bool = False
    # How long a key created through the API is trusted after its last look-up in SQL: a revocation or rotation
    # reaches every other API process within this many seconds (this process at once).
    key_cache_s: float = Field(default=5.0, ge=0)

    llm_base_url: str | None = None
    llm_model: str | None = None
    llm_api_key: str | None = None
    llm_timeout_s: float = Field(default=60.0, gt=0)
    llm_vision: bool = False
    # The policy of a session whose config names none; "llm" needs SEVLN_LLM_BASE_URL and SEVLN_LLM_MODEL.
    default_policy: Literal["builtin", "llm"] = "builtin"
    # Which new experiences land active (retrieved at once): "verified" only those the server scored against a
    # registered environment and reference path with no feedback text; the rest wait quarantined for an admin.
    # "open" admits every one (docs/service.md, "Poisoning guard").
    experience_admission: Literal["verified", "open"] = "verified"

    embedding_model_path: Path | None = None
    # Worker processes that run the embedding model; None = auto (one per CPU, at most 4; none on one CPU),
    # 0 = in the server process. See app.adapters.embedder.ProcessPoolEmbedder for why.
    embedder_processes: int | None = Field(default=None, ge=0, le=64)

    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)

    embedded_worker: bool = True
    job_lease_s: float = Field(default=120.0, gt=0)
    job_max_attempts: int = Field(default=3, ge=1)
    worker_poll_s: float = Field(default=1.0, gt=0)
    job_retry_backoff_s: float = Field(default=1.0, gt=0)
    worker_concurrency: int = Field(default=2, ge=1)
    # How long one attempt of a job may run (its heartbeat keeps the lease, which only detects a dead worker).
    job_timeout_s: float = Field(default=600.0, gt=0)

    ws_queue_size: int = Field(default=256, ge=1)
    max_image_chars: int = Field(default=2_000_000, ge=1, le=MAX_IMAGE)
    # The body limit of the two routes that carry large bodies (a step's observation with its images, an
    # environment's graph); every other route's body is held to max_small_body_bytes.
    max_body_bytes: int = Field(default=32_000_000, ge=1024)
    max_small_body_bytes: int = Field(default=1_000_000, ge=1024)
    # POST /v1/experiences/import streams its body: it counts the bytes itself (chunked uploads too) against
    # this limit, applies `import_batch` lines per SQL transaction, and may pause between batches.
    max_import_bytes: int = Field(default=4_000_000_000, ge=1024)

    # What the service keeps of a step's observation: its images only when asked (else each image's size and
    # SHA-256), and the observation itself for this many days (0: for ever); the step's decision stays.
    keep_step_images: bool = False
    step_observation_retention_days: float = Field(default=30.0, ge=0)
    retention_sweep_s: float = Field(default=3600.0, gt=0)
    # Per-fleet quotas (an operator may set a fleet's own with PATCH /v1/fleets/{id}): 409 QuotaExceeded past them.
    quota_sessions: int = Field(default=100_000, ge=0)
    quota_environments: int = Field(default=1_000, ge=0)
    quota_experiences: int = Field(default=1_000_000, ge=0)
    quota_bytes: int = Field(default=10_000_000_000, ge=0)
    import_batch: int = Field(default=256, ge=1, le=5000)
    import_pause_s: float = Field(default=0.0, ge=0, le=10)

    @field_validator("api_keys")
    @classmethod
    def _check_keys(cls, value: str) -> str:
        _parse_keys(value)
        return value

    @model_validator(mode="after")
    def _check_required_keys(self) -> Settings:
        if self.require_keys and not self.keys:
            raise ValueError(
                "SEVLN_REQUIRE_KEYS is on but SEVLN_API_KEYS is empty: refusing to start in open mode, where "
                "every caller is admin and operator (set SEVLN_API_KEYS='key:role,...' with keys of at least "
                f"{MIN_KEY_CHARS} characters)"
            )
        return self

    @cached_property
    def keys(self) -> dict[str, tuple[Role, str]]:
        """Bootstrap API key → (role, fleet), from `key:role` (fleet `default`) or `key:role@fleet`."""
        return _parse_keys(self.api_keys)

    @property
    def open_mode(self) -> bool:
        """No bootstrap keys: every caller is admin of the default fleet and operator, and the server must stay on
        loopback (keys created through the API are then ignored: open mode knows no keys)."""
        return not self.keys

    @property
    def sql_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite+aiosqlite:///{(self.var_dir / 'sevln.db').resolve()}"

    @property
    def chroma_dir(self) -> Path:
        return self.chroma_path or self.var_dir / "chroma"

    @property
    def embedder_workers(self) -> int:
        """How many embedding worker processes to start (resolves `embedder_processes=None`)."""
        if self.embedder_processes is not None:
            return self.embedder_processes
        return default_embedder_workers()

    @property
    def llm_configured(self) -> bool:
        return bool(self.llm_base_url and self.llm_model)

    @property
    def session_default_policy(self) -> Literal["builtin", "llm"]:
        """SEVLN_DEFAULT_POLICY, except that without an LLM the default stays builtin."""
        return self.default_policy if self.llm_configured else "builtin"

    # Requests per API key (per client address in open mode) in the `limits` notation: "1200/minute",
    # "20/second;1000/hour", or "off". Counted in Redis when SEVLN_EVENTS_URL or SEVLN_QUEUE_URL is set.
    rate_limit: str = "1200/minute"
    # Requests answered 401 (unknown, revoked or missing key) per client address, then 429 for that address
    # until the window ends: the per-key limit cannot stop guessing with a new key each time. "off" to disable.
    auth_failure_limit: str = "60/minute"
    # Open event streams (WebSockets) per API key (per client address in open mode).
    ws_max_per_key: int = Field(default=100, ge=1)
    # `sevln serve` on SIGTERM: how long in-flight requests may take to finish before they are cut off.
    shutdown_grace_s: float = Field(default=15.0, gt=0)

    @field_validator("rate_limit", "auth_failure_limit")
    @classmethod
    def _check_rate_limit(cls, value: str, info: ValidationInfo) -> str:
        from limits import parse_many

        if value.strip().lower() not in ("", "off", "none", "0"):
            try:
                parse_many(value)
            except ValueError as exc:
                raise ValueError(
                    f"SEVLN_{str(info.field_name).upper()} must look like '1200/minute' or "
                    "'20/second;1000/hour', or be off"
                ) from exc
        return value


def default_embedder_workers() -> int:
    """Embedding worker processes when none are configured: one per CPU, at most 4; none on one CPU."""
    cpus = os.cpu_count() or 1
    return 0 if cpus < 2 else min(cpus, 4)


def _parse_keys(raw: str) -> dict[str, tuple[Role, str]]:
    keys: dict[str, tuple[Role, str]] = {}
    number = 0
    for item in (part.strip() for part in raw.split(",")):
        if not item:
            continue
        number += 1
        key, sep, grant = item.rpartition(":")
        role, _, fleet = grant.partition("@")
        fleet = fleet or DEFAULT_FLEET
        if not sep or not key or role not in ROLES or not valid_fleet_id(fleet):
            raise ValueError(
                "SEVLN_API_KEYS entries must look like key:role or key:role@fleet with role in "
                f"{', '.join(ROLES)} and a fleet of lower-case letters, digits and dashes"
            )
        if len(key) < MIN_KEY_CHARS:
            raise ValueError(
                f"SEVLN_API_KEYS: the key of the {_ordinal(number)} entry ({role}@{fleet}) has {len(key)} "
                f"characters; bootstrap keys must have at least {MIN_KEY_CHARS} characters (generate one with "
                "`python -c 'import secrets; print(secrets.token_urlsafe(32))'`)"
            )
        keys[key] = (role, fleet)  # type: ignore[assignment]
    return keys


def _ordinal(n: int) -> str:
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


OPEN_MODE_WARNING = (
    "open mode: SEVLN_API_KEYS is not set, so every caller is admin of the default fleet and operator of all "
    "fleets, and the server answers loopback only; set SEVLN_API_KEYS (and SEVLN_REQUIRE_KEYS=true) to serve others"
)


def is_loopback(host: str) -> bool:
    """True for addresses that only this machine can reach."""
    return host in LOOPBACK_HOSTS or host.startswith("127.")
