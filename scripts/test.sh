#!/usr/bin/env bash
# The whole test suite: set up, lint, check the import contracts, compile the numba kernels once,
# run every test.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup.sh
ruff check .
ruff format --check .
lint-imports --no-logo  # the contracts of pyproject.toml [tool.importlinter]
mav-gs warm-cache
exec python3 -m pytest -q "$@"
