#!/usr/bin/env bash
# The main job: set up, then reproduce the paper's experiment end to end through the ROS 2
# node set (plant_simulator, controller, ilc_learner: NOILC, Wiener fit, ILC-BF) and print
# the results table. Extra arguments are passed on to `python -m wirebonder_ff.reproduce`
# (e.g. --offline to run the same experiment on the core alone, in seconds).
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "${root}"
bash scripts/setup.sh
# shellcheck disable=SC1091
. scripts/env.sh

echo "[run_main] reproduce (ROS_DOMAIN_ID=${ROS_DOMAIN_ID})"
python -m wirebonder_ff.reproduce --config config/wirebonder_ff.yaml --output results/ "$@"

if [ -f results/report.md ]; then
    echo "[run_main] results/report.md:"
    cat results/report.md
elif [ -f results/results.json ]; then
    echo "[run_main] results/results.json:"
    cat results/results.json
else
    echo "[run_main] no report written to results/" >&2
    exit 1
fi
