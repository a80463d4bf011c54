"""Local processes the benchmark and the tests start: a free loopback port, the service's uvicorn command line,
and the `chroma` executable."""

from __future__ import annotations

import shutil
import socket
import sys
from pathlib import Path

# The folder holding the `app` and `bench` packages: child processes start there, so they import this code.
SOURCE_ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def uvicorn_command(port: int) -> list[str]:
    """What `sevln serve` runs, as a child process on 127.0.0.1:`port`."""
    return [
        sys.executable,
        "-m",
        "uvicorn",
        "--factory",
        "app.main:create_app",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--log-level",
        "warning",
        "--no-access-log",
    ]


def chroma_executable() -> str | None:
    """The `chroma` CLI installed beside this Python (chromadb's console script), else the one on PATH."""
    beside = Path(sys.executable).with_name("chroma")
    return str(beside) if beside.exists() else shutil.which("chroma")
