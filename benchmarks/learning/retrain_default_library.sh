#!/usr/bin/env bash
# Re-make a shipped library from scratch with the project's training: `daisyd experiment pipeline`
# for the seeds SEEDS (forward, turn on the forward run's data, each keeping the iteration its
# validation cycles chose; coarse models; the paper's goal tasks), then ship into
# daisyd/default_library (CONTROLLER=sinusoid, the default) or daisyd/default_library_nn
# (CONTROLLER=nn) the first seed, in the order given, whose kept primitives met every limit in their
# own validation (ship_default_library.py), and fit its coarse models there. SEEDS is "0 1 2 3 4"
# unless set; the order is fixed before training and the choice never reads a test evaluation.
#
#   benchmarks/learning/retrain_default_library.sh [WORK_DIR]
#   CONTROLLER=nn benchmarks/learning/retrain_default_library.sh /tmp/daisyd_default_library_nn
set -euo pipefail
cd "$(dirname "$0")/../.."
CONTROLLER=${CONTROLLER:-sinusoid}
WORK=${1:-/tmp/daisyd_default_library_$CONTROLLER}
read -r -a SEED_LIST <<< "${SEEDS:-0 1 2 3 4}"
SHIP=()
if [ "$CONTROLLER" = nn ]; then SHIP=(--nn); fi
DEST="daisyd/default_library$([ "$CONTROLLER" = nn ] && echo _nn)"
.venv/bin/daisyd experiment pipeline --seeds "${SEED_LIST[@]}" --controller "$CONTROLLER" --out "$WORK" ${PIPELINE_ARGS:-}
.venv/bin/python benchmarks/learning/ship_default_library.py "${SHIP[@]}" "${SEED_LIST[@]/#/$WORK/seed}"
.venv/bin/daisyd fit --library "$DEST"
.venv/bin/daisyd eval forward --library "$DEST" --json
.venv/bin/daisyd eval turn --library "$DEST" --json
