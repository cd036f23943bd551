"""``daisyd bench ws``: the daemon's control loop under WebSocket and REST load.

Starts a real ``daisyd serve`` (simulated Daisy, 200 Hz loop by default, walking a forward primitive the
whole time, or with ``--train`` running a training run: cycles on the loop, SAC updates off it, or with
``--goals`` walking to goals with the planner: round a 2 m square again and again, at ``--horizon``,
6 by default, each decision searched on the daemon's planning thread while the cycle before plays),
connects ``--clients`` WebSocket clients of which one completes the handshake and then never reads, and polls the REST API (``/api/status`` and ``/api/state``) meanwhile. Prints the loop's period
error over the run (from the daemon's lifetime histogram, the run's ticks only), each reader's frame rate,
latency (server timestamp to receipt) and longest gap, the REST latencies, and when the stuck client was
dropped. The target: p99 period error < 1 ms and no reader slowed by the stuck one.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
from email.message import Message
from pathlib import Path
from typing import Any

import numpy as np

from daisyd.bench._http import json_request


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _http(url: str, method: str = "GET", body: Any = None, token: str = "") -> Any:
    """The JSON body of a request that must succeed (an error status raises urllib's HTTPError)."""
    status, data = json_request(url, method, body, token)
    if status >= 400:
        raise urllib.error.HTTPError(url, status, f"{method} {url} -> {status} {data}", Message(), None)
    return data


def _walking_library(directory: Path) -> str:
    """The library to walk with: the shipped one if there is one, else the hand-written tripod gait."""
    from daisyd.daemon.service import DEFAULT_LIBRARY
    from daisyd.library import FORWARD, STAND, PrimitiveLibrary, list_versions
    from daisyd.primitives import StandStill

    if list_versions(DEFAULT_LIBRARY):
        shutil.copytree(DEFAULT_LIBRARY, directory)
        return "shipped default library"
    from daisyd.gaits import tripod_forward

    # Load only: the hand-written gait stands in for a learned one to make the robot walk in the benchmark.
    PrimitiveLibrary({FORWARD: tripod_forward(), STAND: StandStill()},
                     provenance={"note": "benchmark load: hand-written tripod gait"}).save(directory)
    return "hand-written tripod gait (no library shipped)"


def core_pid(loop: dict[str, Any]) -> int | None:
    """The control core's pid from ``GET /api/loop`` (None with the loop in the daemon's process)."""
    words = str(loop.get("scheduling", "")).split()
    return int(words[2].rstrip(":")) if words[:2] == ["core", "process"] else None


def stop_daemon(proc: subprocess.Popen[Any], core: int | None, timeout_s: float = 60.0) -> None:
    """Stop a ``daisyd serve`` the benchmark started (SIGTERM: motors, then state, then its core), and make
    sure of its control core: a daemon that had to be killed (an orderly stop longer than ``timeout_s``: a
    SAC update finishing on a loaded machine) leaves its core standing the robot, at real-time priority,
    for :data:`daisyd.core.ORPHAN_EXIT_S`, a load on every later measurement."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    if core is None:
        return
    deadline = time.monotonic() + 20.0
    while Path(f"/proc/{core}").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    if Path(f"/proc/{core}").exists():
        os.kill(core, signal.SIGTERM)


def _percentile_of_histogram(counts: np.ndarray, bin_ms: float, q: float) -> float:
    total = counts.sum()
    if total == 0:
        return 0.0
    idx = int(np.searchsorted(np.cumsum(counts), q / 100.0 * total))
    return (idx + 1) * bin_ms  # upper edge of the bin: never flatters the figure


def stuck_client(port: int, token: str) -> socket.socket:
    """A WebSocket client that completes the handshake and then never reads (tiny receive buffer)."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
    s.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAuthorization: Bearer {token}\r\n"
               f"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
               "Sec-WebSocket-Version: 13\r\n\r\n").encode())
    return s


async def _reader(url: str, seconds: float, token: str) -> dict[str, float]:
    import websockets

    arrivals: list[float] = []
    made: list[float] = []
    latencies: list[float] = []
    closed = 0.0
    async with websockets.connect(url, max_size=2**22, additional_headers={"Authorization": f"Bearer {token}"}) as ws:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                msg = json.loads(await asyncio.wait_for(ws.recv(), timeout=5.0))
            except websockets.ConnectionClosed:
                # Dropped by the daemon as a slow reader (this benchmark's own process starved of the CPU on a
                # loaded machine): counted, the figures are what it read until then.
                closed = 1.0
                break
            if msg.get("type") != "telemetry":
                continue
            arrivals.append(time.monotonic())
            made.append(float(msg["ts"]))
            latencies.append((time.time() - made[-1]) * 1e3)
    t = np.asarray(arrivals)
    gaps = np.diff(t) * 1e3 if t.size > 1 else np.zeros(1)
    # The same gaps by the server's clock (when the daemon made each frame): the daemon's own silence, apart
    # from this client's (a reader starved of the CPU on a loaded machine sees gaps the daemon did not make).
    made_gaps = np.diff(np.asarray(made)) * 1e3 if len(made) > 1 else np.zeros(1)
    lat = np.asarray(latencies) if latencies else np.zeros(1)
    return {"closed": closed, "frames": float(t.size), "rate_hz": float((t.size - 1) / (t[-1] - t[0])) if t.size > 1 else 0.0,
            "latency_p50_ms": float(np.percentile(lat, 50)), "latency_p99_ms": float(np.percentile(lat, 99)),
            "max_gap_ms": float(gaps.max()), "max_server_gap_ms": float(made_gaps.max())}


async def _poller(base: str, seconds: float, hz: float) -> dict[str, float]:
    times: list[float] = []
    end = time.monotonic() + seconds
    paths = ("/api/status", "/api/state")
    i = 0
    while time.monotonic() < end:
        t0 = time.perf_counter()
        await asyncio.to_thread(_http, base + paths[i % 2])
        times.append((time.perf_counter() - t0) * 1e3)
        i += 1
        await asyncio.sleep(max(0.0, 1.0 / hz - (time.perf_counter() - t0)))
    a = np.asarray(times)
    return {"requests": float(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))}


#: The goals of ``--goals``: a 2 m square from the start, walked round eight times (one goal run).
SQUARE = [(2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (0.0, 0.0)] * 8


def _goal(base: str, token: str, horizon: int) -> int:
    """Dispatch the square at ``horizon``; its run id."""
    body = {"waypoints": [list(p) for p in SQUARE], "horizon": horizon, "max_cycles": 5000}
    return int(_http(base + "/api/goals", "POST", body, token=token)["run_id"])


async def _goal_driver(base: str, token: str, horizon: int, seconds: float, first: int) -> dict[str, Any]:
    """Keep a goal run going for ``seconds`` (a run that ended, arrived or not, is dispatched again);
    what the runs did: waypoints reached, cycles walked, how each ended."""
    runs = [first]
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        await asyncio.sleep(1.0)
        status = await asyncio.to_thread(_http, base + "/api/status")
        if not (status.get("job") or {}).get("active"):
            runs.append(await asyncio.to_thread(_goal, base, token, horizon))
    goals = {g["run_id"]: g for g in await asyncio.to_thread(_http, base + "/api/goals?limit=100", "GET", None, token)}
    plan = await asyncio.to_thread(_http, base + "/api/plan", "GET", None, token)
    return {"runs": len(runs), "states": [goals.get(r, {}).get("status") for r in runs],
            "waypoints_reached_last_run": plan.get("index"), "cycles_last_run": plan.get("cycles"),
            "state_last_run": plan.get("state")}


async def _dropped_at(base: str, before: int, seconds: float) -> float | None:
    start = time.monotonic()
    while time.monotonic() - start < seconds:
        status = await asyncio.to_thread(_http, base + "/api/status")
        if status["clients"]["dropped_clients"] > before:
            return time.monotonic() - start
        await asyncio.sleep(0.25)
    return None


def run(seconds: float = 30.0, clients: int = 20, rate_hz: float = 200.0, poll_hz: float = 20.0,
        camera_hz: float = 5.0, realtime_priority: int = 10, train: bool = False,
        control_process: bool = True, record_runs: bool = False, goals: bool = False,
        horizon: int = 6) -> dict[str, Any]:
    if clients < 2:
        raise ValueError("need at least 2 clients (one of them never reads)")
    if train and goals:
        raise ValueError("--train and --goals are two workloads: one at a time")
    if not np.isfinite(seconds) or seconds <= 0:
        raise ValueError("seconds must be > 0")
    tmp = Path(tempfile.mkdtemp(prefix="daisyd-bench-ws-"))
    library_note = _walking_library(tmp / "library")
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    cmd = [sys.executable, "-m", "daisyd", "serve", "--data-dir", str(tmp), "--port", str(port),
           "--rate", str(rate_hz), "--camera-hz", str(camera_hz), "--config", str(tmp / "daisyd.toml")]
    (tmp / "daisyd.toml").write_text(f"[daemon]\nrealtime_priority = {int(realtime_priority)}\n"
                                     f"control_process = {'true' if control_process else 'false'}\n"
                                     f"record_runs = {'true' if record_runs else 'false'}\n")
    # A session of its own, as under systemd: on a kernel with autogroup scheduling the daemon then has
    # its own share of the CPU instead of splitting one with this benchmark's readers.
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    core: int | None = None
    try:
        deadline = time.monotonic() + 60.0
        while True:
            try:
                if _http(base + "/api/health")["healthy"]:
                    break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"daisyd serve did not start: {proc.stderr.read() if proc.stderr else ''}")
            time.sleep(0.2)
        token = (tmp / "token").read_text().strip()
        core = core_pid(_http(base + "/api/loop"))
        _http(base + "/api/enable", "POST", token=token)
        first_goal = 0
        if train:
            # A training run instead: 2 s training cycles, 3 per iteration, then 500 SAC updates off the loop.
            _http(base + "/api/train", "POST", {"primitive": "forward", "iterations": 500, "cycles_per_iteration": 3,
                                                "updates_per_iteration": 500, "episode_cycles": 3}, token=token)
        elif goals:
            first_goal = _goal(base, token, horizon)
        else:
            _http(base + "/api/play", "POST", {"primitive": "forward", "cycles": 1000}, token=token)
        time.sleep(2.0)  # past the first cycle's start
        measured_from = time.time()
        before = _http(base + "/api/loop")
        stuck = stuck_client(port, token)
        url = f"ws://127.0.0.1:{port}/ws"

        async def everything() -> tuple[list[dict[str, float]], dict[str, float], float | None, dict[str, Any] | None]:
            readers = [asyncio.create_task(_reader(url, seconds, token)) for _ in range(clients - 1)]
            poll = asyncio.create_task(_poller(base, seconds, poll_hz))
            dropped_before = int(_http(base + "/api/status")["clients"]["dropped_clients"])
            drop = asyncio.create_task(_dropped_at(base, dropped_before, seconds))
            driver = asyncio.create_task(_goal_driver(base, token, horizon, seconds, first_goal)) if goals else None
            return (list(await asyncio.gather(*readers)), await poll, await drop,
                    await driver if driver is not None else None)

        readers, rest, dropped_after, goal_runs = asyncio.run(everything())
        after = _http(base + "/api/loop")
        stuck.close()
        status = _http(base + "/api/status")
        # With the control core: stands it made on its own because the daemon was silent for core_timeout_ms.
        events = _http(base + "/api/events?limit=1000", token=token)
        core_stands = [{"message": e["message"], "silent_s": e["data"].get("silent_s")}
                       for e in events if e["kind"] == "core_held"]
        # With the control core: each silence of the daemon's feed over 100 ms (ms), as the core saw it.
        feed_late = [float(e["data"]["silent_ms"]) for e in events
                     if e["kind"] == "core_feed_late" and float(e["t"]) >= measured_from]
    finally:
        stop_daemon(proc, core)
        shutil.rmtree(tmp, ignore_errors=True)
    n = max(len(before["counts"]), len(after["counts"]))
    hist = np.zeros(n, dtype=np.int64)
    hist[:len(after["counts"])] += np.asarray(after["counts"], dtype=np.int64)
    hist[:len(before["counts"])] -= np.asarray(before["counts"], dtype=np.int64)
    bin_ms = float(after["bin_ms"])
    # The histogram's last bin holds every error past its range: the measured window's stalls say by how much.
    stalls = [st for st in after.get("stalls", []) if st["tick"] > before["ticks"]]
    window_max = max((float(st["error_ms"]) for st in stalls), default=0.0)
    return {
        "rate_hz": rate_hz, "seconds": seconds, "clients": clients, "library": library_note,
        "workload": "training run" if train else f"goals at horizon {horizon}" if goals else "forward primitive",
        "control_process": control_process,
        "record_runs": record_runs,
        "loop_ticks": int(hist.sum()),
        "loop_p50_period_error_ms": round(_percentile_of_histogram(hist, bin_ms, 50), 3),
        "loop_p99_period_error_ms": round(_percentile_of_histogram(hist, bin_ms, 99), 3),
        "loop_max_period_error_ms": round(max(window_max, (int(np.flatnonzero(hist[:-1]).max()) + 1) * bin_ms
                                              if hist[:-1].any() else 0.0), 3),
        "loop_worst_stalls": sorted(stalls, key=lambda st: -st["error_ms"])[:5],
        "loop_ticks_over_1ms": int(hist[int(round(1.0 / bin_ms)):].sum()),
        "loop_scheduling": after.get("scheduling"),
        "readers_min_rate_hz": round(min(r["rate_hz"] for r in readers), 2),
        "readers_max_latency_p99_ms": round(max(r["latency_p99_ms"] for r in readers), 2),
        "readers_median_latency_p50_ms": round(float(np.median([r["latency_p50_ms"] for r in readers])), 2),
        "readers_max_gap_ms": round(max(r["max_gap_ms"] for r in readers), 1),
        "readers_max_server_gap_ms": round(max(r["max_server_gap_ms"] for r in readers), 1),
        "readers_dropped": int(sum(r["closed"] for r in readers)),
        "stuck_client_dropped_after_s": round(dropped_after, 2) if dropped_after is not None else None,
        "dropped_clients": status["clients"]["dropped_clients"],
        "rest_requests": int(rest["requests"]), "rest_p50_ms": round(rest["p50_ms"], 2),
        "rest_p99_ms": round(rest["p99_ms"], 2),
        "core_stands": core_stands,
        "core_feed_late_ms": sorted(feed_late, reverse=True)[:10],
        "core_feed_max_silence_ms": max(feed_late, default=None) if control_process else None,
        "robot_cycles_played": (status.get("job") or {}).get("progress", {}).get("cycles"),
        "robot_displacement": (status.get("job") or {}).get("progress", {}).get("displacement"),
        "goal_runs": goal_runs,
    }


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    parser = sub.add_parser("ws", help="control loop period error under WebSocket and REST load")
    parser.add_argument("--seconds", type=float, default=30.0, help="measured duration (default 30)")
    parser.add_argument("--clients", type=int, default=20, help="WebSocket clients, one never reads (default 20)")
    parser.add_argument("--rate", type=float, default=200.0, help="control loop rate (Hz, default 200)")
    parser.add_argument("--poll-hz", type=float, default=20.0, help="REST requests per second (default 20)")
    parser.add_argument("--camera-hz", type=float, default=5.0, help="camera view rate (default 5, 0 = off)")
    parser.add_argument("--realtime-priority", type=int, default=10,
                        help="the daemon's realtime_priority (default 10; 0 = normal scheduling)")
    parser.add_argument("--train", action="store_true",
                        help="run a training run (cycles on the loop, SAC updates off it) instead of walking")
    parser.add_argument("--goals", action="store_true",
                        help="walk to goals with the planner (round a 2 m square, again and again) instead of "
                             "walking one primitive")
    parser.add_argument("--horizon", type=int, default=6,
                        help="the planner's horizon with --goals (primitives, default 6)")
    parser.add_argument("--control-process", action=argparse.BooleanOptionalAction, default=True,
                        help="the daemon with its loop in the control core's process ([daemon] control_process, "
                             "the default); --no-control-process: on a thread of the daemon's own process")
    parser.add_argument("--record-runs", action="store_true",
                        help="the daemon records the run into its MCAP file ([daemon] record_runs; off here so "
                             "that figures compare with those before recordings)")
    parser.add_argument("--json", action="store_true", help="print only the JSON figures")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    figures = run(args.seconds, args.clients, args.rate, args.poll_hz, args.camera_hz, args.realtime_priority,
                  args.train, args.control_process, args.record_runs, args.goals, args.horizon)
    if args.json:
        print(json.dumps(figures))
        return 0
    f = figures
    print(f"daisyd serve, {f['rate_hz']:g} Hz loop ({f['loop_scheduling']}), {f['workload']}; {f['clients']} WebSocket "
          f"clients (1 never reads), REST polling; {f['seconds']:g} s, {f['loop_ticks']} ticks")
    print(f"  loop period error: p50 {f['loop_p50_period_error_ms']} ms, p99 {f['loop_p99_period_error_ms']} ms, "
          f"max {f['loop_max_period_error_ms']} ms, {f['loop_ticks_over_1ms']} ticks over 1 ms "
          f"(target p99 < 1 ms: {'met' if f['loop_p99_period_error_ms'] < 1.0 else 'NOT met'})")
    print(f"  readers: min rate {f['readers_min_rate_hz']} Hz, latency p50 {f['readers_median_latency_p50_ms']} ms, "
          f"worst p99 {f['readers_max_latency_p99_ms']} ms, longest gap {f['readers_max_gap_ms']} ms "
          f"({f['readers_max_server_gap_ms']} ms between the frames' server timestamps)")
    print(f"  stuck client dropped after {f['stuck_client_dropped_after_s']} s (dropped clients: "
          f"{f['dropped_clients']})")
    print(f"  REST: {f['rest_requests']} requests, p50 {f['rest_p50_ms']} ms, p99 {f['rest_p99_ms']} ms")
    return 0
