"""WebSocket telemetry from a real ``daisyd serve``: the token (a header) or a one-use ticket is checked at
the handshake, never the token in the address; frames come at 30 Hz or more, and a client that never
reads is dropped without slowing the loop or the other clients."""

from __future__ import annotations

import asyncio
import gc
import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import websockets
from test_daemon_support import Served, gait_library, wait_for

from daisyd.bench.ws import stuck_client


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    data = tmp_path_factory.mktemp("ws")
    gait_library(data / "library", fit_cycles=0)
    config = data / "daisyd.toml"
    config.write_text("[daemon]\ntelemetry_hz = 30\nclient_queue = 8\ncamera_hz = 0\n")
    with Served(data, config=config) as s:
        yield s


def ws_url(s: Served, query: str = "") -> str:
    return f"ws://127.0.0.1:{s.port}/ws" + query


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def test_handshake_needs_the_token_or_a_ticket(served: Served) -> None:
    async def attempt(url: str, headers: dict[str, str] | None = None) -> str:
        try:
            async with websockets.connect(url, additional_headers=headers, open_timeout=5) as ws:
                return json.loads(await ws.recv())["type"]
        except websockets.exceptions.InvalidStatus as e:
            return f"refused {e.response.status_code}"

    assert asyncio.run(attempt(ws_url(served))) == "refused 403"
    assert asyncio.run(attempt(ws_url(served), bearer("wrong"))) == "refused 403"
    # The token in the address is no credential (it would end up in logs and the browser's history).
    assert asyncio.run(attempt(ws_url(served, f"?token={served.token}"))) == "refused 403"
    assert asyncio.run(attempt(ws_url(served), bearer(served.token))) == "hello"
    # A ticket from the REST API opens one connection, once.
    ticket = served.call("POST", "/api/ws/ticket")
    assert ticket["expires_in_s"] <= 60 and len(ticket["ticket"]) >= 24
    assert asyncio.run(attempt(ws_url(served, f"?ticket={ticket['ticket']}"))) == "hello"
    assert asyncio.run(attempt(ws_url(served, f"?ticket={ticket['ticket']}"))) == "refused 403"
    assert served.request("POST", "/api/ws/ticket")[0] == 401
    # Each wrong credential is recorded.
    assert wait_for(lambda: [e for e in served.call("GET", "/api/events?limit=20") if e["kind"] == "auth_failed"],
                    timeout=5.0)


async def receive_for(url: str, seconds: float, token: str) -> list[tuple[float, dict[str, object]]]:
    frames = []
    async with websockets.connect(url, additional_headers=bearer(token)) as ws:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = json.loads(await asyncio.wait_for(ws.recv(), timeout=2.0))
            if msg["type"] == "telemetry":
                frames.append((time.monotonic(), msg))
    return frames


def test_telemetry_rate_and_content(served: Served) -> None:
    frames = asyncio.run(receive_for(ws_url(served), 2.0, served.token))
    rate = (len(frames) - 1) / (frames[-1][0] - frames[0][0])
    assert rate >= 29.0, rate
    f = frames[-1][1]
    assert len(f["q"]) == 18 and len(f["qd"]) == 18 and set(f["pose"]) == {"x", "y", "z", "roll", "pitch", "yaw"}  # type: ignore[arg-type]
    assert f["loop"]["healthy"] and f["loop"]["rate_hz"] == 240.0  # type: ignore[index]
    assert "job" in f and "plan" in f and "primitive" in f and "estop" in f


def test_stuck_client_is_dropped_and_others_keep_their_rate(served: Served) -> None:
    before = served.call("GET", "/api/status")["clients"]["dropped_clients"]
    stuck = stuck_client(served.port, served.token)
    try:
        async def watch() -> list[tuple[float, dict[str, object]]]:
            frames: list[tuple[float, dict[str, object]]] = []
            async with websockets.connect(ws_url(served), additional_headers=bearer(served.token)) as ws:
                end = time.monotonic() + 40.0
                while time.monotonic() < end:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), timeout=2.0))
                    if msg["type"] != "telemetry":
                        continue
                    frames.append((time.monotonic(), msg))
                    if msg["clients"]["dropped_clients"] > before and len(frames) > 60:  # type: ignore[index]
                        break
            return frames

        # The gaps measured are the daemon's: a full collection in this test process (after hundreds of
        # tests, 0.4-0.7 s) would stall the reader and show as one.
        gc.collect()
        gc.disable()
        try:
            frames = asyncio.run(watch())
        finally:
            gc.enable()
    finally:
        stuck.close()
    assert frames[-1][1]["clients"]["dropped_clients"] == before + 1  # type: ignore[index]
    times = [t for t, _ in frames]
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    rate = (len(times) - 1) / (times[-1] - times[0])
    # The reader kept its 30 Hz while the stuck client filled its queue, and the loop kept its period.
    assert rate >= 28.0 and max(gaps) < 0.25, (rate, max(gaps))
    loop = frames[-1][1]["loop"]
    assert loop["healthy"] and loop["mean_period_ms"] == pytest.approx(1000 / 240, rel=0.05)  # type: ignore[index]


def test_events_are_streamed(served: Served, tmp_path: Path) -> None:
    async def run() -> list[str]:
        kinds = []
        async with websockets.connect(ws_url(served), additional_headers=bearer(served.token)) as ws:
            served.call("POST", "/api/estop")
            served.call("POST", "/api/estop/reset")
            end = time.monotonic() + 5.0
            while time.monotonic() < end and "estop_reset" not in kinds:
                msg = json.loads(await asyncio.wait_for(ws.recv(), timeout=2.0))
                if msg["type"] == "event":
                    kinds.append(msg["kind"])
        return kinds

    kinds = asyncio.run(run())
    assert "estop" in kinds and "estop_reset" in kinds
    assert wait_for(lambda: not served.call("GET", "/api/status")["estop"], timeout=2.0)


@pytest.mark.slow
def test_bench_ws_prints_its_figures() -> None:
    import subprocess
    import sys

    from test_daemon_support import REPO

    r = subprocess.run([sys.executable, "-m", "daisyd", "bench", "ws", "--seconds", "6", "--clients", "4",
                        "--camera-hz", "0", "--json"], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    figures = json.loads(r.stdout)
    assert figures["rate_hz"] == 200.0 and figures["loop_ticks"] > 1000
    assert figures["dropped_clients"] == 1 and figures["stuck_client_dropped_after_s"] is not None
    assert figures["readers_min_rate_hz"] > 25.0 and figures["rest_requests"] > 50
    assert figures["robot_cycles_played"] >= 3 and figures["robot_displacement"]["dx_m"] > 0.5
    assert 0.0 <= figures["loop_p50_period_error_ms"] <= figures["loop_p99_period_error_ms"]


@pytest.mark.slow
def test_bench_ws_walks_to_goals_at_horizon_6() -> None:
    import subprocess
    import sys

    from test_daemon_support import REPO

    r = subprocess.run([sys.executable, "-m", "daisyd", "bench", "ws", "--seconds", "8", "--clients", "3",
                        "--camera-hz", "0", "--goals", "--horizon", "6", "--json"], capture_output=True, text=True,
                       timeout=150, cwd=REPO)
    assert r.returncode == 0, r.stderr
    figures = json.loads(r.stdout)
    assert figures["workload"] == "goals at horizon 6" and figures["loop_ticks"] > 1000
    # One goal run round the square, walking (a waypoint or two in 10 s), planned on the daemon's side.
    goals = figures["goal_runs"]
    assert goals["runs"] >= 1 and goals["cycles_last_run"] >= 3 and goals["state_last_run"] in ("running", "waiting_for_tracker")
    assert figures["readers_dropped"] == 0 and figures["core_stands"] == []
