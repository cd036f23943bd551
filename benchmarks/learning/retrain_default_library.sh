#!/usr/bin/env bash
# Re-train a shipped library from scratch as it was trained: the forward primitive (20 iterations),
# then turn right (15) from the forward run's data (relabelled) plus its own, each run evaluated at
# the test period after every iteration and the first iteration at the target (else the best by test
# score) kept; then measure both and ship the result into daisyd/default_library
# (CONTROLLER=sinusoid, the default) or daisyd/default_library_nn (CONTROLLER=nn, white exploration
# noise as it was trained). One run at a time, one torch thread (the machine has 2 shared cores).
# The shipped neural library was trained before actions were clipped inside SAC, forward's tilt
# weighed 5 and the turn's reward took the rate form with KL 0.3: re-training it now trains with
# those and gives another library.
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
NOISE=()
SHIP=()
if [ "$CONTROLLER" = nn ]; then NOISE=(--set noise_correlation_samples=0); SHIP=(--nn); fi
rm -rf "$WORK"
.venv/bin/python benchmarks/learning/train_primitives.py forward --controller "$CONTROLLER" --seeds "$SEED" \
    --iterations "$FORWARD_ITERATIONS" --work "$WORK" --out "$WORK/results" "${NOISE[@]}" ${FORWARD_ARGS:-}
.venv/bin/python benchmarks/learning/train_primitives.py turn --controller "$CONTROLLER" --seeds "$SEED" \
    --iterations "$TURN_ITERATIONS" --work "$WORK" --prior-library "$WORK" --out "$WORK/results" "${NOISE[@]}" \
    ${TURN_ARGS:-}
.venv/bin/daisyd eval forward --library "$WORK/seed$SEED" --json
.venv/bin/daisyd eval turn --library "$WORK/seed$SEED" --json
.venv/bin/python benchmarks/learning/ship_default_library.py "${SHIP[@]}" "$WORK/seed$SEED"
.venv/bin/daisyd fit --library "daisyd/default_library$([ "$CONTROLLER" = nn ] && echo _nn)"
