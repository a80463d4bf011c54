#!/usr/bin/env bash
# Rewrite constraints.txt from what ./.venv resolved (run after changing dependencies in pyproject.toml, then
# commit it): scripts/install.sh installs with these pins, so a fresh machine gets the versions CI tested.
# torch is left out (pyproject pins it, and the CPU build comes from a local file); so is the project itself.
set -euo pipefail
cd "$(dirname "$0")/.."
{
  echo "# Pins of every package scripts/install.sh installs; regenerate with scripts/lock.sh."
  .venv/bin/python -m pip freeze --exclude-editable --all | grep -v -i -E '^(torch|pip|setuptools|wheel|sevln)[=@ ]'
} > constraints.txt
echo "wrote constraints.txt ($(grep -c '==' constraints.txt) pins)"
