"""What one benchmark run is: dataset, backend, ablation switches, protocol and where the output goes."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, model_validator

from app.core.episode import AgentConfig, Exclusion
from app.sim.data import default_data_dir

DATASETS = ("r2r:val_unseen", "r2r:val_seen", "r2r:train", "mapgpt72", "reverie:val_unseen", "synthetic:test")
# Extra splits the worlds also know (accepted, not advertised): warm-up sets for the experience-size sweep.
EXTRA_DATASETS = ("synthetic:train", "reverie:val_seen", "r2r:test")

Mode = Literal["http", "in-process"]
LeakProtocol = Literal["dataset-order", "other-paths", "other-scans"]
PolicyName = Literal["builtin", "llm"]


def builtin_param_types() -> dict[str, type]:
    """The tunable fields of app.core.builtin_policy.BuiltinParams, with their types (int or float)."""
    from app.core.builtin_policy import BuiltinParams

    return {f.name: int if f.type in ("int", int) else float for f in dataclasses.fields(BuiltinParams)}


def parse_builtin_params(pairs: list[str]) -> dict[str, int | float]:
    """`NAME=VALUE` pairs (as --param takes them) as BuiltinParams overrides; ValueError names a bad one."""
    types = builtin_param_types()
    out: dict[str, int | float] = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        name = name.strip()
        if not sep or name not in types:
            raise ValueError(f"--param takes NAME=VALUE with NAME one of {', '.join(types)}; got {pair!r}")
        out[name] = types[name](value)
    return out


class LLMEndpoint(BaseModel):
    """An OpenAI-compatible endpoint for the `llm` policy (in-process client, or the embedded server's env)."""

    base_url: str
    model: str
    api_key: str | None = None
    timeout_s: float = Field(default=60.0, gt=0)


class TokenPrices(BaseModel):
    """Prices per million tokens for the report's cost estimate. The defaults are an example (USD, of the order of
    a GPT-4o-class hosted API's list prices, where cached prompt tokens cost half), not a claim about any
    provider's prices: pass your own with --price-prompt / --price-cached / --price-completion."""

    prompt: float = Field(default=2.50, ge=0)
    cached: float = Field(default=1.25, ge=0)
    completion: float = Field(default=10.00, ge=0)


class BenchConfig(BaseModel):
    """Every switch of a run; stored verbatim in report.json so a run can be repeated."""

    dataset: str = "synthetic:test"
    limit: int | None = Field(default=None, ge=1)
    # Episodes skipped before --limit (after the shuffle): shards of one seeded sample for parallel fills.
    offset: int = Field(default=0, ge=0)
    seed: int = 0
    shuffle: bool = False
    mode: Mode = "http"
    server: str | None = None
    api_key: str | None = None
    concurrency: int = Field(default=1, ge=1, le=256)
    policy: PolicyName = "builtin"
    shots: int = Field(default=2, ge=0, le=10)
    cot: bool = True
    reflection: bool = True
    evaluator: bool = True
    protocol: LeakProtocol = "dataset-order"
    fresh_store: bool = True
    store_dir: Path | None = None
    # A frozen store built before the run: the first `store_size` experiences of this JSON Lines file (a fill's
    # experiences.jsonl) are put into the (fresh) store first.
    store_from: Path | None = None
    store_size: int | None = Field(default=None, ge=0)
    max_steps: int = Field(default=15, ge=1, le=100)
    # Fills: after an episode stops, walk on this many places (built-in policy, never stopping) so that reflection
    # judges the stop states beyond it too (in-process the simulator walks; over HTTP the service asks the robot,
    # `walk_on`); the episode's own trajectory and metrics are its stop's.
    look_past_stop: int = Field(default=0, ge=0, le=8)
    data_dir: Path | None = None
    llm: LLMEndpoint | None = None
    job_timeout_s: float = Field(default=300.0, gt=0)
    # Torch/OpenMP threads for the embedder (bench process in-process, server env otherwise); 0 = torch's default.
    torch_threads: int = Field(default=1, ge=0, le=256)
    # Embedding worker processes of the embedded server; None = one robot: 0 (the model in the server process,
    # as --in-process runs it), more robots: the server's default. Fixed by runs that compare robot counts.
    embedder_processes: int | None = Field(default=None, ge=0, le=64)
    # Overrides of the built-in policy's weights and thresholds (BuiltinParams), for tuning in-process.
    builtin_params: dict[str, int | float] = Field(default_factory=dict)
    # Prices per million tokens for the report's LLM cost estimate.
    prices: TokenPrices = Field(default_factory=TokenPrices)
    label: str | None = None

    def server_embedder_processes(self) -> int | None:
        """What the embedded server is started with (None: its own default)."""
        if self.embedder_processes is not None:
            return self.embedder_processes
        return 0 if self.concurrency == 1 else None

    @model_validator(mode="after")
    def _check(self) -> BenchConfig:
        if self.dataset not in DATASETS + EXTRA_DATASETS:
            raise ValueError(f"unknown dataset {self.dataset!r}; choose one of {', '.join(DATASETS)}")
        if self.server is not None and self.mode != "http":
            raise ValueError("--server talks HTTP; it cannot be combined with --in-process")
        if self.policy == "llm" and self.llm is None and self.server is None:
            raise ValueError(
                "the llm policy needs an OpenAI-compatible endpoint: --llm-base-url and --llm-model "
                "(or SEVLN_LLM_BASE_URL / SEVLN_LLM_MODEL), or --fake-llm"
            )
        if self.look_past_stop and (not self.reflection or self.policy != "builtin" or not self.evaluator):
            raise ValueError(
                "--look-past-stop walks on past each stop so that reflection judges those places: it needs "
                "reflection, the builtin policy and the reference path (over HTTP the sessions run tasks)"
            )
        if self.builtin_params:
            unknown = sorted(set(self.builtin_params) - set(builtin_param_types()))
            if unknown:
                raise ValueError(f"unknown built-in policy parameters: {', '.join(unknown)}")
            if self.mode != "in-process":
                raise ValueError(
                    "--param tunes the in-process policy: add --in-process (a server builds its own)"
                )
        return self

    def store_problem(self, *, external_server: bool) -> str | None:
        """Why the store switches cannot work (a kept store needs a place to live), or None."""
        if not self.fresh_store and self.store_dir is None and not external_server:
            return "--keep-store needs --store-dir (where the kept store lives) or --server"
        return None

    def agent_config(self, exclude: Exclusion | None = None) -> AgentConfig:
        """The per-session `config` the robot sends (contract v1; `exclude` is the protocol's exclusion)."""
        return AgentConfig(
            policy=self.policy,
            shots=self.shots,
            cot=self.cot,
            reflection=self.reflection,
            max_steps=self.max_steps,
            exclude=exclude,
            look_past_stop=self.look_past_stop,
        )

    def resolved_data_dir(self) -> Path:
        """--data-dir, else SEVLN_DATA_DIR, else ./data."""
        return self.data_dir or default_data_dir()

    def describe(self) -> str:
        """A one-line human label of the run."""
        if self.label:
            return self.label
        parts = [self.dataset, self.mode, self.policy, f"{self.shots}-shot"]
        parts += [] if self.cot else ["no-CoT"]
        parts += [] if self.reflection else ["no-reflection"]
        parts += [] if self.evaluator else ["no-evaluator"]
        parts += [] if self.protocol == "dataset-order" else [self.protocol]
        if self.store_from is not None:
            size = "all" if self.store_size is None else f"{self.store_size:,}"
            parts.append(f"store: {size} from {self.store_from.parent.name}/{self.store_from.name}")
        parts += [f"look past stop {self.look_past_stop}"] if self.look_past_stop else []
        parts += [f"{k}={v:g}" for k, v in sorted(self.builtin_params.items())]
        return " · ".join(parts)
