#!/usr/bin/env bash
# The whole test suite: lint, types, import contracts, tests. Creates .venv first if needed. Arguments go to pytest.
# Tests run in two passes: everything but the slow ones (benchmarks, long runs) first, so that a
# failure shows early, then the slow ones. A pass that selects nothing (pytest's exit 5) is fine
# as long as the other selected something; a caller's own `-m` makes it one pass.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
.venv/bin/ruff check shared services tests bench
.venv/bin/mypy
.venv/bin/lint-imports  # the layering and no-cycle contracts of pyproject.toml (ARCHITECTURE.md)

pytest_pass() {
    local rc=0
    .venv/bin/python -m pytest -q "$@" || rc=$?
    if [ "$rc" -ne 0 ] && [ "$rc" -ne 5 ]; then
        exit "$rc"
    fi
    return "$rc"
}

for arg in "$@"; do
    if [ "$arg" = "-m" ] || [[ "$arg" == -m?* ]]; then
        exec .venv/bin/python -m pytest -q "$@"
    fi
done
fast=0
slow=0
pytest_pass -m "not slow" "$@" || fast=$?
pytest_pass -m slow "$@" || slow=$?
if [ "$fast" -eq 5 ] && [ "$slow" -eq 5 ]; then
    exit 5  # no test selected at all
fi
