"""Background tasks under supervision: a dead one turns health to 503, is reported and restarted."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from test_daemon_support import gait_library, wait_for

from daisyd.daemon import service
from daisyd.daemon.app import create_app
from daisyd.daemon.config import load_config
from daisyd.daemon.service import Daemon
from daisyd.daemon.supervisor import TaskSupervisor


def test_a_dead_telemetry_task_turns_health_to_503_until_it_runs_again(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    gait_library(tmp_path / "library")
    daemon = Daemon(load_config(None, data_dir=str(tmp_path), camera_hz=0.0, allowed_hosts=["testserver"]))
    daemon.supervisor.restart_delay_s = 0.5
    frame = service.telemetry_frame
    broken = {"on": False}

    def telemetry_frame(*a: object, **kw: object) -> object:
        if broken["on"]:
            raise RuntimeError("telemetry broke")
        return frame(*a, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(service, "telemetry_frame", telemetry_frame)
    with TestClient(create_app(daemon)) as client:
        assert client.get("/api/health").status_code == 200
        broken["on"] = True
        down = wait_for(lambda: r if (r := client.get("/api/health")).status_code == 503 else None, timeout=5.0)
        body = down.json()
        assert not body["healthy"] and "telemetry" in body["reason"] and "telemetry broke" in body["reason"]
        tasks = {t["name"]: t for t in body["tasks"]}  # the telemetry task among the daemon's others (api_beat)
        assert tasks["telemetry"]["failures"] >= 1 and all(t["failures"] == 0 for n, t in tasks.items()
                                                            if n != "telemetry")
        broken["on"] = False
        wait_for(lambda: client.get("/api/health").status_code == 200 or None, timeout=5.0)
        daemon.events.flush()
        kinds = [e["kind"] for e in client.get("/api/events").json()]
        assert "task_failed" in kinds


def test_a_task_that_keeps_failing_is_left_down_and_reported() -> None:
    async def run() -> tuple[bool, str, list[dict[str, object]]]:
        sup = TaskSupervisor(max_restarts=2, window_s=60.0, restart_delay_s=0.01)
        calls = {"n": 0}

        async def bad() -> None:
            calls["n"] += 1
            raise ValueError("no")

        async def good() -> None:
            await asyncio.sleep(3600)

        sup.start("bad", bad)
        sup.start("good", good)
        for _ in range(100):
            await asyncio.sleep(0.01)
            if sup.tasks["bad"].given_up:
                break
        healthy, reason = sup.health()
        status = sup.status()
        await sup.stop()
        assert calls["n"] == 3  # the first run and two restarts
        return healthy, reason, status

    healthy, reason, status = asyncio.run(run())
    assert not healthy and reason == "background task bad failed for good: ValueError: no"
    assert status[0]["given_up"] and status[1]["running"]
