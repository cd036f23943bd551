"""``daisyd experiment pipeline`` on a tiny budget: the results' shape and files, two seeds side by side in
a local process pool, the same figures as Ray tasks, and a second run that resumes from the seeds'
durable state instead of training again."""

from __future__ import annotations

import contextlib
import io
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from daisyd.cli import main
from daisyd.learning.train import FORWARD_FORM
from daisyd.library import PrimitiveLibrary, list_versions
from daisyd.planner.experiment import TASKS
from daisyd.planner.pipeline import processor

REPO = Path(__file__).resolve().parent.parent
#: 1 iteration of 1 cycle (100 samples) per primitive, coarse models from 4 cycles, 2 short goal tasks.
TINY = ["--forward-iterations", "1", "--turn-iterations", "1", "--cycles-per-iteration", "1", "--eval-cycles", "1",
        "--coarse-cycles", "4", "--tasks", "goal_5_0,square", "--max-cycles", "3"]
EVAL_KEYS = {"speed_m_s", "lateral_drift_ratio", "heading_change_rad_per_cycle", "displacement_m_per_cycle",
             "max_tilt_rad", "falls", "cycles", "period_s", "lateral_m_per_cycle",
             "peak_speed_ratio", "held_speed_ratio"}
TARGETS = {"forward_speed", "forward_drift", "forward_tilt", "forward_no_falls", "turn_rate", "turn_on_the_spot",
           "joint_speeds", "goals_all_reached", "all"}


def pipeline(*args: str) -> tuple[dict[str, Any], float]:
    """The command in this process: its JSON and its wall time (s)."""
    out = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(out):
        assert main(["experiment", "pipeline", *args, "--json"]) == 0
    return json.loads(out.getvalue()), time.perf_counter() - t0


def figures(row: dict[str, Any]) -> tuple[Any, ...]:
    """What must not depend on how a seed was run."""
    return row["forward"], row["turn"], [{k: g[k] for k in ("goal", "reached", "final_distance_m", "cycles")}
                                         for g in row["goals"]], row["samples"]


@pytest.fixture(scope="module")
def local_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], float]:
    out = tmp_path_factory.mktemp("pipeline") / "out"
    result, wall = pipeline("--seeds", "0", "1", "--workers", "2", *TINY, "--out", str(out))
    return out, result, wall


@pytest.fixture
def ray_local():
    """Ray in its light local form (``local_mode`` is gone from Ray 2.60: ``ray.init`` refuses it)."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def test_pipeline_json_table_and_files(local_run: tuple[Path, dict[str, Any], float]) -> None:
    out, result, _ = local_run
    assert [r["seed"] for r in result["seeds"]] == [0, 1]
    for row in result["seeds"]:
        assert set(row["forward"]) == EVAL_KEYS and set(row["turn"]) == EVAL_KEYS
        assert row["forward"]["cycles"] == 1 and row["forward"]["period_s"] == 1.0
        assert [g["goal"] for g in row["goals"]] == ["goal_5_0", "square"]
        for g in row["goals"]:
            assert isinstance(g["reached"], bool) and g["final_distance_m"] >= 0 and 1 <= g["cycles"] <= 3
        assert not any(g["reached"] for g in row["goals"])  # 3 cycles cannot walk 5 m
        assert set(row["targets"]) == TARGETS and all(isinstance(v, bool) for v in row["targets"].values())
        assert row["targets"]["goals_all_reached"] is False and row["targets"]["all"] is False
        # 100 samples per training run, 4 cycles of 100 for the coarse models (plus whatever the
        # training's own selection plays): a total that adds up.
        parts = row["samples_by_part"]
        assert parts["coarse_models"] == 400 and parts["forward"] >= 100 and parts["turn"] >= 100
        assert row["samples"] == sum(parts.values()) and row["wall_s"] > 0
        # CPU time: this seed's process alone (its wall time on a core of its own), every stage counted.
        assert row["cpu_s"] > 0 and row["figures"]["cpu_s"] == row["cpu_s"]
        assert row["ran"] == ["forward", "turn", "fit", "goal:goal_5_0", "goal:square"]
        assert row["processor"] == {"forward": processor(), "turn": processor()}
        lib = out / f"seed{row['seed']}"
        assert (lib / "state.json").exists()
        for run in ("forward_sinusoid", "turn_sinusoid"):
            assert (lib / "runs" / f"{run}_seed{row['seed']}" / "samples.sqlite").exists()
        assert list_versions(lib) == [1, 2, 3] and row["library_version"] == 3
        library = PrimitiveLibrary.load(lib)
        assert {"forward", "turn_right", "turn_left", "stand", } <= set(library.names)
        assert "coarse_models" in library.sections
        # The turn learned from the seed's own forward run.
        assert library.provenance["turn_right"]["prior_samples"] > 0
        assert library.provenance["forward"]["seed"] == library.provenance["turn_right"]["seed"] == row["seed"]
    summary = result["summary"]
    assert summary["seeds_all_reached"] == 0 and summary["seeds_all_targets"] == 0
    assert set(summary["targets"]) == TARGETS - {"all"}
    assert summary["targets"]["goals_all_reached"]["per_seed"] == {"0": False, "1": False}
    speeds = [r["forward"]["speed_m_s"] for r in result["seeds"]]
    assert summary["worst"]["forward_speed_m_s"]["value"] == min(speeds)
    assert summary["median"]["forward_speed_m_s"] == pytest.approx(sum(speeds) / 2)
    assert summary["worst_seed"]["seed"] in (0, 1)
    saved = json.loads((out / "results.json").read_text())
    assert saved["seeds"] == result["seeds"] and saved["summary"] == result["summary"]
    table = (out / "results.md").read_text()
    assert "| seed | samples | wall (s) | CPU (s) |" in table and "coarse models adapting" in table and "\n| 0 | " in table and "\n| 1 | " in table and "| worst |" in table
    assert f"Trained on: {processor()}." in table


def test_ray_tasks_give_the_same_figures(local_run: tuple[Path, dict[str, Any], float], ray_local: Any,
                                         tmp_path: Path) -> None:
    _, local, _ = local_run
    on_ray, _ = pipeline("--seeds", "1", *TINY, "--out", str(tmp_path / "ray"), "--ray", "auto")
    assert figures(on_ray["seeds"][0]) == figures(local["seeds"][1])


def test_a_second_run_resumes_from_the_durable_state(local_run: tuple[Path, dict[str, Any], float]) -> None:
    out, first, first_wall = local_run
    db = out / "seed0" / "runs" / "forward_sinusoid_seed0" / "samples.sqlite"
    size = db.stat().st_size
    again, wall = pipeline("--seeds", "0", "1", "--workers", "2", *TINY, "--out", str(out))
    assert [r["ran"] for r in again["seeds"]] == [[], []]  # nothing trained, fitted or walked again
    assert [figures(r) for r in again["seeds"]] == [figures(r) for r in first["seeds"]]
    assert [r["wall_s"] for r in again["seeds"]] == [r["wall_s"] for r in first["seeds"]]
    assert list_versions(out / "seed0") == [1, 2, 3] and db.stat().st_size == size
    assert wall < first_wall

    # A worker that died after training: the seed fits and walks again, and gets the same figures.
    state_path = out / "seed0" / "state.json"
    state = json.loads(state_path.read_text())
    state["stages"] = {k: v for k, v in state["stages"].items() if k in ("forward", "turn")}
    state_path.write_text(json.dumps(state))
    redone, _ = pipeline("--seeds", "0", *TINY, "--out", str(out))
    assert redone["seeds"][0]["ran"] == ["fit", "goal:goal_5_0", "goal:square"]
    assert figures(redone["seeds"][0]) == figures(first["seeds"][0])
    assert list_versions(out / "seed0") == [1, 2, 3, 4]


def test_a_seed_killed_midway_resumes(local_run: tuple[Path, dict[str, Any], float], tmp_path: Path) -> None:
    _, first, _ = local_run
    out = tmp_path / "out"
    state = out / "seed0" / "state.json"
    cmd = [sys.executable, "-m", "daisyd", "experiment", "pipeline", "--seeds", "0", *TINY, "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if state.exists() and "forward" in json.loads(state.read_text())["stages"]:
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the pipeline ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert set(json.loads(state.read_text())["stages"]) <= {"forward", "turn"}
    resumed, _ = pipeline("--seeds", "0", *TINY, "--out", str(out))
    row = resumed["seeds"][0]
    assert "forward" not in row["ran"] and row["ran"][-2:] == ["goal:goal_5_0", "goal:square"]
    assert row["forward"] == first["seeds"][0]["forward"]


@pytest.mark.parametrize("args, message", [
    (["--seeds", "0", "0"], "seeds repeat"),
    (["--seeds", "0", "--tasks", "nowhere"], "unknown or repeated tasks"),
    (["--seeds", "0", "--ray", "not an address"], "is not auto, local, HOST:PORT"),
    (["--seeds", "0", "--ray", "127.0.0.1:1"], "no Ray cluster answers at 127.0.0.1:1"),
    (["--seeds", "0", "--ray", "auto", "--workers", "2"], "--workers is for local processes"),
])
def test_bad_input_is_refused_before_anything_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                   args: list[str], message: str) -> None:
    assert main(["experiment", "pipeline", *args, "--out", str(tmp_path / "out")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("args", [["--seeds", "--controller", "sinusoid"], ["--seeds", "0", "--controller", "rnn"],
                                  ["--seeds", "-1"], ["--seeds", "0", "--forward-form", "fast"]])
def test_bad_arguments_are_usage_errors(tmp_path: Path, args: list[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["experiment", "pipeline", *args, "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2


def test_every_paper_task_is_the_default() -> None:
    from daisyd.planner.pipeline import PipelineConfig

    assert PipelineConfig(seeds=(0,)).tasks == tuple(TASKS) and len(TASKS) == 7


def test_the_forward_form_reaches_the_forward_run_and_is_part_of_its_key() -> None:
    from daisyd.planner.pipeline import PipelineConfig

    mixed = PipelineConfig(seeds=(0,), forward_form="mixed").training_config("forward", 0)
    default = PipelineConfig(seeds=(0,)).training_config("forward", 0)
    drift = PipelineConfig(seeds=(0,), forward_form="drift").training_config("forward", 0)
    assert mixed.rewards.forward_form == "mixed" and drift.rewards.forward_form == "drift"
    assert default.rewards.forward_form == FORWARD_FORM["sinusoid"] == "mixed"  # the controller's own
    assert PipelineConfig(seeds=(0,), controller="nn").training_config("forward", 0).rewards.forward_form == "drift"
    assert mixed.to_json() != drift.to_json()  # a resumed pipeline trains again under another form
    with pytest.raises(ValueError, match="unknown forward reward form"):
        PipelineConfig(seeds=(0,), forward_form="fast")
    with pytest.raises(ValueError, match="for the sinusoid controller only"):
        PipelineConfig(seeds=(0,), controller="nn", turn_from_forward=True)
    gait = tuple(float(v) for v in range(54))
    turn = PipelineConfig(seeds=(0,), turn_from_forward=True).training_config("turn", 0, (), gait)
    assert turn.init_gait == gait and turn.candidates == turn.init_candidates + 1
