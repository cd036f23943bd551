#!/bin/sh
# The motor array of commit REV (default HEAD) against the emulator of the same commit in another
# process over udp_multicast, in a private network namespace, three runs of 3 s, both SCHED_FIFO 10
# as daisyd bench can runs them. Needs root (unshare -n, chrt). Usage: benchmarks/can/compare.sh [REV]
set -e
rev=${1:-HEAD}
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
tree=$(mktemp -d)
trap 'rm -rf "$tree"' EXIT
git -C "$root" archive "$rev" daisyd | tar -x -C "$tree"
py="$root/.venv/bin/python"
cfg="$tree/daisyd/drivers/configs/emulated-multicast.toml"
unshare -n sh -c "
  ip link set lo up && ip route add 224.0.0.0/4 dev lo || exit 3
  cd $tree
  for i in 1 2 3; do
    PYTHONPATH=$tree chrt -f 10 $py $here/round_trip.py emulator $cfg 30 & emu=\$!
    PYTHONPATH=$tree chrt -f 10 $py $here/round_trip.py host $cfg 3
    kill \$emu; wait \$emu 2>/dev/null || true
  done"
