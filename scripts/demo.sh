#!/usr/bin/env bash
# The main job on the embedded default (simulated greenhouse). Creates .venv first if needed.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
exec .venv/bin/leafgrasp demo "$@"
