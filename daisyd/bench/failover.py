"""``daisyd bench failover``: kill -9 of the daemon while the robot walks, then while it trains.

Starts ``daisyd serve --control-process`` on the simulated Daisy, or with ``--backend emulated`` on the
emulated Daisy behind the CAN protocol (``daisyd/drivers/configs/emulated.toml``, the emulator inside the
core's process; its own data directory either way), walks the
forward primitive, kills the daemon's process outright (SIGKILL) and starts it again; the control core
stood the robot on its own and reports it to the new daemon (the ``core_held`` event). Then the same
during a training run, which is resumed (``POST /api/runs/ID/resume``) once the daemon is back.

Per phase: ``stop_latency_ms`` (from the kill to the core's first tick holding the joints;
``detect_latency_ms``, to the core's decision, the rest the tick that follows; ``reason``, what the core
saw: the daemon's process dying, its connection closed, or its silence),
``body_height_drop_m`` (the tracked body height when the core stood, less its lowest over the next
2 s), ``samples_lost`` (training: samples stored before the kill that the resumed run does not have;
walking plays no learning samples: 0 by construction, the count of cycles the play run had stored is
``cycles_stored``), and whether the robot went on: ``resumed`` (walking: a new play run moved the body;
training: the resumed run stored new samples beside every old one).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
import urllib.error
from pathlib import Path
from typing import Any

from daisyd.bench.ws import _free_port, _http, _walking_library, core_pid, stop_daemon

TRAIN = {"primitive": "forward", "iterations": 3, "cycles_per_iteration": 3, "updates_per_iteration": 50,
         "episode_cycles": 3}


class _Daemon:
    """``daisyd serve --control-process`` on ``data_dir``."""

    def __init__(self, data_dir: Path, port: int, rate_hz: float, config: Path | None):
        self.data_dir = data_dir
        self.base = f"http://127.0.0.1:{port}"
        cmd = [sys.executable, "-m", "daisyd", "serve", "--control-process", "--data-dir", str(data_dir),
               "--port", str(port), "--rate", str(rate_hz), "--camera-hz", "0"]
        if config is not None:
            cmd += ["--backend", "hardware", "--config", str(config)]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # A restarted daemon imports torch and the learning stack again: minutes on a loaded machine.
        deadline = time.monotonic() + 240.0
        while True:
            try:
                if _http(self.base + "/api/health")["healthy"]:
                    break
            except (OSError, urllib.error.URLError, ValueError):
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"daisyd serve did not start (exit {self.proc.poll()})")
            time.sleep(0.1)
        self.token = (data_dir / "token").read_text().strip()

    def call(self, method: str, path: str, body: Any = None) -> Any:
        return _http(self.base + path, method, body, token=self.token)

    def kill(self) -> float:
        """SIGKILL; returns the wall time just before it."""
        t = time.time()
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)
        return t

    def terminate(self, core: int | None) -> None:
        stop_daemon(self.proc, core)


def _held(d: _Daemon, after: float, timeout: float = 10.0) -> list[dict[str, Any]]:
    """The core's reports of stands it made on its own since ``after`` (wall time), oldest first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        events = d.call("GET", "/api/events?limit=1000")
        held = [{"message": e["message"], **e["data"]} for e in sorted(events, key=lambda e: e["id"])
                if e["kind"] == "core_held" and float(e["data"].get("at", 0.0)) >= after - 1.0]
        if held:
            return held
        time.sleep(0.2)
    raise RuntimeError("the restarted daemon got no core_held report")


def _figures(reports: list[dict[str, Any]], killed: float) -> dict[str, Any]:
    held = reports[0]
    held_at = held.get("held_at")
    z0, z1 = held.get("z_at_stop"), held.get("z_min")
    at = held.get("at")
    return {"stop_latency_ms": round((float(held_at) - killed) * 1e3, 2) if held_at is not None else None,
            "detect_latency_ms": round((float(at) - killed) * 1e3, 2) if at is not None else None,
            "body_height_drop_m": round(float(z0) - float(z1), 4) if z0 is not None and z1 is not None else None,
            "body_height_at_stop_m": z0, "reason": held.get("reason"),
            # Stands for any other reason since (a restarted daemon that went silent): none expected.
            "other_stands": [r["reason"] for r in reports[1:]]}


def _sample_keys(run_dir: Path) -> set[tuple[int, int]]:
    con = sqlite3.connect(f"file:{run_dir / 'samples.sqlite'}?mode=ro", uri=True)
    try:
        return {(int(c), int(k)) for c, k in con.execute("SELECT cycle, k FROM samples")}
    finally:
        con.close()


def _wait(predicate: Any, timeout: float) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise TimeoutError("the benchmark's condition was not met in time")


def _enable_again(d: _Daemon) -> bool:
    """Whether the restarted daemon found the robot still enabled; if not, enable it, as an operator would
    (the emulated robot's motors are disabled by the time a daemon attaches again; the simulator's stay on)."""
    if d.call("GET", "/api/state")["enabled"]:
        return True
    d.call("POST", "/api/enable")
    return False


def _emulated_config(tmp: Path) -> Path:
    import re

    import daisyd

    source = Path(daisyd.__file__).resolve().parent / "drivers" / "configs" / "emulated.toml"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        udp = int(s.getsockname()[1])
    config = tmp / "emulated.toml"
    # A free UDP port for the emulated tracker, so that other emulated robots on the machine do not meet it.
    config.write_text(re.sub(r"(?m)^port = \d+", f"port = {udp}", source.read_text()))
    return config


def _train(d: _Daemon, tmp: Path, port: int, rate_hz: float, config: Path | None) -> dict[str, Any]:
    """The training phase: its figures, or what went wrong; the daemon running now under ``daemon``."""
    try:
        run_id = int(d.call("POST", "/api/train", TRAIN)["run_id"])
        try:
            _wait(lambda: (d.call("GET", "/api/train")["progress"].get("samples") or 0) >= 150, 180.0)
        except TimeoutError:
            progress = d.call("GET", "/api/train")["progress"]
            raise TimeoutError(f"training did not reach 150 samples (state {progress.get('state')}, "
                               f"{progress.get('samples')} samples)") from None
        killed = d.kill()
        run_dir = Path(sqlite3.connect(tmp / "daisyd.sqlite").execute(
            "SELECT run_dir FROM runs WHERE id = ?", (run_id,)).fetchone()[0])
        before = _sample_keys(run_dir)
        d = _Daemon(tmp, port, rate_hz, config)
        train = _figures(_held(d, killed), killed)
        train["enabled_after_restart"] = _enable_again(d)
        resumed = d.call("POST", f"/api/runs/{run_id}/resume")
        _wait(lambda: len(_sample_keys(run_dir)) >= len(before) + 100, 60.0)
        after = _sample_keys(run_dir)
        train.update({"samples_at_kill": len(before), "samples_lost": len(before - after),
                      "samples_after_resume": len(after), "resumed": len(after) > len(before),
                      "resumed_run_id": resumed["run_id"]})
    except (TimeoutError, RuntimeError, OSError) as e:
        events = [f"{ev['kind']}: {ev['message']}" for ev in d.call("GET", "/api/events?limit=100")
                  if ev["level"] in ("warning", "error")][:6]
        return {"error": f"{type(e).__name__}: {e}", "events": events, "daemon": d}
    return {**train, "daemon": d}


def run(rate_hz: float = 200.0, walk_s: float = 3.0, backend: str = "sim") -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix="daisyd-bench-failover-"))
    _walking_library(tmp / "library")
    port = _free_port()
    config = _emulated_config(tmp) if backend == "emulated" else None
    out: dict[str, Any] = {"rate_hz": rate_hz, "backend": backend}
    d = _Daemon(tmp, port, rate_hz, config)
    core: int | None = None
    try:
        core = core_pid(d.call("GET", "/api/loop"))
        # -- walking ---------------------------------------------------------------------------------
        d.call("POST", "/api/enable")
        play = d.call("POST", "/api/play", {"primitive": "forward", "cycles": 1000})
        time.sleep(walk_s)
        killed = d.kill()
        d = _Daemon(tmp, port, rate_hz, config)
        walk = _figures(_held(d, killed), killed)
        rows = (tmp / "runs" / f"{int(play['run_id']):05d}" / "cycles.jsonl")
        walk["samples_lost"] = 0
        walk["cycles_stored"] = len(rows.read_text().splitlines()) if rows.exists() else 0
        walk["same_core"] = core_pid(d.call("GET", "/api/loop")) == core
        x0 = d.call("GET", "/api/state")["pose"]["x"]
        walk["enabled_after_restart"] = _enable_again(d)
        d.call("POST", "/api/play", {"primitive": "forward", "cycles": 3})
        walk["resumed"] = bool(_wait(lambda: d.call("GET", "/api/state")["pose"]["x"] > x0 + 0.2, 15.0))
        _wait(lambda: not (d.call("GET", "/api/status").get("job") or {}).get("active"), 15.0)
        out["walk"] = walk
        # -- training --------------------------------------------------------------------------------
        out["train"] = _train(d, tmp, port, rate_hz, config)
        d = out["train"].pop("daemon")
    finally:
        # A clean stop of the daemon stops the core; made sure of after a failure.
        d.terminate(core)
        shutil.rmtree(tmp, ignore_errors=True)
    out["targets"] = {phase: {"stop_within_50ms": (f.get("stop_latency_ms") or 1e9) < 50.0,
                              "body_up": (f.get("body_height_drop_m") or 1e9) < 0.02,
                              "no_sample_lost": f.get("samples_lost") == 0, "resumed": bool(f.get("resumed"))}
                      for phase, f in (("walk", out["walk"]), ("train", out["train"]))}
    return out


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    parser = sub.add_parser("failover", help="kill -9 of the daemon while the robot walks, then trains: the control "
                                             "core's stand")
    parser.add_argument("--rate", type=float, default=200.0, help="control loop rate (Hz, default 200)")
    parser.add_argument("--walk-seconds", type=float, default=3.0, help="walking before the first kill (default 3)")
    parser.add_argument("--backend", choices=("sim", "emulated"), default="sim",
                        help="the simulated Daisy (default) or the emulated one behind the CAN protocol")
    parser.add_argument("--json", action="store_true", help="print only the JSON figures")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    f = run(args.rate, args.walk_seconds, args.backend)
    if args.json:
        print(json.dumps(f))
        return 0
    for phase in ("walk", "train"):
        p = f[phase]
        if "error" in p:
            print(f"{phase}: {p['error']}")
            continue
        print(f"{phase}: stood {p['stop_latency_ms']} ms after the kill, body {p['body_height_drop_m']} m lower, "
              f"{p['samples_lost']} samples lost, resumed: {p['resumed']}")
    return 0
