#!/usr/bin/env bash
# The GPU check (bench/gpu_check.py): installs what it needs, then runs every stage and writes
# docs/results/gpu_check/gpu_check.{json,md}. `bash bench/gpu_check.sh --dry-run --out DIR` checks
# the script on a machine without CUDA.
set -euo pipefail
cd "$(dirname "$0")/.."
make install >/dev/null
exec .venv/bin/python bench/gpu_check.py "$@"
