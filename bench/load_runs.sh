#!/bin/bash
# The load runs of BENCHMARKS.md "Reliability — load": 5 × ./scripts/demo.sh and 5 × `leafgrasp up`
# + a 4-plant job, each beside one busy-loop process. OUT (default runs/load) gets the logs and
# summary.txt. NETNS=1 runs each in its own network namespace (root; for a machine where another
# stack already holds the fixed ports).
set -u
cd "$(dirname "$0")/.."
out=${OUT:-runs/load}
mkdir -p "$out"
wrap=()
if [ "${NETNS:-0}" = 1 ]; then wrap=(unshare -n sh -c 'ip link set lo up && exec "$@"' sh); fi
for i in $(seq 1 "${RUNS:-5}"); do
  python3 -c 'while True: pass' & hog=$!
  "${wrap[@]}" ./scripts/demo.sh --root "$out/demo_stack_$i" --out "$out/demo_$i" > "$out/demo_$i.log" 2>&1; rc=$?
  kill "$hog"; wait "$hog" 2>/dev/null
  echo "demo $i rc=$rc: $(grep -E '^job .*: ' "$out/demo_$i.log" | tail -1)" >> "$out/summary.txt"
done
for i in $(seq 1 "${RUNS:-5}"); do
  python3 -c 'while True: pass' & hog=$!
  "${wrap[@]}" .venv/bin/python -m bench.load_job "$out/up_$i" >> "$out/up.jsonl" 2> "$out/up_$i.err"; rc=$?
  kill "$hog"; wait "$hog" 2>/dev/null
  echo "up $i rc=$rc: $(tail -1 "$out/up.jsonl" | cut -c1-200)" >> "$out/summary.txt"
done
