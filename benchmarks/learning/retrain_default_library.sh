#!/usr/bin/env bash
# Re-train a shipped library from scratch: the forward primitive, then turn right from the forward
# run's data (relabelled) plus its own, then measure both and ship the result into
# daisyd/default_library (CONTROLLER=sinusoid, the default) or daisyd/default_library_nn
# (CONTROLLER=nn). One run at a time, one torch thread (the machine has 2 shared cores).
#
#   benchmarks/learning/retrain_default_library.sh [WORK_DIR]
#   CONTROLLER=nn benchmarks/learning/retrain_default_library.sh /tmp/daisyd_default_library_nn
set -euo pipefail
cd "$(dirname "$0")/../.."
CONTROLLER=${CONTROLLER:-sinusoid}
WORK=${1:-/tmp/daisyd_default_library_$CONTROLLER}
SEED=${SEED:-0}
FORWARD_ITERATIONS=${FORWARD_ITERATIONS:-20}
TURN_ITERATIONS=${TURN_ITERATIONS:-15}
rm -rf "$WORK"
.venv/bin/daisyd train forward --controller "$CONTROLLER" --iterations "$FORWARD_ITERATIONS" --library "$WORK" \
    --seed "$SEED" ${FORWARD_ARGS:-} --json
.venv/bin/daisyd train turn --controller "$CONTROLLER" --iterations "$TURN_ITERATIONS" --library "$WORK" \
    --seed "$SEED" ${TURN_ARGS:-} --json
.venv/bin/daisyd eval forward --library "$WORK" --json
.venv/bin/daisyd eval turn --library "$WORK" --json
SHIP=()
if [ "$CONTROLLER" = nn ]; then SHIP=(--nn); fi
.venv/bin/python benchmarks/learning/ship_default_library.py "${SHIP[@]}" "$WORK"
