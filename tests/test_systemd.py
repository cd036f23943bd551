"""The systemd unit: linted by ``systemd-analyze verify`` (systemd does not run here), and its command
line is one ``daisyd`` accepts."""

from __future__ import annotations

import configparser
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from daisyd.cli import build_parser

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "daisyd.service"
INSTALLED = "/opt/daisyd/.venv/bin/daisyd"


def unit() -> configparser.RawConfigParser:
    parser = configparser.RawConfigParser(strict=False)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read_string(UNIT.read_text())
    return parser


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_analyze_verify_is_clean(tmp_path: Path) -> None:
    daisyd = shutil.which("daisyd") or str(Path(__file__).resolve().parents[1] / ".venv" / "bin" / "daisyd")
    # verify checks that ExecStart's binary exists: point it at this checkout's instead of the install path.
    copy = tmp_path / "daisyd.service"
    copy.write_text(UNIT.read_text().replace(INSTALLED, daisyd))
    r = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60)
    # Unknown keys only warn (exit 0), so stderr must be empty too.
    assert r.returncode == 0 and r.stderr.strip() == "", r.stderr


def test_unit_is_notify_with_watchdog_restart_user_and_hardening() -> None:
    s = unit()["Service"]
    assert s["Type"] == "notify" and s["NotifyAccess"] == "main"
    assert float(s["WatchdogSec"].rstrip("s")) > 0
    assert s["Restart"] == "on-failure"
    assert s["User"] == "daisyd" and s["Group"] == "daisyd"
    for key, value in (("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"), ("ProtectHome", "yes"),
                       ("PrivateTmp", "yes"), ("KillSignal", "SIGTERM")):
        assert s[key] == value, key
    assert "AF_CAN" in s["RestrictAddressFamilies"]
    assert "RestrictRealtime" not in s  # the loop's thread needs SCHED_FIFO (LimitRTPRIO)
    assert int(s["LimitRTPRIO"]) >= 10


def test_the_core_runs_real_time_and_the_daemon_at_normal_priority_with_a_larger_cpu_share() -> None:
    from daisyd.core.client import HEARTBEAT_PRIORITY
    from daisyd.daemon.config import DaemonConfig

    s = unit()["Service"]
    config = DaemonConfig()
    # The unit starts the daemon with its loop in the control core (the default), the core's threads
    # real time within the unit's limit, the daemon's heartbeat to the core below them (the rest of the
    # daemon at normal priority: tests/test_core.py).
    assert config.control_process and "--no-control-process" not in s["ExecStart"]
    assert 0 < HEARTBEAT_PRIORITY < config.realtime_priority <= int(s["LimitRTPRIO"])
    # The daemon itself is not made real time by the unit: no scheduling policy for the whole unit.
    assert "CPUSchedulingPolicy" not in s and "CPUSchedulingPriority" not in s
    assert int(s["CPUWeight"]) > 100  # more than a default service while both want the CPU


def test_a_crash_of_the_daemon_leaves_the_control_core_standing_the_robot() -> None:
    s = unit()["Service"]
    # Only the main process (the daemon) is signalled or killed: the core it started, in the same control
    # group, is not killed with it; the daemon's own SIGTERM handling stops the core on an orderly stop.
    assert s["KillMode"] == "process"
    assert s["NotifyAccess"] == "main"  # the watchdog's pings come from the daemon, which judges both


def test_exec_start_is_a_valid_daisyd_command_line() -> None:
    argv = shlex.split(unit()["Service"]["ExecStart"])
    assert argv[0] == INSTALLED
    args = build_parser().parse_args(argv[1:])
    assert args.command == "serve" and args.backend == "hardware" and args.data_dir == "/var/lib/daisyd"
