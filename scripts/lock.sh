#!/usr/bin/env bash
# Regenerate the lock files in requirements/ (pip-tools format, written by `uv pip compile`) after changing
# dependencies in pyproject.toml or requirements/llm.in, then commit them. One file per group, each complete
# for what it installs:
#   runtime.txt  the service (pyproject's dependencies): the Dockerfile's image
#   bench.txt    runtime + the benchmark's extra (`sevln bench`: plots, the robots' HTTP transport)
#   dev.txt      runtime + bench + the dev tools (tests, lint, types): what scripts/install.sh and CI install
#   llm.txt      llama.cpp's server for the real-LLM tests (requirements/llm.in; .ci/install-llama.sh)
# Each later file is constrained by the ones before it, so the four agree on every package they share and can be
# installed together. Versions already in a file are kept (uv's preference for the existing output); pass
# --upgrade, or --upgrade-package NAME, to move them.
#
# torch is resolved as the 2.13.0 CPU build but not written (the installers put that build in first: pip takes
# it from a local wheel folder or a CPU index, never from a lock line); its own dependencies are written.
set -euo pipefail
cd "$(dirname "$0")/.."

UV_VERSION="0.13.15"
if command -v uv >/dev/null; then
  UV=uv
else
  # uv from PyPI into a cache venv of its own (never into the project's .venv)
  UV_VENV="${XDG_CACHE_HOME:-$HOME/.cache}/sevln-uv-$UV_VERSION"
  if [ ! -x "$UV_VENV/bin/uv" ]; then
    python3 -m venv "$UV_VENV"
    "$UV_VENV/bin/python" -m pip install -q "uv==$UV_VERSION"
  fi
  UV="$UV_VENV/bin/uv"
fi

# Where the torch 2.13.0 CPU wheel lies: pip's find-links on this machine, or TORCH_FIND_LINKS. Without it uv
# would resolve PyPI's CUDA build and write its nvidia-* packages into the lock.
TORCH_FIND_LINKS="${TORCH_FIND_LINKS:-${PIP_FIND_LINKS:-$(python3 -m pip config get global.find-links 2>/dev/null || true)}}"
if [ -z "$TORCH_FIND_LINKS" ]; then
  echo "lock.sh: set TORCH_FIND_LINKS to a folder or index page holding the torch 2.13.0 CPU wheel" >&2
  exit 1
fi

compile() {
  local out="$1"
  shift
  "$UV" pip compile --quiet --python-version 3.11 --python-platform x86_64-manylinux_2_28 \
    --find-links "$TORCH_FIND_LINKS" --no-emit-package torch --custom-compile-command "scripts/lock.sh" \
    "$@" -o "requirements/$out"
}
compile runtime.txt pyproject.toml "$@"
compile bench.txt pyproject.toml --extra bench -c requirements/runtime.txt "$@"
compile dev.txt pyproject.toml --extra dev -c requirements/bench.txt "$@"
compile llm.txt requirements/llm.in -c requirements/dev.txt "$@"

# The resolution must have used the CPU build: a CUDA build would have brought nvidia-* or triton along.
if grep -q -i -E '^(nvidia-|triton==)' requirements/*.txt; then
  echo "lock.sh: the lock names CUDA packages; $TORCH_FIND_LINKS does not hold the torch 2.13.0 CPU wheel" >&2
  exit 1
fi
for f in requirements/*.txt; do echo "wrote $f ($(grep -c '==' "$f") pins)"; done
