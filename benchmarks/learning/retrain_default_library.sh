#!/usr/bin/env bash
# Re-make a shipped library from scratch with the project's training: `daisyd experiment pipeline`
# for one seed (forward, turn on the forward run's data, each keeping the iteration its validation
# cycles chose; coarse models; the paper's goal tasks), then ship that seed's library into
# daisyd/default_library (CONTROLLER=sinusoid, the default) or daisyd/default_library_nn
# (CONTROLLER=nn) and fit its coarse models there. Seed 0 unless SEED is set; the seed is chosen
# before training, never by its results.
#
#   benchmarks/learning/retrain_default_library.sh [WORK_DIR]
#   CONTROLLER=nn benchmarks/learning/retrain_default_library.sh /tmp/daisyd_default_library_nn
set -euo pipefail
cd "$(dirname "$0")/../.."
CONTROLLER=${CONTROLLER:-sinusoid}
WORK=${1:-/tmp/daisyd_default_library_$CONTROLLER}
SEED=${SEED:-0}
SHIP=()
if [ "$CONTROLLER" = nn ]; then SHIP=(--nn); fi
.venv/bin/daisyd experiment pipeline --seeds "$SEED" --controller "$CONTROLLER" --out "$WORK" ${PIPELINE_ARGS:-}
.venv/bin/daisyd eval forward --library "$WORK/seed$SEED" --json
.venv/bin/daisyd eval turn --library "$WORK/seed$SEED" --json
.venv/bin/python benchmarks/learning/ship_default_library.py "${SHIP[@]}" "$WORK/seed$SEED"
.venv/bin/daisyd fit --library "daisyd/default_library$([ "$CONTROLLER" = nn ] && echo _nn)"
