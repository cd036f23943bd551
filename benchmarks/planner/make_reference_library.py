"""Write a library of the hand-written reference gaits (``daisyd.gaits``): NOT learned primitives.

It separates the planner's quality from the learned library's: the goal experiments on it show what
the coarse models and the MPC do with primitives that behave the same from cycle to cycle.

    .venv/bin/python benchmarks/planner/make_reference_library.py /tmp/daisyd_reference_gaits
"""

from __future__ import annotations

import sys

from daisyd.gaits import tripod_forward, tripod_turn_right
from daisyd.library import FORWARD, STAND, TURN_LEFT, TURN_RIGHT, PrimitiveLibrary
from daisyd.primitives import StandStill


def main() -> None:
    if len(sys.argv) != 2:
        raise SystemExit("usage: make_reference_library.py DIR")
    note = {"source": "hand-written reference gait (daisyd.gaits), not a learned primitive"}
    lib = PrimitiveLibrary({FORWARD: tripod_forward(), TURN_RIGHT: tripod_turn_right()},
                           provenance={FORWARD: note, TURN_RIGHT: note})
    lib.with_mirror(TURN_LEFT, TURN_RIGHT)
    lib.primitives[STAND] = StandStill()
    print(f"reference-gait library version {lib.save(sys.argv[1])} in {sys.argv[1]}")


if __name__ == "__main__":
    main()
