"""What the joints did between a training run's cycles: :func:`session_boundaries`.

A training session's next cycle is queued while one plays, so inside an episode the robot goes from one
cycle to the next without a tick held; between episodes (a reset, an update, a validation) it stands by
design. Read from the ticks the daemon was sent (each one's cycle tag, and whether it took a sample) and
the run's ``samples.sqlite``.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from daisyd.learning.train import SESSION_TAGS


def session_boundaries(ticks: Sequence[tuple[str, bool]], run_dir: Path) -> dict[str, Any]:
    """``ticks``: (cycle tag, took a sample) of every tick in order. Returns, for the boundaries between
    two of the session's cycles of one episode (same episode, iteration and purpose in the store) and
    for those between episodes, the ticks held there; and the samples the session's cycles took
    against those stored (none may be missing)."""
    order: list[str] = []
    sampled: dict[str, int] = {}
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    for j, (tag, took) in enumerate(ticks):
        if tag.startswith(SESSION_TAGS):
            if tag not in sampled:
                order.append(tag)
                sampled[tag] = 0
                first[tag] = j
            sampled[tag] += int(took)
            last[tag] = j
    con = sqlite3.connect(Path(run_dir) / "samples.sqlite")
    try:
        rows = con.execute("SELECT c.id, c.episode, c.iteration, c.purpose, COUNT(s.k) FROM cycles c "
                           "LEFT JOIN samples s ON s.cycle = c.id WHERE c.purpose IN ('train', 'validate') "
                           "GROUP BY c.id ORDER BY c.id").fetchall()
    finally:
        con.close()
    if len(rows) != len(order):
        raise ValueError(f"{len(rows)} session cycles stored in {run_dir}, {len(order)} played")
    inside: list[int] = []
    between: list[int] = []
    for i in range(len(order) - 1):
        held = first[order[i + 1]] - last[order[i]] - 1
        (inside if rows[i][1:4] == rows[i + 1][1:4] else between).append(held)
    return {"cycles": len(order), "boundaries_inside_episodes": len(inside),
            "inside_held": sum(1 for h in inside if h > 0), "inside_hold_ticks": [h for h in inside if h > 0],
            "between_episodes": len(between), "between_hold_ticks_min": min(between) if between else None,
            "samples_taken": sum(sampled.values()), "samples_stored": sum(int(r[4]) for r in rows)}
