"""Durable storage of training data: one SQLite file per run, written as the robot moves.

Every learning sample is committed the moment it is collected (SQLite in WAL mode with
``synchronous=NORMAL``: a commit is in the operating system once it returns, so it survives the
process being killed at any instant), and the write-ahead log is fsynced when each cycle closes, so
at most the current cycle could be lost to a power cut, never to a crash.

Tables:

* ``cycles``: one row per cycle played: iteration, episode, primitive, period (s), the episode's
  and the cycle's start states, its end state, whether it completed, and its ``purpose``:
  ``"train"`` (exploring, the iteration's data), ``"validate"`` (the policy's mean after the
  update of that iteration, played to choose which iteration to keep) or ``"reset"`` (the reset
  gait walking the robot back between episodes where nothing teleports it: kept, never learned
  from, not counted in the run's samples).
* ``samples``: every learning sample: (cycle, k), phase, robot state, action and the primitive's
  own target (18 desired angles each, rad).
* ``transitions``: (cycle, k) -> next phase, ``done`` (always 0: a fall is followed by a reset,
  not an end of the task), ``usable`` (0 for the samples after a fall) and the reward of *every* primitive (``r_forward``, ``r_turn_right``).
* ``iterations``: the learning curve, one JSON row per finished iteration.
* ``meta``: the run's configuration.

States are stored as float64 blobs ``[t, x, y, z, roll, pitch, yaw, pose_valid, q (18), qd (18)]``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from daisyd import robot
from daisyd.learning.rewards import REWARD_NAMES, CycleStates, RewardConfig, all_rewards
from daisyd.types import Pose, RobotState

STATE_LEN = 8 + 2 * robot.N_JOINTS
#: Where a stored state's joint angles and speeds are.
STATE_Q = slice(8, 8 + robot.N_JOINTS)
STATE_QD = slice(8 + robot.N_JOINTS, STATE_LEN)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS cycles (
    id INTEGER PRIMARY KEY, iteration INTEGER NOT NULL, episode INTEGER NOT NULL, primitive TEXT NOT NULL,
    period_s REAL NOT NULL, episode_start BLOB NOT NULL, start BLOB NOT NULL, end_state BLOB,
    complete INTEGER NOT NULL DEFAULT 0, closed INTEGER NOT NULL DEFAULT 0, fell INTEGER NOT NULL DEFAULT 0,
    purpose TEXT NOT NULL DEFAULT 'train');
CREATE TABLE IF NOT EXISTS samples (
    cycle INTEGER NOT NULL, k INTEGER NOT NULL, phase REAL NOT NULL, state BLOB NOT NULL, action BLOB NOT NULL,
    target BLOB NOT NULL, PRIMARY KEY (cycle, k));
CREATE TABLE IF NOT EXISTS transitions (
    cycle INTEGER NOT NULL, k INTEGER NOT NULL, next_phase REAL NOT NULL, done INTEGER NOT NULL,
    usable INTEGER NOT NULL, r_forward REAL, r_turn_right REAL, PRIMARY KEY (cycle, k));
CREATE TABLE IF NOT EXISTS iterations (iteration INTEGER PRIMARY KEY, data TEXT NOT NULL);
"""

#: What a stored cycle was played for.
PURPOSES = ("train", "validate", "reset")
#: A body tilted further than this (rad), or lower than this fraction of its stand height, has fallen.
FALL_TILT_RAD = 0.8
FALL_HEIGHT_FRACTION = 0.45


def state_to_blob(s: RobotState) -> bytes:
    head = [s.t, *s.pose.as_array(), float(s.pose_valid)]
    return np.concatenate([head, s.q, s.qd]).astype(np.float64).tobytes()


def blob_to_state(b: bytes) -> RobotState:
    a = np.frombuffer(b, dtype=np.float64)
    if a.shape != (STATE_LEN,):
        raise ValueError(f"stored state has {a.size} values, expected {STATE_LEN}")
    return RobotState(t=float(a[0]), q=a[STATE_Q].copy(), qd=a[STATE_QD].copy(), pose=Pose.from_array(a[1:7]),
                      pose_valid=bool(a[7] > 0.5))


def has_fallen(pose: Pose) -> bool:
    return pose.tilt > FALL_TILT_RAD or pose.z < FALL_HEIGHT_FRACTION * robot.stand_height()


@dataclass(frozen=True)
class TransitionArrays:
    """Transitions as arrays: phases (N,), next phases (N,), actions (N, 18), dones (N,), rewards
    name -> (N,) (NaN where unknown), and the cycle ids (N,) they came from."""

    phase: np.ndarray
    next_phase: np.ndarray
    action: np.ndarray
    done: np.ndarray
    rewards: dict[str, np.ndarray]
    cycle: np.ndarray
    #: With ``states``: the robot's state (N, STATE_LEN, as stored) at each transition's sample, at
    #: the sample before it (the cycle's start state for the first) and at the next one (the cycle's
    #: end state for the last).
    prev_state: np.ndarray | None = None
    state: np.ndarray | None = None
    next_state: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.phase)


def read_run(run_dir: str | os.PathLike[str]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """A stored run's configuration (its ``config`` meta entry, as stored) and its iteration rows (as
    :meth:`SampleStore.iterations`), read only: nothing in ``run_dir`` is created or changed."""
    db = sqlite3.connect(f"file:{Path(run_dir) / 'samples.sqlite'}?mode=ro", uri=True)
    try:
        row = db.execute("SELECT value FROM meta WHERE key = 'config'").fetchone()
        rows = [json.loads(d) for (d,) in db.execute("SELECT data FROM iterations ORDER BY iteration")]
    finally:
        db.close()
    return (json.loads(row[0]) if row else {}), rows


class SampleStore:
    """One run's SQLite file. Not thread-safe: use it from one thread (the loop's, or the driver's)."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=NORMAL")
        self.db.executescript(_SCHEMA)
        columns = {r[1] for r in self.db.execute("PRAGMA table_info(cycles)")}
        if "purpose" not in columns:  # a run stored before validation cycles existed: all are training
            self.db.execute("ALTER TABLE cycles ADD COLUMN purpose TEXT NOT NULL DEFAULT 'train'")

    def close(self) -> None:
        self.db.close()

    def fsync(self) -> None:
        """Push everything committed so far to the disk (the WAL file and the database file)."""
        for p in (self.path.with_name(self.path.name + "-wal"), self.path):
            if p.exists():
                fd = os.open(p, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)

    # -- meta ----------------------------------------------------------------------------------------
    def get_meta(self, key: str) -> Any:
        row = self.db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else json.loads(row[0])

    def set_meta(self, key: str, value: Any) -> None:
        self.db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, json.dumps(value)))

    # -- writing, as the robot moves -----------------------------------------------------------------
    def begin_cycle(self, iteration: int, episode: int, primitive: str, period_s: float,
                    episode_start: RobotState, start: RobotState, purpose: str = "train") -> int:
        if purpose not in PURPOSES:
            raise ValueError(f"unknown cycle purpose {purpose!r}; choose from {PURPOSES}")
        cur = self.db.execute(
            "INSERT INTO cycles (iteration, episode, primitive, period_s, episode_start, start, purpose) "
            "VALUES (?,?,?,?,?,?,?)",
            (iteration, episode, primitive, period_s, state_to_blob(episode_start), state_to_blob(start), purpose))
        assert cur.lastrowid is not None
        return int(cur.lastrowid)

    def add_sample(self, cycle: int, k: int, phase: float, state: RobotState, action: np.ndarray,
                   target: np.ndarray) -> None:
        """Commit one sample now (it is in the OS when this returns). A repeat of (cycle, k) is ignored."""
        self.db.execute("INSERT OR IGNORE INTO samples VALUES (?,?,?,?,?,?)",
                        (cycle, k, float(phase), state_to_blob(state), np.asarray(action, np.float64).tobytes(),
                         np.asarray(target, np.float64).tobytes()))

    def close_cycle(self, cycle: int, end: RobotState | None, complete: bool, rewards: RewardConfig,
                    fsync: bool = True) -> bool:
        """Record the cycle's end, compute its transitions with every primitive's reward, and fsync (unless
        ``fsync`` is False: the caller calls :meth:`fsync` itself; committed, the cycle survives the process
        being killed all the same).

        Returns True when the robot fell during the cycle. A cycle without an end state (the process
        died) closes on its own samples: each sample but the last gets a transition."""
        row = self.db.execute("SELECT episode_start, start FROM cycles WHERE id = ?", (cycle,)).fetchone()
        if row is None:
            raise ValueError(f"no cycle {cycle} in {self.path}")
        samples = self.db.execute("SELECT k, phase, state FROM samples WHERE cycle = ? ORDER BY k",
                                  (cycle,)).fetchall()
        states = [blob_to_state(s) for _, _, s in samples]
        phases = [float(p) for _, p, _ in samples]
        ks = [int(k) for k, _, _ in samples]
        if end is not None:
            states.append(end)
            phases.append(1.0)
        fell = False
        self.db.execute("BEGIN")
        try:
            if len(states) >= 2:
                c = CycleStates.from_states(states, phases, blob_to_state(row[1]).pose, blob_to_state(row[0]).pose)
                r = all_rewards(c, rewards)
                fallen = np.array([has_fallen(s.pose) for s in states[1:]])
                first = int(np.argmax(fallen)) if fallen.any() else len(fallen)
                fell = bool(fallen.any())
                for i in range(len(states) - 1):
                    # A fall is not an end of the task: the robot is put back and goes on, so the
                    # value bootstraps (done stays 0). Ending the return there would make a fall a
                    # way out of the per-sample joint-speed costs, which the learner soon finds.
                    self.db.execute("INSERT OR REPLACE INTO transitions VALUES (?,?,?,?,?,?,?)",
                                    (cycle, ks[i], phases[i + 1] % 1.0, 0, int(i <= first),
                                     _real(r["forward"][i]), _real(r["turn_right"][i])))
            self.db.execute("UPDATE cycles SET end_state = ?, complete = ?, closed = 1, fell = ? WHERE id = ?",
                            (None if end is None else state_to_blob(end), int(complete), int(fell), cycle))
            self.db.execute("COMMIT")
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        if fsync:
            self.fsync()
        return fell

    def close_open_cycles(self, rewards: RewardConfig) -> list[int]:
        """Close cycles that a killed process left open, on the samples they have. Returns their ids."""
        ids = [int(r[0]) for r in self.db.execute("SELECT id FROM cycles WHERE closed = 0 ORDER BY id")]
        for cycle in ids:
            self.close_cycle(cycle, None, False, rewards)
        return ids

    def add_iteration(self, iteration: int, data: dict[str, Any]) -> None:
        self.db.execute("INSERT OR REPLACE INTO iterations VALUES (?, ?)", (iteration, json.dumps(data)))
        self.fsync()

    # -- reading ------------------------------------------------------------------------------------
    def iterations(self) -> list[dict[str, Any]]:
        return [json.loads(r[0]) for r in self.db.execute("SELECT data FROM iterations ORDER BY iteration")]

    def count_samples(self, reset: bool = False) -> int:
        """Samples of the run's training and validation cycles (``reset``: of its reset cycles instead)."""
        op = "=" if reset else "!="
        return int(self.db.execute(f"SELECT COUNT(*) FROM samples s JOIN cycles c ON c.id = s.cycle "
                                   f"WHERE c.purpose {op} 'reset'").fetchone()[0])

    def count_complete_cycles(self, iteration: int, purpose: str = "train") -> int:
        return int(self.db.execute("SELECT COUNT(*) FROM cycles WHERE iteration = ? AND complete = 1 AND purpose = ?",
                                   (iteration, purpose)).fetchone()[0])

    def max_episode(self) -> int:
        row = self.db.execute("SELECT MAX(episode) FROM cycles").fetchone()
        return -1 if row[0] is None else int(row[0])

    def max_cycle(self) -> int:
        row = self.db.execute("SELECT MAX(id) FROM cycles").fetchone()
        return 0 if row[0] is None else int(row[0])

    def cycle_rows(self, iteration: int | None = None,
                   purpose: str = "train") -> Iterator[tuple[int, RobotState, RobotState | None, float]]:
        """(id, start, end, period_s) of closed cycles of ``purpose``, of one iteration or all."""
        q = "SELECT id, start, end_state, period_s FROM cycles WHERE closed = 1 AND purpose = ?"
        args: tuple[Any, ...] = (purpose,)
        if iteration is not None:
            q += " AND iteration = ?"
            args = (purpose, iteration)
        for cid, start, end, period in self.db.execute(q + " ORDER BY id", args):
            yield int(cid), blob_to_state(start), None if end is None else blob_to_state(end), float(period)

    def transitions(self, after_cycle: int = 0, relabel: RewardConfig | None = None,
                    purpose: str | None = None, states: bool = False,
                    iteration: int | None = None) -> TransitionArrays:
        """Usable transitions of cycles with id > ``after_cycle`` (of cycles of ``purpose`` only, and
        of ``iteration`` only, if given). With ``relabel``, every reward is computed anew from the
        stored states with those weights (the off-policy relabel). With ``states``, the robot's states
        around each sample too."""
        q = ("SELECT t.cycle, t.k, s.phase, t.next_phase, s.action, t.done, t.r_forward, t.r_turn_right"
             + (", COALESCE(b.state, c.start), s.state, COALESCE(n.state, c.end_state, s.state) " if states else " ")
             + "FROM transitions t JOIN samples s ON s.cycle = t.cycle AND s.k = t.k JOIN cycles c ON c.id = t.cycle "
             + ("LEFT JOIN samples b ON b.cycle = t.cycle AND b.k = t.k - 1 "
                "LEFT JOIN samples n ON n.cycle = t.cycle AND n.k = t.k + 1 " if states else "")
             + "WHERE t.usable = 1 AND t.cycle > ?")
        args: tuple[Any, ...] = (after_cycle,)
        if purpose is not None:
            q += " AND c.purpose = ?"
            args += (purpose,)
        if iteration is not None:
            q += " AND c.iteration = ?"
            args += (iteration,)
        rows = self.db.execute(q + " ORDER BY t.cycle, t.k", args).fetchall()
        n = len(rows)
        action = np.frombuffer(b"".join(r[4] for r in rows), dtype=np.float64).reshape(n, robot.N_JOINTS)
        rewards = {"forward": np.array([_nan(r[6]) for r in rows], dtype=float),
                   "turn_right": np.array([_nan(r[7]) for r in rows], dtype=float)}
        out = TransitionArrays(np.array([r[2] for r in rows], dtype=float), np.array([r[3] for r in rows], float),
                               action.copy(), np.array([r[5] for r in rows], float), rewards,
                               np.array([r[0] for r in rows], dtype=np.int64))
        if states:
            blobs = [np.frombuffer(b"".join(r[col] for r in rows), dtype=np.float64).reshape(n, STATE_LEN).copy()
                     for col in (8, 9, 10)]
            out = dataclasses.replace(out, prev_state=blobs[0], state=blobs[1], next_state=blobs[2])
        if relabel is not None and n:
            out = self._relabelled(out, np.array([r[1] for r in rows], dtype=np.int64), relabel)
        return out

    def _relabelled(self, tr: TransitionArrays, ks: np.ndarray, config: RewardConfig) -> TransitionArrays:
        new = {name: np.full(len(tr), np.nan) for name in REWARD_NAMES}
        index = {(int(c), int(k)): i for i, (c, k) in enumerate(zip(tr.cycle, ks, strict=True))}
        for cid in np.unique(tr.cycle):
            row = self.db.execute("SELECT episode_start, start, end_state FROM cycles WHERE id = ?",
                                  (int(cid),)).fetchone()
            samples = self.db.execute("SELECT k, phase, state FROM samples WHERE cycle = ? ORDER BY k",
                                      (int(cid),)).fetchall()
            states = [blob_to_state(s) for _, _, s in samples]
            phases = [float(p) for _, p, _ in samples]
            if row[2] is not None:
                states.append(blob_to_state(row[2]))
                phases.append(1.0)
            if len(states) < 2:
                continue
            c = CycleStates.from_states(states, phases, blob_to_state(row[1]).pose, blob_to_state(row[0]).pose)
            r = all_rewards(c, config)
            for i, (k, _, _) in enumerate(samples[:len(states) - 1]):
                j = index.get((int(cid), int(k)))
                if j is not None:
                    for name in REWARD_NAMES:
                        new[name][j] = r[name][i]
        return dataclasses.replace(tr, rewards=new)


def _real(x: float) -> float | None:
    return None if not np.isfinite(x) else float(x)


def _nan(x: float | None) -> float:
    return float("nan") if x is None else float(x)
