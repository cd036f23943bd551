#!/bin/sh
# The control core's figures, side by side in one session (see README.md): the daemon with its loop on a
# thread of its own process (in_process) and in the control core's process (core), alternating.
set -e
cd "$(dirname "$0")/../.."
out=benchmarks/core/results
mkdir -p "$out"
for round in 1 2; do
    .venv/bin/python -m daisyd bench ws --seconds 30 --train --json --no-control-process > "$out/ws_train_in_process_$round.json"
    .venv/bin/python -m daisyd bench ws --seconds 30 --train --json --control-process > "$out/ws_train_core_$round.json"
done
.venv/bin/python -m daisyd bench ws --seconds 30 --json --no-control-process > "$out/ws_walk_in_process.json"
.venv/bin/python -m daisyd bench ws --seconds 30 --json --control-process > "$out/ws_walk_core.json"
.venv/bin/python -m daisyd bench failover --json > "$out/failover_sim.json"
.venv/bin/python -m daisyd bench failover --json --backend emulated > "$out/failover_emulated.json"
# The robot held at a play run's boundaries on the core; a training run on the emulated Daisy, both set-ups.
.venv/bin/python benchmarks/core/boundary_holds.py > "$out/boundary_holds.json"
for round in 1 2 3; do
    .venv/bin/python benchmarks/core/emulated_training.py in_process > "$out/emulated_training_in_process_$round.json"
    .venv/bin/python benchmarks/core/emulated_training.py core > "$out/emulated_training_core_$round.json"
done
