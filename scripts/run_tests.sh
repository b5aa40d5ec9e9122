#!/usr/bin/env bash
# Set up, then run the whole test suite. Exits non-zero on any failure, and also when
# pytest collected no test at all (pytest exit code 5). Extra arguments go to pytest.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "${root}"
bash scripts/setup.sh
# shellcheck disable=SC1091
. scripts/env.sh

# One BLAS thread: the core's small batched matrices (NOILC's Riccati tail) run slower when
# OpenBLAS spreads them over the two cores, and node tests share the cores with child processes.
export OPENBLAS_NUM_THREADS=1
echo "[run_tests] pytest (ROS_DOMAIN_ID=${ROS_DOMAIN_ID}; tests pick their own per process)"
rc=0
python -m pytest -q -p no:cacheprovider --timeout=600 test/ "$@" || rc=$?
if [ "${rc}" -eq 5 ]; then
    echo "[run_tests] pytest collected no tests: failing" >&2
    exit 1
fi
exit "${rc}"
