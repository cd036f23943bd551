#!/bin/sh
# The issue's targets on the control core (README.md, "Failover within a tick, ..."): 60 s of training and of
# walking to goals at horizon 6 under 20 WebSocket clients, REST polling and the camera, then failover, into
# results/session3/ (about 20 minutes). Not niced: the core's SCHED_FIFO is the point, and the daemon's normal
# priority is what the feed's figures are about.
set -e
cd "$(dirname "$0")/../.."
out=benchmarks/core/results/session3
mkdir -p "$out"
log() { echo "$1 $(date +%T) load $(cut -d' ' -f1-3 /proc/loadavg)" >> "$out/load.log"; }
for round in 1 2; do
    log "train_HB_$round start"; .venv/bin/python -m daisyd bench ws --seconds 60 --train --json > "$out/train_HB_$round.json"; log "train_HB_$round end"
    log "goals_HB_$round start"; .venv/bin/python -m daisyd bench ws --seconds 60 --goals --json > "$out/goals_HB_$round.json"; log "goals_HB_$round end"
done
log "walk start"; .venv/bin/python -m daisyd bench ws --seconds 60 --json > "$out/walk.json"; log "walk end"
log "train_inproc start"; .venv/bin/python -m daisyd bench ws --seconds 60 --train --json --no-control-process > "$out/train_inproc.json"; log "train_inproc end"
log "failover start"; .venv/bin/python -m daisyd bench failover --json > "$out/failover.json"; log "failover end"
log "failover_emulated start"; .venv/bin/python -m daisyd bench failover --json --backend emulated > "$out/failover_emulated.json"; log "failover_emulated end"
