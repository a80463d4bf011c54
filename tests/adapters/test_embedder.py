"""The embedders: the pool of worker processes gives the in-process vectors, survives a dead worker, and
concurrent callers never encode the same text twice."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from app.adapters.embedder import CachedEmbedder, ProcessPoolEmbedder
from app.settings import Settings

pytestmark = pytest.mark.slow  # slow: real processes, a browser or real stores, seconds each

TEXTS = ["a kitchen with a wooden table", "the stairs going up", "a bedroom with a large bed", "a hallway"]


@pytest.fixture(scope="module")
def pool():
    emb = ProcessPoolEmbedder(processes=2)
    yield emb
    emb.close()


def test_pool_vectors_equal_in_process_ones(pool, embedder):
    got = pool.embed(TEXTS)
    want = embedder.embed(TEXTS)
    assert got.shape == (4, embedder.dimension)
    assert pool.model_name == embedder.model_name
    assert np.allclose(got, want, atol=1e-5)
    assert np.allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-5)


def test_pool_has_the_processes_asked_for(pool):
    pids = pool.worker_pids()
    assert len(pids) == 2
    assert os.getpid() not in pids


def test_a_killed_worker_process_is_replaced(pool):
    victim = pool.worker_pids()[0]
    os.kill(victim, signal.SIGKILL)
    time.sleep(0.5)
    vec = pool.embed(["a text no one embedded before the worker died"])
    assert vec.shape == (1, pool.dimension)
    assert victim not in pool.worker_pids()
    assert len(pool.worker_pids()) == 2


class _SlowCountingEmbedder(CachedEmbedder):
    """Counts what reaches the model; each encode takes 100 ms so concurrent callers overlap."""

    model_name = "counting"
    dimension = 3

    def __init__(self) -> None:
        super().__init__(cache_size=100)
        self.encoded: list[str] = []

    def _encode(self, texts: list[str]) -> np.ndarray:
        self.encoded.extend(texts)
        time.sleep(0.1)
        return np.array([[len(t), 1.0, 0.0] for t in texts], dtype=np.float32)


def test_concurrent_callers_share_one_encoding_of_a_text():
    emb = _SlowCountingEmbedder()
    results: list[np.ndarray] = []
    threads = [
        threading.Thread(target=lambda i=i: results.append(emb.embed(["same text", f"own {i}"])))
        for i in range(6)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert emb.encoded.count("same text") == 1
    assert sorted(t for t in emb.encoded if t.startswith("own")) == [f"own {i}" for i in range(6)]
    assert all(r[0, 0] == len("same text") for r in results)


def test_a_failed_encoding_reaches_every_waiter_and_is_not_cached():
    class Failing(_SlowCountingEmbedder):
        fail = True

        def _encode(self, texts: list[str]) -> np.ndarray:
            if self.fail:
                time.sleep(0.1)
                raise RuntimeError("model crashed")
            return super()._encode(texts)

    emb = Failing()
    errors: list[BaseException] = []

    def call() -> None:
        try:
            emb.embed(["x"])
        except RuntimeError as exc:
            errors.append(exc)

    threads = [threading.Thread(target=call) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(errors) == 3
    emb.fail = False
    assert emb.embed(["x"])[0, 0] == 1.0


def test_embedder_processes_default_follows_the_cpu_count(monkeypatch):
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert Settings(embedder_processes=None).embedder_workers == 0
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert Settings(embedder_processes=None).embedder_workers == 2
    monkeypatch.setattr(os, "cpu_count", lambda: 32)
    assert Settings(embedder_processes=None).embedder_workers == 4
    assert Settings(embedder_processes=0).embedder_workers == 0


def test_pool_processes_exit_when_their_parent_is_killed(tmp_path):
    """A server killed with SIGKILL cannot close its pool; the pool's processes must not linger (600 MB each)."""
    import subprocess
    import sys

    script = tmp_path / "parent.py"
    script.write_text(
        "from app.adapters.embedder import ProcessPoolEmbedder\n"
        "import time\n"
        "if __name__ == '__main__':\n"
        "    e = ProcessPoolEmbedder(processes=1)\n"
        "    print(*e.worker_pids(), flush=True)\n"
        "    time.sleep(600)\n"
    )
    parent = subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=os.getcwd()
    )
    assert parent.stdout is not None
    (child,) = (int(p) for p in parent.stdout.readline().split())
    parent.kill()
    parent.wait(timeout=10)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            return
        time.sleep(0.2)
    os.kill(child, signal.SIGKILL)
    raise AssertionError(f"pool process {child} outlived its killed parent")


def test_open_embedder_falls_back_in_process_when_workers_cannot_spawn():
    """Spawned workers re-import the parent's main module; a program read from stdin has none on disk."""
    import subprocess
    import sys

    program = (
        "from app.adapters.embedder import open_embedder\n"
        "e = open_embedder(None, 2)\n"
        "print('RESULT', type(e).__name__, e.embed(['a door']).shape)\n"
    )
    done = subprocess.run(
        [sys.executable, "-"], input=program, capture_output=True, text=True, timeout=300, cwd=os.getcwd()
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "RESULT SentenceTransformerEmbedder (1, 384)" in done.stdout
    assert "embedding in this process" in done.stderr


def test_bulk_texts_are_served_from_the_cache_but_never_fill_it():
    emb = _SlowCountingEmbedder()
    emb.embed(["a caption robots reuse"])
    got = emb.embed_bulk(["a caption robots reuse", "an imported text", "an imported text"])
    assert emb.encoded == ["a caption robots reuse", "an imported text"]  # each new text encoded once
    assert got[0, 0] == len("a caption robots reuse") and got[1, 0] == got[2, 0] == len("an imported text")
    emb.embed(["an imported text"])
    assert emb.encoded.count("an imported text") == 2  # the bulk call left nothing in the cache


def test_the_pool_embeds_bulk_work_in_its_own_process_at_the_lowest_priority(pool, embedder):
    assert pool.bulk_worker_pids() == []  # started on first use only
    got = pool.embed_bulk(TEXTS[:2] + ["a text only an import has"])
    assert np.allclose(got, embedder.embed(TEXTS[:2] + ["a text only an import has"]), atol=1e-5)
    (bulk,) = pool.bulk_worker_pids()
    assert bulk not in pool.worker_pids()
    assert os.getpriority(os.PRIO_PROCESS, bulk) == 19
    assert all(
        os.getpriority(os.PRIO_PROCESS, pid) == os.getpriority(os.PRIO_PROCESS, 0)
        for pid in pool.worker_pids()
    )
