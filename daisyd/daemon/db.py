"""SQLite persistence: runs, events and goals, in ``DATA_DIR/daisyd.sqlite`` beside the artifacts.

* ``runs``: every job the daemon ran (training, fitting, goals, primitive playback) with its parameters, its
  latest progress, its status and, for training, its run directory. A run that was ``running`` when the
  daemon died is marked ``interrupted`` at the next start (:meth:`Database.mark_interrupted`); training runs
  resume from their run directory, which holds every collected sample.
* ``events``: what happened (enable, e-stop, faults, job starts and ends), timestamped (UTC epoch s).
* ``goals``: each goal or waypoint list dispatched, its outcome and path.

The database runs in WAL mode (readers never block the writer). One connection is shared behind a lock;
the control loop's thread never calls in here (its events go through :class:`EventLog`'s queue).
"""

from __future__ import annotations

import contextlib
import json
import queue
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    kind TEXT NOT NULL,
    status TEXT NOT NULL,
    params TEXT NOT NULL DEFAULT '{}',
    progress TEXT NOT NULL DEFAULT '{}',
    run_dir TEXT,
    error TEXT,
    resumed_from INTEGER,
    created REAL NOT NULL,
    updated REAL NOT NULL,
    ended REAL
);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    t REAL NOT NULL,
    level TEXT NOT NULL,
    kind TEXT NOT NULL,
    message TEXT NOT NULL,
    data TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE IF NOT EXISTS goals (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER REFERENCES runs(id),
    waypoints TEXT NOT NULL,
    tolerance_m REAL NOT NULL,
    status TEXT NOT NULL,
    reached INTEGER,
    final_distance_m REAL,
    cycles INTEGER,
    path TEXT NOT NULL DEFAULT '[]',
    created REAL NOT NULL,
    ended REAL
);
CREATE INDEX IF NOT EXISTS events_t ON events(t);
"""

#: Run and goal states. ``interrupted``: the daemon stopped (crash, restart, SIGTERM) while it ran.
ACTIVE, DONE, STOPPED, FAILED, INTERRUPTED = "running", "done", "stopped", "failed", "interrupted"
#: The statuses a run ends in.
FINAL_STATUSES = (DONE, STOPPED, FAILED, INTERRUPTED)


@dataclass(frozen=True)
class Event:
    """One thing that happened. ``t``: UTC epoch seconds. ``level``: info, warning or error."""

    t: float
    level: str
    kind: str
    message: str
    data: dict[str, Any]
    id: int | None = None

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "t": self.t, "level": self.level, "kind": self.kind, "message": self.message,
                "data": self.data}


def _row(row: sqlite3.Row, json_cols: tuple[str, ...]) -> dict[str, Any]:
    out = dict(row)
    for col in json_cols:
        if col in out and isinstance(out[col], str):
            out[col] = json.loads(out[col])
    return out


class Database:
    """The daemon's SQLite file. All methods are thread-safe."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._conn = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=10.0)
        self._conn.row_factory = sqlite3.Row
        with self._lock:
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA synchronous=FULL")
            self._conn.executescript(SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def _exec(self, sql: str, args: tuple[Any, ...] = ()) -> sqlite3.Cursor:
        with self._lock:
            return self._conn.execute(sql, args)

    def _all(self, sql: str, args: tuple[Any, ...] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return self._conn.execute(sql, args).fetchall()

    # -- runs ----------------------------------------------------------------------------------------
    def create_run(self, kind: str, params: dict[str, Any], run_dir: str | None = None,
                   resumed_from: int | None = None) -> int:
        now = time.time()
        cur = self._exec("INSERT INTO runs(kind, status, params, run_dir, resumed_from, created, updated) "
                         "VALUES (?, ?, ?, ?, ?, ?, ?)",
                         (kind, ACTIVE, json.dumps(params), run_dir, resumed_from, now, now))
        assert cur.lastrowid is not None
        return int(cur.lastrowid)

    def set_run_dir(self, run_id: int, run_dir: str) -> None:
        self._exec("UPDATE runs SET run_dir = ? WHERE id = ?", (run_dir, run_id))

    def update_progress(self, run_id: int, progress: dict[str, Any]) -> None:
        self._exec("UPDATE runs SET progress = ?, updated = ? WHERE id = ?", (json.dumps(progress), time.time(), run_id))

    def finish_run(self, run_id: int, status: str, error: str | None = None) -> None:
        now = time.time()
        self._exec("UPDATE runs SET status = ?, error = ?, updated = ?, ended = ? WHERE id = ?",
                   (status, error, now, now, run_id))

    def get_run(self, run_id: int) -> dict[str, Any] | None:
        rows = self._all("SELECT * FROM runs WHERE id = ?", (run_id,))
        return _row(rows[0], ("params", "progress")) if rows else None

    def list_runs(self, kind: str | None = None, limit: int = 100) -> list[dict[str, Any]]:
        if kind is None:
            rows = self._all("SELECT * FROM runs ORDER BY id DESC LIMIT ?", (limit,))
        else:
            rows = self._all("SELECT * FROM runs WHERE kind = ? ORDER BY id DESC LIMIT ?", (kind, limit))
        return [_row(r, ("params", "progress")) for r in rows]

    def mark_interrupted(self) -> list[int]:
        """Mark every run and goal left ``running`` by a previous process as ``interrupted``. Returns run ids."""
        ids = [int(r["id"]) for r in self._all("SELECT id FROM runs WHERE status = ?", (ACTIVE,))]
        now = time.time()
        self._exec("UPDATE runs SET status = ?, updated = ?, ended = ? WHERE status = ?",
                   (INTERRUPTED, now, now, ACTIVE))
        self._exec("UPDATE goals SET status = ?, ended = ? WHERE status = ?", (INTERRUPTED, now, ACTIVE))
        return ids

    # -- goals ---------------------------------------------------------------------------------------
    def create_goal(self, run_id: int, waypoints: list[list[float]], tolerance_m: float) -> int:
        cur = self._exec("INSERT INTO goals(run_id, waypoints, tolerance_m, status, created) VALUES (?, ?, ?, ?, ?)",
                         (run_id, json.dumps(waypoints), tolerance_m, ACTIVE, time.time()))
        assert cur.lastrowid is not None
        return int(cur.lastrowid)

    def finish_goal(self, goal_id: int, status: str, reached: bool | None, final_distance_m: float | None,
                    cycles: int, path: list[list[float]]) -> None:
        self._exec("UPDATE goals SET status = ?, reached = ?, final_distance_m = ?, cycles = ?, path = ?, ended = ? "
                   "WHERE id = ?", (status, None if reached is None else int(reached), final_distance_m, cycles,
                                    json.dumps(path), time.time(), goal_id))

    def list_goals(self, limit: int = 100) -> list[dict[str, Any]]:
        rows = self._all("SELECT * FROM goals ORDER BY id DESC LIMIT ?", (limit,))
        out = [_row(r, ("waypoints", "path")) for r in rows]
        for g in out:
            g["reached"] = None if g["reached"] is None else bool(g["reached"])
        return out

    # -- events --------------------------------------------------------------------------------------
    def add_event(self, event: Event) -> int:
        cur = self._exec("INSERT INTO events(t, level, kind, message, data) VALUES (?, ?, ?, ?, ?)",
                         (event.t, event.level, event.kind, event.message, json.dumps(event.data)))
        assert cur.lastrowid is not None
        return int(cur.lastrowid)

    def list_events(self, limit: int = 100, after_id: int = 0) -> list[dict[str, Any]]:
        rows = self._all("SELECT * FROM events WHERE id > ? ORDER BY id DESC LIMIT ?", (after_id, limit))
        return [_row(r, ("data",)) for r in rows]


class EventLog:
    """Events from any thread, the control loop's included: queued at once, written by a writer thread.

    ``post`` never blocks on disk. Listeners (the WebSocket fan-out) are called on the writer thread
    with each stored event. :meth:`flush` waits until everything posted so far is on disk.
    """

    def __init__(self, db: Database):
        self.db = db
        self.listeners: list[Callable[[Event], None]] = []
        self._queue: queue.SimpleQueue[Event | threading.Event | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="daisyd-events", daemon=True)
        self._thread.start()

    def post(self, kind: str, message: str, level: str = "info", **data: Any) -> None:
        self._queue.put(Event(time.time(), level, kind, message, data))

    def flush(self, timeout: float = 5.0) -> None:
        done = threading.Event()
        self._queue.put(done)
        done.wait(timeout)

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if isinstance(item, threading.Event):
                item.set()
                continue
            try:
                stored = Event(item.t, item.level, item.kind, item.message, item.data, self.db.add_event(item))
            except sqlite3.Error:
                stored = item  # the listeners still see it; the error is the disk's, not the event's
            for listener in list(self.listeners):
                # A broken listener must not stop event logging.
                with contextlib.suppress(Exception):
                    listener(stored)
