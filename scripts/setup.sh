#!/usr/bin/env bash
# Creates .venv with the project and its development tools if it is missing or out of date.
set -euo pipefail
cd "$(dirname "$0")/.."
stamp=.venv/.leafgrasp-installed
if [ ! -x .venv/bin/python ]; then
  python3.11 -m venv .venv
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e '.[dev]'
  touch "$stamp"
fi
