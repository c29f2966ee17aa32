#!/usr/bin/env bash
# The whole test suite: lint, types, tests. Creates .venv first if needed.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
.venv/bin/ruff check shared services tests bench
.venv/bin/mypy
.venv/bin/python -m pytest -q "$@"
