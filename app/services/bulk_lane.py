"""The lane an import's blocking work runs in inside an API process: one thread that, after each piece of work,
rests for a multiple of the time it took, so robots' requests keep most of the interpreter.

Why a rest and not a thread priority: the import's heavy calls (Chroma's upsert in its Rust bindings, pydantic's
validation) hold the GIL for their whole duration (measured: an upsert of 64 experiences blocks every other thread
of the process for ~65 ms; of 8, ~17 ms), whatever the thread's priority: a niced thread that is descheduled
while holding the GIL blocks everyone longer (tried: step p99 during an import 632 → 610 ms, no real help).
docs/service.md ("Importing") has the measurements."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
# After a piece that took t seconds the lane rests REST × t: bulk work gets at most 1 / (1 + REST) of the GIL.
REST = 2.0


class BulkLane:
    """One worker thread; `run` awaits a blocking call in it, then the lane's rest."""

    def __init__(self, rest: float = REST, name: str = "sevln-bulk") -> None:
        self.rest = rest
        self._executor = ThreadPoolExecutor(1, thread_name_prefix=name)

    def _paced(self, fn: Callable[..., T], *args: object) -> T:
        started = time.perf_counter()
        try:
            return fn(*args)
        finally:
            if self.rest > 0:
                time.sleep(self.rest * (time.perf_counter() - started))

    async def run(self, fn: Callable[..., T], *args: object) -> T:
        """`fn(*args)` in the lane, then the rest: for work that holds the GIL."""
        return await asyncio.get_running_loop().run_in_executor(self._executor, self._paced, fn, *args)

    async def wait(self, fn: Callable[..., T], *args: object) -> T:
        """`fn(*args)` in the lane without a rest: for a call that mostly waits outside the interpreter (on
        the embedder's bulk process)."""
        return await asyncio.get_running_loop().run_in_executor(self._executor, fn, *args)

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
