"""Fixtures for the harness tests: one small synthetic run in-process and one over HTTP, shared by the module."""

from __future__ import annotations

from typing import Any

import pytest

from app.sim.synthetic import SyntheticWorld
from bench.config import BenchConfig
from bench.harness import BenchResult
from tests.bench.benchkit import LIMIT, run_http, run_in_process


@pytest.fixture(scope="session")
def world() -> SyntheticWorld:
    return SyntheticWorld(seed=0)


@pytest.fixture(scope="session")
def inproc_result(world: SyntheticWorld, embedder: Any) -> BenchResult:
    """Built-in policy, reflection on, dataset order, 9 synthetic episodes, in-process."""
    return run_in_process(BenchConfig(limit=LIMIT, mode="in-process"), world, embedder)


@pytest.fixture(scope="session")
def http_result(
    world: SyntheticWorld, embedder: Any, tmp_path_factory: pytest.TempPathFactory
) -> BenchResult:
    """The same configuration over HTTP against the real app."""
    return run_http(BenchConfig(limit=LIMIT), world, embedder, tmp_path_factory.mktemp("var"))
