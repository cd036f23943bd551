"""The real CLI, in subprocesses."""

import json
import subprocess
import sys


def _daisyd(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "daisyd", *args], capture_output=True, text=True, timeout=timeout)


def test_bench_sim_prints_only_json():
    out = _daisyd("bench", "sim", "--json", "--seconds", "1")
    assert out.returncode == 0, out.stderr
    figures = json.loads(out.stdout)  # the whole of stdout is one JSON object
    assert set(figures) == {"steps_per_s", "realtime_factor", "cpu_steps_per_s"}
    # Both figures are rounded from the same unrounded rate: they agree to the rounding.
    assert figures["steps_per_s"] > 0 and abs(figures["realtime_factor"] - figures["steps_per_s"] / 240) <= 0.011


def test_walk_reports_how_far_the_robot_went():
    out = _daisyd("walk", "--json", "--seconds", "5")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["distance_m"] > 1.0 and result["max_tilt_rad"] < 0.15


def test_bad_arguments_are_errors():
    out = _daisyd("walk", "--seconds", "nan")
    assert out.returncode == 2 and "must be positive" in out.stderr
    out = _daisyd("teleport")
    assert out.returncode == 2
