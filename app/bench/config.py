"""What one benchmark run is: dataset, backend, ablation switches, protocol and where the output goes."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, model_validator

from app.core.episode import AgentConfig

DATASETS = ("r2r:val_unseen", "r2r:val_seen", "r2r:train", "mapgpt72", "reverie:val_unseen", "synthetic:test")
# Extra splits the worlds also know (accepted, not advertised): warm-up sets for the experience-size sweep.
EXTRA_DATASETS = ("synthetic:train", "reverie:val_seen", "r2r:test")

Mode = Literal["http", "in-process"]
LeakProtocol = Literal["dataset-order", "other-paths", "other-scans"]
PolicyName = Literal["builtin", "llm"]
DEFAULT_DATA_DIR = Path("../shared/data")


class LLMEndpoint(BaseModel):
    """An OpenAI-compatible endpoint for the `llm` policy (in-process client, or the embedded server's env)."""

    base_url: str
    model: str
    api_key: str | None = None
    timeout_s: float = Field(default=60.0, gt=0)


class BenchConfig(BaseModel):
    """Every switch of a run; stored verbatim in report.json so a run can be repeated."""

    dataset: str = "synthetic:test"
    limit: int | None = Field(default=None, ge=1)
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
    max_steps: int = Field(default=15, ge=1, le=100)
    data_dir: Path | None = None
    llm: LLMEndpoint | None = None
    job_timeout_s: float = Field(default=300.0, gt=0)
    # Torch/OpenMP threads for the embedder (bench process in-process, server env otherwise); 0 = torch's default.
    torch_threads: int = Field(default=1, ge=0, le=256)
    # Embedding worker processes of the embedded server; None = one robot: 0 (the model in the server process,
    # as --in-process runs it), more robots: the server's default. Fixed by runs that compare robot counts.
    embedder_processes: int | None = Field(default=None, ge=0, le=64)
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
        return self

    def store_problem(self, *, external_server: bool) -> str | None:
        """Why the store switches cannot work (a kept store needs a place to live), or None."""
        if not self.fresh_store and self.store_dir is None and not external_server:
            return "--keep-store needs --store-dir (where the kept store lives) or --server"
        return None

    def agent_config(self) -> AgentConfig:
        """The per-session `config` the robot sends (contract v1)."""
        return AgentConfig(
            policy=self.policy,
            shots=self.shots,
            cot=self.cot,
            reflection=self.reflection,
            max_steps=self.max_steps,
        )

    def resolved_data_dir(self) -> Path:
        """--data-dir, else SEVLN_DATA_DIR, else ../shared/data."""
        return self.data_dir or Path(os.environ.get("SEVLN_DATA_DIR", DEFAULT_DATA_DIR))

    def describe(self) -> str:
        """A one-line human label of the run."""
        if self.label:
            return self.label
        parts = [self.dataset, self.mode, self.policy, f"{self.shots}-shot"]
        parts += [] if self.cot else ["no-CoT"]
        parts += [] if self.reflection else ["no-reflection"]
        parts += [] if self.evaluator else ["no-evaluator"]
        parts += [] if self.protocol == "dataset-order" else [self.protocol]
        return " · ".join(parts)
