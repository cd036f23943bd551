#!/usr/bin/env bash
# Re-train the shipped default library from scratch: the sinusoid forward primitive, then turn right
# from the forward run's data (relabelled) plus its own, then measure both and ship the result into
# daisyd/default_library. One run at a time, one torch thread (the machine has 2 shared cores).
#
#   benchmarks/learning/retrain_default_library.sh [WORK_DIR]
set -euo pipefail
cd "$(dirname "$0")/../.."
WORK=${1:-/tmp/daisyd_default_library}
SEED=${SEED:-0}
FORWARD_ITERATIONS=${FORWARD_ITERATIONS:-20}
TURN_ITERATIONS=${TURN_ITERATIONS:-15}
rm -rf "$WORK"
.venv/bin/daisyd train forward --controller sinusoid --iterations "$FORWARD_ITERATIONS" --library "$WORK" \
    --seed "$SEED" ${FORWARD_ARGS:---reward forward.w1=[5,-2,-0.1] --reward forward.w2=[0.1,0.1,1.0]} --json
.venv/bin/daisyd train turn --controller sinusoid --iterations "$TURN_ITERATIONS" --library "$WORK" \
    --seed "$SEED" ${TURN_ARGS:-} --json
.venv/bin/daisyd eval forward --library "$WORK" --json
.venv/bin/daisyd eval turn --library "$WORK" --json
.venv/bin/python benchmarks/learning/ship_default_library.py "$WORK"
