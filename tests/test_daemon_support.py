"""Shared pieces of the daemon tests (no tests here): a walking library built from the hand-written
gaits (tests only), and a real ``daisyd serve`` subprocess."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from daisyd.bench._http import json_request
from daisyd.gaits import tripod_forward, tripod_turn_right
from daisyd.library import FORWARD, STAND, TURN_LEFT, TURN_RIGHT, PrimitiveLibrary
from daisyd.primitives import StandStill

REPO = Path(__file__).resolve().parents[1]


def gait_library(directory: Path, fit_cycles: int = 8) -> Path:
    """A library of the hand-written tripod gaits with coarse models fitted in the simulator (lockstep)."""
    from daisyd.planner.coarse import fit_in_sim, save_models

    lib = PrimitiveLibrary({FORWARD: tripod_forward(), TURN_RIGHT: tripod_turn_right(), STAND: StandStill()},
                           provenance={"note": "hand-written gaits, for tests only"})
    lib.with_mirror(TURN_LEFT, TURN_RIGHT)
    lib.sections["timing"] = {"train_period_s": 2.0, "test_period_s": 1.0}
    if fit_cycles:
        save_models(lib, fit_in_sim(lib, cycles=fit_cycles), str(directory))
    else:
        lib.save(directory)
    return directory


@contextlib.contextmanager
def in_process_daemon(data_dir: Path, config: Path | None = None, **overrides: Any) -> Iterator[tuple[Any, Any]]:
    """A daemon with its loop on a thread of this process (its backend reachable: the simulator by
    default, or the configuration file ``config``) over ``data_dir``, and a test client with its token:
    (daemon, client). ``overrides`` are configuration settings. Its jobs are stopped and the motors
    disabled at the end."""
    from fastapi.testclient import TestClient

    from daisyd.daemon.app import create_app
    from daisyd.daemon.config import load_config
    from daisyd.daemon.service import Daemon

    settings: dict[str, Any] = {"camera_hz": 0.0, "allowed_hosts": ["testserver"], "control_process": False,
                                **overrides}
    daemon = Daemon(load_config(config, data_dir=str(data_dir), **settings))
    with TestClient(create_app(daemon)) as c:
        c.headers["Authorization"] = f"Bearer {daemon.token}"
        yield daemon, c
        daemon.jobs.stop("test over")
        daemon.runner.disable()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Served:
    """``daisyd serve`` in a subprocess on a free port; HTTP helpers with the daemon's token."""

    def __init__(self, data_dir: Path, *args: str, env: dict[str, str] | None = None, config: Path | None = None):
        self.data_dir = data_dir
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        cmd = [sys.executable, "-m", "daisyd", "serve", "--data-dir", str(data_dir), "--port", str(self.port), *args]
        if config is not None:
            cmd += ["--config", str(config)]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env={**os.environ, **(env or {})}, cwd=REPO)
        self.token = ""

    def wait_ready(self, timeout: float = 30.0) -> Served:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"daisyd serve exited {self.proc.returncode}: {self.proc.stderr.read()}")  # type: ignore[union-attr]
            try:
                status, _ = self.request("GET", "/api/health")
                if status == 200:
                    self.token = (self.data_dir / "token").read_text().strip()
                    return self
            except (urllib.error.URLError, ConnectionError, OSError):
                pass
            time.sleep(0.2)
        raise TimeoutError("daisyd serve did not become healthy")

    def request(self, method: str, path: str, body: Any = None, token: str | None = None,
                raw: bytes | None = None) -> tuple[int, Any]:
        return json_request(self.url + path, method, body, token, raw)

    def call(self, method: str, path: str, body: Any = None) -> Any:
        """A request with the token that must succeed; returns the JSON body."""
        status, data = self.request(method, path, body, token=self.token)
        assert status < 300, f"{method} {path} -> {status} {data}"
        return data

    def terminate(self, timeout: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return int(self.proc.returncode)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def __enter__(self) -> Served:
        try:
            return self.wait_ready()
        except BaseException:
            # A daemon that never became healthy (a slow start on a loaded machine) is not left running.
            self.__exit__()
            raise

    def __exit__(self, *exc: object) -> None:
        self.terminate()
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()


def wait_for(predicate: Any, timeout: float, interval: float = 0.1) -> Any:
    """Poll ``predicate()`` until it returns something truthy; returns it, or raises TimeoutError."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise TimeoutError(f"condition not met within {timeout} s")


def wait_for_events(served: Any, kinds: set[str], timeout: float = 5.0) -> list[dict[str, Any]]:
    """The daemon's latest events (``GET /api/events``) once every one of ``kinds`` is among them: an event
    reaches the endpoint once the event log's writer has stored it, events of other threads in any order."""
    def present() -> list[dict[str, Any]] | None:
        events = served.call("GET", "/api/events?limit=200")
        return events if kinds <= {e["kind"] for e in events} else None

    return list(wait_for(present, timeout))
