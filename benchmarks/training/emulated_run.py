"""A training run on the emulated robot through the daemon's API, unattended after the first continue.

Issue 17's target: "On the emulated robot: a ``POST /api/train`` run of 5 iterations in a 3 m x 3 m area
finishes unattended after the first operator continue, with 0 samples lost and no motor over its
temperature limit."

Starts ``daisyd serve --backend hardware`` on a copy of ``daisyd/drivers/configs/emulated.toml`` (the
MIT-mode CAN motors on python-can virtual buses with PyBullet behind them, the tracker as a UDP stream, the
motors heating with their torque) in a temporary data directory, with an ``[area]`` of ``--area`` m square
around the start, a free HTTP port and a free tracker port, and the loop in the control core's process
(``--control-process``) unless ``--in-process``. Then, with the daemon's bearer token: enables the robot,
starts a forward training run (``POST /api/train``), answers the first operator wait with
``POST /api/train/continue`` (every later wait is counted, and answered too so that the run can end:
the target is none), polls ``GET /api/train`` until the run ends, and prints JSON:

* ``iterations_done`` of ``iterations``; ``status`` of the run;
* ``samples``: the run's own count (``progress.samples``) against the rows of its ``samples.sqlite``, per
  purpose (train, validate, reset); ``samples_lost`` = counted - stored (train + validate) and the
  complete cycles of train / validate purpose that do not hold their 100 samples;
* ``operator_calls`` (the run's own count), ``operator_waits_after_first`` (waits seen after the first
  continue) and their reasons;
* ``motors``: the peak temperature of each motor and the hottest one, against ``pause_above_c``;
  the run's cooling pauses and seconds;
* ``resets``: reset cycles stored, their played time (s), and the wall time the run said it was walking
  back (``waiting_for`` starting with "reset");
* ``loop``: ``GET /api/loop`` at the end (ticks, the worst period error, stalls, healthy) and every
  ``loop_fault`` / ``core_held`` event;
* ``wall_s``.

Run from the repository root:

    .venv/bin/python benchmarks/training/emulated_run.py --json-out benchmarks/training/results/emulated_run.json
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from daisyd.bench._http import json_request  # noqa: E402
from daisyd.learning.storage import FALL_HEIGHT_FRACTION, blob_to_state  # noqa: E402
from daisyd.robot import stand_height  # noqa: E402

EMULATED = REPO / "daisyd" / "drivers" / "configs" / "emulated.toml"


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Daemon:
    def __init__(self, data_dir: Path, config: Path, control_process: bool, log: Path):
        self.data_dir = data_dir
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        cmd = [sys.executable, "-m", "daisyd", "serve", "--backend", "hardware", "--config", str(config),
               "--data-dir", str(data_dir), "--port", str(self.port)]
        if control_process:
            cmd.append("--control-process")
        self.log = log.open("w")
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT, cwd=REPO)
        self.token = ""

    def wait_ready(self, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"daisyd serve exited {self.proc.returncode}")
            try:
                status, body = self.request("GET", "/api/health")
                if status == 200 and body.get("healthy"):
                    self.token = (self.data_dir / "token").read_text().strip()
                    return
            except (urllib.error.URLError, ConnectionError, OSError, ValueError):
                pass
            time.sleep(0.3)
        raise TimeoutError("daisyd serve did not become healthy")

    def request(self, method: str, path: str, body: Any = None) -> tuple[int, Any]:
        return json_request(self.base + path, method, body, self.token, timeout=30, text_errors=True)

    def call(self, method: str, path: str, body: Any = None) -> Any:
        status, data = self.request(method, path, body)
        if status >= 300:
            raise RuntimeError(f"{method} {path} -> {status} {data}")
        return data

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return int(self.proc.returncode)


def make_config(path: Path, half: float, control_process: bool) -> None:
    text = re.sub(r"(?m)^port = \d+", f"port = {free_port(socket.SOCK_DGRAM)}", EMULATED.read_text())
    head = (f"[daemon]\nbackend = \"hardware\"\ncamera_hz = 0\ncontrol_process = {'true' if control_process else 'false'}\n\n"
            f"[area]\nx_min = {-half}\nx_max = {half}\ny_min = {-half}\ny_max = {half}\n\n")
    path.write_text(head + text)


def stored_samples(run_dir: Path) -> dict[str, Any]:
    con = sqlite3.connect(f"file:{run_dir / 'samples.sqlite'}?mode=ro", uri=True)
    try:
        per = {p: int(n) for p, n in con.execute(
            "SELECT c.purpose, COUNT(*) FROM samples s JOIN cycles c ON c.id = s.cycle GROUP BY c.purpose")}
        cycles = {p: int(n) for p, n in con.execute("SELECT purpose, COUNT(*) FROM cycles GROUP BY purpose")}
        complete = {p: int(n) for p, n in con.execute(
            "SELECT purpose, COUNT(*) FROM cycles WHERE complete = 1 GROUP BY purpose")}
        short = int(con.execute(
            "SELECT COUNT(*) FROM cycles c WHERE complete = 1 AND purpose != 'reset' AND "
            "(SELECT COUNT(*) FROM samples s WHERE s.cycle = c.id) != 100").fetchone()[0])
        reset_s = float(con.execute(
            "SELECT COALESCE(SUM(period_s), 0) FROM cycles WHERE purpose = 'reset' AND complete = 1").fetchone()[0])
        incomplete_reset = int(con.execute(
            "SELECT COUNT(*) FROM cycles WHERE purpose = 'reset' AND complete = 0").fetchone()[0])
        iterations = int(con.execute("SELECT COUNT(*) FROM iterations").fetchone()[0])
        fell = {p: int(n) for p, n in con.execute("SELECT purpose, COUNT(*) FROM cycles WHERE fell = 1 GROUP BY purpose")}
        # Cycles of training or validation that began with the body down (below a fall's height: lying on its belly).
        low = FALL_HEIGHT_FRACTION * stand_height()
        started_down = sum(1 for (b,) in con.execute("SELECT start FROM cycles WHERE purpose != 'reset'")
                           if blob_to_state(b).pose.z < low)
    finally:
        con.close()
    return {"rows_per_purpose": per, "cycles_per_purpose": cycles, "complete_cycles_per_purpose": complete,
            "complete_cycles_not_100": short, "reset_played_s": round(reset_s, 2),
            "incomplete_reset_cycles": incomplete_reset, "iterations_rows": iterations,
            "cycles_fell_per_purpose": fell, "train_validate_cycles_started_down": started_down}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--updates", type=int, default=None, help="updates_per_iteration (default: the daemon's)")
    ap.add_argument("--area", type=float, default=3.0, help="side of the square area around the start (m)")
    ap.add_argument("--in-process", action="store_true", help="the loop on a thread of the daemon (no control core)")
    ap.add_argument("--timeout", type=float, default=3600.0, help="give up after this long (s)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary data directory")
    ap.add_argument("--json-out", type=Path, default=None)
    args = ap.parse_args()

    t0 = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="daisyd-emulated-run-"))
    config = tmp / "emulated.toml"
    control_process = not args.in_process
    make_config(config, args.area / 2.0, control_process)
    data_dir = tmp / "data"
    data_dir.mkdir()
    d = Daemon(data_dir, config, control_process, tmp / "daemon.log")
    result: dict[str, Any] = {"command": " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
                              "config": {"area_m": [-args.area / 2, -args.area / 2, args.area / 2, args.area / 2],
                                         "control_process": control_process},
                              "machine": {"cores": os.cpu_count(), "load_at_start": os.getloadavg()}}
    waits: list[dict[str, Any]] = []
    reset_wall = 0.0
    try:
        d.wait_ready()
        result["startup_s"] = round(time.monotonic() - t0, 1)
        d.call("POST", "/api/enable")
        body: dict[str, Any] = {"primitive": "forward", "iterations": args.iterations}
        if args.updates is not None:
            body["updates_per_iteration"] = args.updates
        run = d.call("POST", "/api/train", body)
        run_id = run["run_id"]
        result["request"] = body
        result["params"] = run.get("params")
        t_train = time.monotonic()
        answered = False
        last_wait = ""
        last_poll = time.monotonic()
        state: dict[str, Any] = {}
        while True:
            state = d.call("GET", "/api/train")
            now = time.monotonic()
            p = state.get("progress") or {}
            w = p.get("waiting_for") or ""
            if last_wait.startswith("reset"):
                reset_wall += now - last_poll
            last_poll = now
            if w.startswith("operator") and not last_wait.startswith("operator"):
                waits.append({"at_s": round(now - t_train, 1), "samples": p.get("samples"), "reason": w,
                              "after_first_continue": answered})
                status, reply = d.request("POST", "/api/train/continue")
                waits[-1]["continue_status"] = status
                answered = True
                w = ""  # answered: a new wait is a new one
            last_wait = w
            if not state.get("active", True):
                break
            if now - t0 > args.timeout:
                d.request("POST", "/api/train/stop")
                result["timed_out"] = True
                time.sleep(3)
                break
            time.sleep(0.5)
        result["train_wall_s"] = round(time.monotonic() - t_train, 1)
        final = d.call("GET", f"/api/runs/{run_id}")
        p = final.get("progress") or {}
        result["status"] = final.get("status")
        result["error"] = final.get("error")
        result["iterations"] = args.iterations
        result["iterations_done"] = p.get("iteration")
        run_dir = Path(final["run_dir"])
        stored = stored_samples(run_dir)
        rows = stored["rows_per_purpose"]
        counted = int(p.get("samples") or 0)
        kept = rows.get("train", 0) + rows.get("validate", 0)
        result["samples"] = {"counted": counted, "stored_train_validate": kept, "samples_lost": counted - kept,
                             **stored}
        result["operator"] = {"operator_calls": p.get("operator_calls"), "waits": waits,
                              "operator_waits_after_first": sum(1 for w in waits if w["after_first_continue"])}
        motors = p.get("motors") or {}
        peaks = motors.get("peak_c") or []
        joints = motors.get("joints") or []
        hottest = max(range(len(peaks)), key=lambda i: peaks[i] if peaks[i] is not None else -1e9) if peaks else None
        care_file = run_dir / "motor_care.json"
        result["motors"] = {"pause_above_c": motors.get("pause_above_c"), "resume_below_c": motors.get("resume_below_c"),
                            "peak_c": dict(zip(joints, peaks, strict=False)),
                            "hottest": {"joint": joints[hottest], "peak_c": peaks[hottest]} if hottest is not None else None,
                            "over_limit": [j for j, t in zip(joints, peaks, strict=False)
                                           if t is not None and motors.get("pause_above_c") is not None
                                           and t > motors["pause_above_c"]],
                            "work_j_total": round(sum(motors.get("work_j") or []), 1),
                            "cooling": p.get("cooling"),
                            "motor_care_json": json.loads(care_file.read_text()) if care_file.exists() else None}
        result["resets"] = {"reset_cycles": stored["cycles_per_purpose"].get("reset", 0),
                            "reset_played_s": stored["reset_played_s"], "waiting_reset_wall_s": round(reset_wall, 1)}
        loop = d.call("GET", "/api/loop")
        events = d.call("GET", "/api/events?limit=1000")
        bad = [{"kind": e["kind"], "message": e["message"]} for e in events
               if e["kind"] in ("loop_fault", "core_held", "train_waiting") or e["kind"].startswith("hardware_")]
        counts, bin_ms = loop.get("counts") or [], float(loop.get("bin_ms") or 0.05)
        over = {f"ticks_over_{ms}_ms": int(sum(n for i, n in enumerate(counts) if i * bin_ms >= ms)) for ms in (1, 2, 5)}
        missed = 0
        for e in events:
            if e["kind"] == "hardware_reply_missed":
                more = re.search(r"and (\d+) more since the last report", e["message"])
                missed += 1 + (int(more.group(1)) if more else 0)
        result["loop"] = {"ticks": loop.get("ticks"), "rate_hz": loop.get("rate_hz"), **over,
                          "reply_missed_exchanges": missed,
                          "max_period_error_ms": loop.get("max_period_error_ms"), "healthy": loop.get("healthy"),
                          "scheduling": loop.get("scheduling"), "stalls_kept": len(loop.get("stalls") or []),  # the last 100 over 2 ms

                          "stalls_worst_ms": max((s.get("error_ms", 0) for s in loop.get("stalls") or []), default=0.0),
                          "p99_ms": loop.get("p99_error_ms"), "p50_ms": loop.get("p50_error_ms"),
                          "fault_events": [e for e in bad if e["kind"] != "hardware_reply_missed"],
                          "loop_faults": sum(1 for e in bad if e["kind"] == "loop_fault")}
        result["event_kinds"] = sorted({e["kind"] for e in events})
        m = result["motors"]
        result["target"] = {
            "iterations_done": result["iterations_done"] == args.iterations and result["status"] == "done",
            "unattended_after_first_continue": result["operator"]["operator_waits_after_first"] == 0,
            "samples_lost_0": result["samples"]["samples_lost"] == 0 and stored["complete_cycles_not_100"] == 0,
            "no_motor_over_limit": not m["over_limit"]}
        result["target"]["met"] = all(result["target"].values())
    finally:
        rc = d.stop()
        result["daemon_exit"] = rc
        result["wall_s"] = round(time.monotonic() - t0, 1)
        log = (tmp / "daemon.log").read_text(errors="replace") if (tmp / "daemon.log").exists() else ""
        result["daemon_log_tail"] = log.splitlines()[-15:]
        result["data_dir"] = str(tmp) if args.keep else None
        text = json.dumps(result, indent=1)
        if args.json_out is not None:
            args.json_out.parent.mkdir(parents=True, exist_ok=True)
            args.json_out.write_text(text + "\n")
        print(text)
        if not args.keep:
            import shutil
            shutil.rmtree(tmp, ignore_errors=True)
    return 0 if result.get("target", {}).get("met") else 1


if __name__ == "__main__":
    sys.exit(main())
