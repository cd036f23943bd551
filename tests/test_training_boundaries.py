"""A daemon run's cycles back to back. Training: inside an episode the next cycle is queued while one
plays, so the robot is never held between them, in process and on the control core; an episode that
ends early (the tracked area's edge) cuts short the cycle queued after it; every sample taken is stored.
Fitting: on the control core, every cycle is queued before the one before it ends."""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from test_daemon_support import gait_library, wait_for

from daisyd.bench._boundaries import session_boundaries
from daisyd.control import Telemetry
from daisyd.daemon.app import create_app
from daisyd.daemon.config import load_config
from daisyd.daemon.service import Daemon
from daisyd.learning.storage import SampleStore
from daisyd.planner.coarse import FIT_TAG, CoarseFitter

TRAIN = {"primitive": "forward", "iterations": 1, "cycles_per_iteration": 4, "updates_per_iteration": 5,
         "episode_cycles": 4, "init_candidates": 1}


def _train(client: TestClient, daemon: Daemon, params: dict[str, object]) -> tuple[list[tuple[str, bool]], Path]:
    ticks: list[tuple[str, bool]] = []

    def on_tick(tel: Telemetry) -> None:
        ticks.append((tel.cycle_tag, tel.sample is not None))

    daemon.runner.add_listeners(tick=on_tick)
    assert client.post("/api/enable").status_code == 200
    r = client.post("/api/train", json=params)
    assert r.status_code == 201, r.text
    run_id = r.json()["run_id"]
    run = wait_for(lambda: q if (q := client.get(f"/api/runs/{run_id}").json())["status"] not in
                   ("running", "starting") else None, timeout=120.0)
    daemon.runner.remove_listeners(tick=on_tick)
    assert run["status"] == "done", run
    return ticks, Path(run["run_dir"])


#: How long each cycle's fsync takes on the slow disk below (s): an SD card's, on a robot's computer.
SLOW_FSYNC_S = 0.08


@pytest.mark.parametrize("control_process", [False, True], ids=["in_process", "core"])
def test_training_cycles_play_back_to_back_inside_an_episode(tmp_path: Path, control_process: bool,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """On a slow disk: storing a cycle takes the worker 16 ticks and more; the next cycle plays all the same."""
    fsync = SampleStore.fsync

    def slow_fsync(store: SampleStore) -> None:
        fsync(store)
        time.sleep(SLOW_FSYNC_S)

    monkeypatch.setattr(SampleStore, "fsync", slow_fsync)
    gait_library(tmp_path / "library")
    daemon = Daemon(load_config(None, data_dir=str(tmp_path), camera_hz=0.0, allowed_hosts=["testserver"],
                                control_process=control_process))
    with TestClient(create_app(daemon)) as client:
        client.headers["Authorization"] = f"Bearer {daemon.token}"
        ticks, run_dir = _train(client, daemon, TRAIN)
    found = session_boundaries(ticks, run_dir)
    # The iteration's four cycles in one episode, then its validation (a warm-up and two).
    assert found["boundaries_inside_episodes"] >= 3 + 2, found
    assert found["inside_held"] == 0, found
    assert found["between_episodes"] >= 1 and found["between_hold_ticks_min"] > 0, found  # the update
    assert found["samples_taken"] == found["samples_stored"] > 0, found


def test_an_episode_ended_at_the_area_s_edge_cuts_short_the_cycle_queued_after_it(tmp_path: Path) -> None:
    gait_library(tmp_path / "library")
    # An area narrower than twice its margin (0.5 m): every pose is near its edge, so each training
    # episode ends early, after its first cycle, while the next is queued already.
    (tmp_path / "daisyd.toml").write_text("[area]\nx_min = -0.4\nx_max = 0.6\ny_min = -0.45\ny_max = 0.45\n"
                                          "[sim]\nteleport = false\n")
    daemon = Daemon(load_config(tmp_path / "daisyd.toml", data_dir=str(tmp_path), camera_hz=0.0,
                                allowed_hosts=["testserver"]))
    with TestClient(create_app(daemon)) as client:
        client.headers["Authorization"] = f"Bearer {daemon.token}"
        ticks, run_dir = _train(client, daemon, {**TRAIN, "cycles_per_iteration": 2})
    found = session_boundaries(ticks, run_dir)
    assert found["samples_taken"] == found["samples_stored"] > 0, found
    con = sqlite3.connect(run_dir / "samples.sqlite")
    try:
        rows = con.execute("SELECT c.id, c.complete, COUNT(s.k) FROM cycles c JOIN samples s ON s.cycle = c.id "
                           "WHERE c.purpose != 'reset' GROUP BY c.id ORDER BY c.id").fetchall()
    finally:
        con.close()
    # The cycle queued after the first was cut short within ticks of the first's end, its samples kept.
    cut = [(complete, n) for _, complete, n in rows if not complete]
    assert cut and all(n < 100 for _, n in cut), rows


def test_fit_cycles_are_queued_in_the_core_before_the_boundary(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With a daemon slow to answer (each draw of the next cycle takes 8 ticks), no tick is held between two."""
    draw = CoarseFitter.__call__

    def slow_draw(fitter: CoarseFitter, last: object) -> object:
        if not fitter.done:
            time.sleep(0.04)
        return draw(fitter, last)  # type: ignore[arg-type]

    monkeypatch.setattr(CoarseFitter, "__call__", slow_draw)
    gait_library(tmp_path / "library", fit_cycles=0)
    daemon = Daemon(load_config(None, data_dir=str(tmp_path), camera_hz=0.0, allowed_hosts=["testserver"],
                                control_process=True))
    tags: list[str] = []
    with TestClient(create_app(daemon)) as client:
        client.headers["Authorization"] = f"Bearer {daemon.token}"
        daemon.runner.add_listeners(tick=lambda tel: tags.append(tel.cycle_tag))
        assert client.post("/api/enable").status_code == 200
        r = client.post("/api/fit", json={"cycles": 8})
        assert r.status_code == 201, r.text
        run_id = r.json()["run_id"]
        run = wait_for(lambda: q if (q := client.get(f"/api/runs/{run_id}").json())["status"] not in
                       ("running", "starting") else None, timeout=60.0)
    assert run["status"] == "done", run
    first, last = tags.index(FIT_TAG), len(tags) - 1 - tags[::-1].index(FIT_TAG)
    assert set(tags[first:last + 1]) == {FIT_TAG}
    assert run["progress"]["played"] == 8 and (last - first + 1) >= 8 * 190  # 8 cycles of 1 s, 200 Hz or more
