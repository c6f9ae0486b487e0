#!/usr/bin/env bash
# Runs the tests that open Zenoh sessions N times in a row with both cores kept busy by
# `stress` (Debian package), as the brief asks before resolving anything that touches them.
# Usage: scripts/zenoh_tests_under_load.sh [N=5]; prints one line per run and exits non-zero
# if any run failed.
set -uo pipefail
cd "$(dirname "$0")/.."
runs=${1:-5}
command -v stress >/dev/null || { apt-get update -qq && apt-get install -y -qq stress; }
tests=(tests/serve tests/client tests/dashboard tests/ros2 tests/tools/test_demo.py tests/tools/test_soak.py)
stress --cpu "$(nproc)" --timeout 7200 >/dev/null 2>&1 &
stress_pid=$!
trap 'kill $stress_pid 2>/dev/null' EXIT
failed=0
for i in $(seq 1 "$runs"); do
  start=$(date +%s)
  if .venv/bin/python -m pytest -q -p no:cacheprovider "${tests[@]}" > "/tmp/zenoh-under-load-$i.log" 2>&1; then
    verdict=passed
  else
    verdict=FAILED; failed=1
  fi
  echo "run $i: $verdict in $(( $(date +%s) - start )) s: $(tail -1 /tmp/zenoh-under-load-$i.log)"
done
exit $failed
