"""The daemon's REST API, in process (FastAPI's TestClient runs the real lifespan: the loop thread on the
simulated Daisy, the SQLite file, the token file)."""

from __future__ import annotations

import json
import math
import os
import pty
import select
import shutil
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import jsonschema
import pytest
from fastapi.testclient import TestClient
from test_daemon_support import REPO, Served, free_port, gait_library, in_process_daemon, wait_for

from daisyd.daemon.app import create_app
from daisyd.daemon.auth import ensure_token
from daisyd.daemon.config import load_config
from daisyd.daemon.service import Daemon


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("daemon-api")
    gait_library(d / "library")
    return d


@pytest.fixture(scope="module")
def client(data_dir: Path) -> Iterator[TestClient]:
    # The loop on a thread of this process; test_core_daemon runs these tests again on the control core.
    with in_process_daemon(data_dir) as (_, c):
        yield c


@pytest.fixture(autouse=True)
def idle(client: TestClient) -> Iterator[None]:
    """Every test starts and ends with no run, the e-stop released and the robot disabled."""
    yield
    daemon: Daemon = client.app.state.daemon  # type: ignore[attr-defined]
    daemon.jobs.stop("test over")
    daemon.runner.reset_estop()
    daemon.runner.disable()


def no_token(client: TestClient, method: str, path: str, **kw: object) -> int:
    return client.request(method, path, headers={"Authorization": ""}, **kw).status_code  # type: ignore[arg-type]


def test_token_file_is_private_and_stable(data_dir: Path, client: TestClient) -> None:
    path = data_dir / "token"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    token = path.read_text().strip()
    assert len(token) >= 32
    assert ensure_token(path) == token  # a restart reads the same token back
    path.chmod(0o644)
    assert ensure_token(path) == token and stat.S_IMODE(path.stat().st_mode) == 0o600


def test_health_status_and_openapi(client: TestClient) -> None:
    h = client.get("/api/health")
    assert h.status_code == 200 and h.json()["healthy"]
    s = client.get("/api/status").json()
    assert s["backend"] == "sim" and s["loop"]["rate_hz"] == 240.0 and s["loop"]["ticks"] > 0
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    for p in ("/api/enable", "/api/estop", "/api/goals", "/api/fit", "/api/train", "/api/library", "/api/state"):
        assert p in paths
    state = client.get("/api/state").json()
    assert len(state["q"]) == 18 and state["pose_valid"] and abs(state["pose"]["z"] - 0.2) < 0.1


def test_commands_need_the_token(client: TestClient) -> None:
    for path in ("/api/enable", "/api/disable", "/api/estop/reset", "/api/runs/stop", "/api/goals/cancel"):
        assert no_token(client, "POST", path) == 401, path
    assert no_token(client, "POST", "/api/goals", json={"x": 1.0, "y": 0.0}) == 401
    assert no_token(client, "POST", "/api/fit", json={}) == 401
    assert no_token(client, "POST", "/api/play", json={"primitive": "forward"}) == 401
    bad = client.post("/api/enable", headers={"Authorization": "Bearer not-the-token"})
    assert bad.status_code == 401 and "token" in bad.json()["detail"]
    assert not client.get("/api/status").json()["enabled"]


def test_estop_always_accepted_and_latches(client: TestClient) -> None:
    assert client.post("/api/enable").json()["enabled"]
    r = client.post("/api/estop", headers={"Authorization": ""})
    assert r.status_code == 200 and r.json() == {"estop": True, "enabled": False}
    again = client.post("/api/enable")
    assert again.status_code == 409 and "e-stop" in again.json()["detail"]
    assert no_token(client, "POST", "/api/estop/reset") == 401
    assert client.post("/api/estop/reset").json() == {"estop": False, "enabled": False}
    assert client.post("/api/enable").json()["enabled"]


def test_validation_errors_are_4xx_with_a_message(client: TestClient) -> None:
    client.post("/api/enable")
    nan = client.post("/api/goals", content=b'{"x": NaN, "y": 0.0}', headers={"Content-Type": "application/json"})
    assert nan.status_code == 422 and "finite" in str(nan.json()["detail"])
    far = client.post("/api/goals", json={"x": 50.0, "y": 0.0})
    assert far.status_code == 422 and "outside the configured area" in far.json()["detail"]
    assert client.post("/api/goals", json={"x": 1.0}).status_code == 422
    assert client.post("/api/goals", json={"x": 1.0, "y": 1.0, "waypoints": [[1, 1]]}).status_code == 422
    assert client.post("/api/goals", json={"waypoints": [[1.0, 2.0, 3.0]]}).status_code == 422
    assert client.post("/api/goals", json={"x": 1.0, "y": 1.0, "tolerance_m": -1}).status_code == 422
    unknown = client.post("/api/play", json={"primitive": "moonwalk"})
    assert unknown.status_code == 422 and "moonwalk" in unknown.json()["detail"]
    weights = client.post("/api/train", json={"primitive": "forward", "reward_weights":
                                              {"w1": [-1, 5], "w2": [0.1, 0.1, 0.1], "w3": [0.01]}})
    assert weights.status_code == 422 and "w1" in str(weights.json()["detail"])
    assert client.post("/api/train", json={"primitive": "backflip"}).status_code == 422
    assert client.post("/api/train", json={"primitive": "forward", "init_candidates": 0}).status_code == 422
    bad_sym = client.post("/api/train", json={"primitive": "forward", "symmetry": "diagonal"})
    assert bad_sym.status_code == 422 and "symmetry" in str(bad_sym.json()["detail"])
    inf = client.post("/api/play", content=b'{"primitive": "forward", "period_s": Infinity}',
                      headers={"Content-Type": "application/json"})
    assert inf.status_code == 422
    assert client.post("/api/fit", json={"cycles": 0}).status_code == 422
    assert client.get("/api/library/999").status_code == 404
    assert client.get("/api/runs/999").status_code == 404


def test_moving_commands_need_an_enabled_robot(client: TestClient) -> None:
    r = client.post("/api/goals", json={"x": 1.0, "y": 0.0})
    assert r.status_code == 409 and "enable" in r.json()["detail"]
    assert client.post("/api/play", json={"primitive": "forward"}).status_code == 409


def test_play_moves_the_robot_and_conflicts_get_409(client: TestClient) -> None:
    client.post("/api/enable")
    start = client.get("/api/state").json()["pose"]
    run = client.post("/api/play", json={"primitive": "forward", "cycles": 2})
    assert run.status_code == 201, run.text
    conflict = client.post("/api/goals", json={"x": 2.0, "y": 0.0})
    assert conflict.status_code == 409 and "in progress" in conflict.json()["detail"]
    assert client.post("/api/fit", json={"cycles": 4}).status_code == 409
    assert client.post("/api/train/stop").status_code == 409  # the run in progress is no training run
    run_id = run.json()["run_id"]
    done = wait_for(lambda: client.get(f"/api/runs/{run_id}").json()["status"] == "done", timeout=15.0)
    assert done
    end = client.get("/api/state").json()["pose"]
    # The tripod gait walks ~0.4 m per 1 s cycle.
    assert math.hypot(end["x"] - start["x"], end["y"] - start["y"]) > 0.3
    progress = client.get(f"/api/runs/{run_id}").json()["progress"]
    assert progress["cycles"] == 2 and progress["displacement"]["dx_m"] > 0.3
    kinds = [e["kind"] for e in client.get("/api/events").json()]
    assert "run_started" in kinds and "run_ended" in kinds


def test_goal_is_planned_and_cancelled(client: TestClient) -> None:
    client.post("/api/enable")
    r = client.post("/api/goals", json={"waypoints": [[3.0, 2.0], [3.0, -2.0]]})
    assert r.status_code == 201, r.text
    plan = wait_for(lambda: client.get("/api/plan").json() if client.get("/api/plan").json()["sequence"] else None,
                    timeout=5.0)
    assert len(plan["sequence"]) == 3 and len(plan["predicted"]) == 4
    assert plan["waypoints"] == [[3.0, 2.0], [3.0, -2.0]]
    cancel = client.post("/api/goals/cancel")
    assert cancel.status_code == 200
    goals = client.get("/api/goals").json()
    assert goals[0]["status"] == "stopped" and goals[0]["waypoints"] == [[3.0, 2.0], [3.0, -2.0]]
    assert client.post("/api/goals/cancel").status_code == 409
    # The robot stands (holds its joints) once the goal is cancelled.
    time.sleep(0.2)
    assert client.get("/api/state").json()["primitive"] in ("hold", "idle")


def test_a_horizon_6_goal_is_planned_off_the_loops_thread(client: TestClient,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    import threading

    from daisyd.planner import mpc

    threads: set[str] = set()
    plan = mpc.CoarsePlanner.plan

    def spy(self: mpc.CoarsePlanner, *a: object, **kw: object) -> mpc.Plan:
        threads.add(threading.current_thread().name)
        return plan(self, *a, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(mpc.CoarsePlanner, "plan", spy)
    client.post("/api/enable")
    r = client.post("/api/goals", json={"x": 4.0, "y": -3.0, "horizon": 6})
    assert r.status_code == 201, r.text
    plan6 = wait_for(lambda: p if len((p := client.get("/api/plan").json())["sequence"]) == 6 else None, timeout=5.0)
    assert len(plan6["predicted"]) == 7
    wait_for(lambda: client.get("/api/plan").json()["cycles"] >= 2 or None, timeout=10.0)
    assert client.get("/api/health").status_code == 200
    assert threads and all(name.startswith("daisyd-plan") for name in threads), threads
    client.post("/api/goals/cancel")
    # Past what one search may afford: refused when asked, before anything moves.
    bad = client.post("/api/goals", json={"x": 4.0, "y": -3.0, "horizon": 9})
    assert bad.status_code == 422


def test_ids_and_cursors_past_what_the_database_holds_are_refused_not_server_errors(client: TestClient) -> None:
    huge = 12490043773507522560  # past 2**63
    assert client.get(f"/api/events?after_id={huge}").status_code == 422
    assert client.get(f"/api/runs/{huge}").status_code == 422
    assert client.post(f"/api/runs/{huge}/resume").status_code == 422
    assert client.get(f"/api/library/{huge}").status_code == 422
    assert client.get("/api/runs/0").status_code == 422
    assert client.get(f"/api/runs/{2 ** 63 - 1}").status_code == 404  # the largest id: there is no such run
    assert client.post("/api/train", json={"primitive": "forward", "seed": 2 ** 40}).status_code == 422


def test_library_versions(client: TestClient) -> None:
    lib = client.get("/api/library").json()
    assert lib["current"] == 1 and lib["versions"][0]["primitives"] == ["forward", "turn_right", "stand", "turn_left"]
    one = client.get("/api/library/1").json()
    assert one["primitives"]["forward"]["kind"] == "sinusoid"
    models = client.get("/api/models").json()
    assert models["models"]["forward"]["mean"][0] > 0.2


def test_first_start_copies_the_shipped_library_and_fits_its_coarse_models(tmp_path: Path) -> None:
    from daisyd.daemon.service import DEFAULT_LIBRARY, ensure_library, fit_first_models
    from daisyd.library import PrimitiveLibrary, list_versions

    if not list_versions(DEFAULT_LIBRARY):
        pytest.skip("no default library is shipped")
    config = load_config(None, data_dir=str(tmp_path), camera_hz=0.0, allowed_hosts=["testserver"])
    assert ensure_library(config.library_dir) == "default"
    shipped = PrimitiveLibrary.load(DEFAULT_LIBRARY)
    assert PrimitiveLibrary.load(config.library_dir).names == shipped.names
    note = fit_first_models(config, cycles=8)
    lib = PrimitiveLibrary.load(config.library_dir)
    if "coarse_models" in shipped.sections:
        assert note == ""
    else:
        assert "fitted" in note and lib.version == shipped.version + 1  # type: ignore[operator]
    assert set(lib.sections["coarse_models"]["models"]) == set(shipped.names)
    assert ensure_library(config.library_dir) == "existing"  # a restart keeps what it has


def test_sim_reset_puts_the_robot_where_asked(client: TestClient) -> None:
    r = client.post("/api/sim/reset", json={"x": 1.0, "y": -2.0, "yaw": 0.5})
    assert r.status_code == 200 and not r.json()["enabled"]
    time.sleep(0.1)
    pose = client.get("/api/state").json()["pose"]
    assert pose["x"] == pytest.approx(1.0, abs=0.05) and pose["y"] == pytest.approx(-2.0, abs=0.05)
    assert pose["yaw"] == pytest.approx(0.5, abs=0.05)
    assert client.post("/api/sim/reset", json={"x": 99.0, "y": 0.0}).status_code == 422
    client.post("/api/enable")
    client.post("/api/play", json={"primitive": "forward", "cycles": 3})
    busy = client.post("/api/sim/reset", json={})
    assert busy.status_code == 409 and "in progress" in busy.json()["detail"]
    client.post("/api/runs/stop")
    assert client.post("/api/sim/reset", json={}).status_code == 200


@pytest.fixture(scope="module")
def wrong_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """A daemon whose coarse models were fitted on its primitives but say forward walks backwards."""
    from daisyd.library import PrimitiveLibrary
    from daisyd.planner.coarse import SECTION

    d = tmp_path_factory.mktemp("daemon-wrong-models")
    gait_library(d / "library")
    lib = PrimitiveLibrary.load(d / "library")
    models = lib.sections[SECTION]["models"]
    models["forward"]["mean"] = [-v for v in models["forward"]["mean"]]
    for entry in models["forward"]["after"].values():
        entry["mean"] = [-v for v in entry["mean"]]
    lib.save(d / "library")
    with in_process_daemon(d) as (_, c):
        yield c


def test_goal_on_wrong_models_ends_diverging_with_the_reason(wrong_client: TestClient) -> None:
    c = wrong_client
    assert c.get("/api/models").json()["stale"] is None  # fitted on these primitives: accepted
    c.post("/api/enable")
    # The goal is behind: the models say forward gets there, the robot walks away from it.
    r = c.post("/api/goals", json={"x": -3.0, "y": 0.0, "max_cycles": 40})
    assert r.status_code == 201, r.text
    run_id = r.json()["run_id"]
    run = wait_for(lambda: (lambda j: j if j["status"] == "done" else None)(c.get(f"/api/runs/{run_id}").json()),
                   timeout=30.0)
    progress = run["progress"]
    assert progress["state"] == "diverging" and progress["cycles"] <= 8, progress
    assert "the coarse models do not match the robot" in progress["reason"]
    plan = c.get("/api/plan").json()
    assert plan["state"] == "diverging" and plan["reason"] == progress["reason"]
    event = wait_for(lambda: [e for e in c.get("/api/events").json() if e["kind"] == "goal_diverging"], timeout=5.0)[0]
    assert event["level"] == "warning" and progress["reason"] in event["message"]
    assert event["data"]["reason"] == progress["reason"] and event["data"]["state"] == "diverging"
    goal = c.get("/api/goals").json()[0]
    assert goal["status"] == "done" and goal["reached"] is False


def test_goal_on_stale_or_unfingerprinted_models_is_refused(wrong_client: TestClient) -> None:
    from daisyd.gaits import tripod_forward
    from daisyd.planner.coarse import SECTION

    c = wrong_client
    daemon: Daemon = c.app.state.daemon  # type: ignore[attr-defined]
    c.post("/api/enable")
    goals = len(c.get("/api/goals").json())
    lib = daemon.library.current()
    lib.primitives["forward"] = tripod_forward(stride=0.15)  # trained anew; the old models copied beside it
    version = daemon.library.save(lib)
    refused = c.post("/api/goals", json={"x": 1.0, "y": 0.0})
    assert refused.status_code == 409
    detail = refused.json()["detail"]
    assert f"'forward' of library version {version} has changed" in detail and "daisyd fit" in detail, detail
    assert "POST /api/fit" in detail and "forward" in c.get("/api/models").json()["stale"]
    lib.sections[SECTION] = {k: v for k, v in lib.sections[SECTION].items() if k != "fitted_on"}
    daemon.library.save(lib)
    refused = c.post("/api/goals", json={"x": 1.0, "y": 0.0})
    assert refused.status_code == 409 and "predate" in refused.json()["detail"]
    assert len(c.get("/api/goals").json()) == goals  # nothing was started


def test_other_host_names_and_cross_site_commands_are_refused(client: TestClient) -> None:
    # A DNS-rebinding page reaches the daemon under its own name: refused, nothing is read.
    assert client.get("/api/state", headers={"Host": "attacker.example"}).status_code == 421
    assert client.get("/api/state", headers={"Host": "127.0.0.1:8080"}).status_code == 200
    assert client.get("/api/state", headers={"Host": "[::1]:8080"}).status_code == 200
    assert client.get("/api/state", headers={"Host": "localhost:8080"}).status_code == 200
    # A page of another site may not post, not even the e-stop; the daemon's own page may.
    other = client.post("/api/estop", headers={"Origin": "http://attacker.example"})
    assert other.status_code == 403 and not client.get("/api/status").json()["estop"]
    assert client.post("/api/estop", headers={"Origin": "null"}).status_code == 403
    own = client.post("/api/estop", headers={"Origin": "http://testserver"})
    assert own.status_code == 200 and client.get("/api/status").json()["estop"]
    # Reading from another page's script is a GET: allowed by Origin (the browser's CORS keeps the
    # response from that page, as the daemon sends no CORS headers).
    assert client.get("/api/health", headers={"Origin": "http://attacker.example"}).status_code == 200
    assert "access-control-allow-origin" not in client.get("/api/health").headers


#: The routes whose success is a file, not JSON, with its media type.
BINARY_ROUTES = {"/api/camera.jpg": "image/jpeg", "/api/runs/{run_id}/recording": "application/x-mcap"}


def test_the_spec_declares_every_answer_with_its_body(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    assert set(BINARY_ROUTES) <= set(spec["paths"])
    for path, item in spec["paths"].items():
        for method, op in item.items():
            responses = op["responses"]
            ok = next(code for code in responses if code.startswith("2"))
            if path in BINARY_ROUTES:
                # A file: its media type alone, as bytes (a generated client reads them as a file).
                binary = {"schema": {"type": "string", "format": "binary"}}
                assert responses[ok]["content"] == {BINARY_ROUTES[path]: binary}, (method, path)
            else:
                assert list(responses[ok]["content"]) == ["application/json"], (method, path)
                assert responses[ok]["content"]["application/json"].get("schema"), (method, path)
            assert {"421", "422"} <= set(responses), (method, path)
            if method == "post":
                assert {"400", "403", "413"} <= set(responses), (method, path)
                if path != "/api/estop":
                    assert {"401", "429"} <= set(responses), (method, path)
            for code, answer in responses.items():
                if code.startswith("4") or code == "503":
                    assert "schema" in answer["content"]["application/json"], (method, path, code)
    # Every bound is stated as JSON Schema's minimum / maximum (pydantic writes "ge" / "le" where it cannot).
    assert '"ge"' not in json.dumps(spec) and '"le"' not in json.dumps(spec)
    assert spec["components"]["schemas"]["FitRequest"]["properties"]["seed"]["minimum"] == 0
    # A goal is a point or waypoints, never both and never neither: the schema says so.
    goal = spec["paths"]["/api/goals"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    refs = [s["$ref"].rsplit("/", 1)[1] for s in goal["oneOf"]]
    assert refs == ["PointGoal", "WaypointGoal"]
    for name in refs:
        model = spec["components"]["schemas"][name]
        assert model["additionalProperties"] is False
    assert set(spec["components"]["schemas"]["PointGoal"]["required"]) == {"x", "y"}
    assert spec["components"]["schemas"]["WaypointGoal"]["required"] == ["waypoints"]


def pointed_at(spec: dict, schema: dict, pointer: str) -> list[dict]:
    """The schemas (one per branch of a union) that the JSON pointer ``pointer`` reaches from ``schema``."""
    found = [schema]
    for key in pointer.strip("/").split("/"):
        reached = []
        for s in found:
            while "$ref" in s:
                s = spec["components"]["schemas"][s["$ref"].rsplit("/", 1)[1]]
            branches = s.get("oneOf") or s.get("anyOf") or [s]
            for branch in branches:
                while "$ref" in branch:
                    branch = spec["components"]["schemas"][branch["$ref"].rsplit("/", 1)[1]]
                if key.isdigit():
                    reached.append(branch["items"])
                else:
                    assert key in branch.get("properties", {}), (pointer, key, sorted(branch.get("properties", {})))
                    reached.append(branch["properties"][key])
        found = reached
    return found


def test_the_spec_s_links_lead_from_an_answer_s_ids_to_operations_that_take_them(client: TestClient) -> None:
    """OpenAPI links (what a client, or schemathesis's stateful phase, follows from a run, library version or
    keep-out zone an answer names): each names an operation of the spec, gives it exactly its path parameters,
    and points at an integer of the answer's body (in every branch of a union)."""
    spec = client.get("/openapi.json").json()
    by_id = {op["operationId"]: op for item in spec["paths"].values() for op in item.values()}
    followed: set[str] = set()
    sources = 0
    for item in spec["paths"].values():
        for op in item.values():
            for answer in op["responses"].values():
                for link in answer.get("links", {}).values():
                    target = by_id[link["operationId"]]
                    path_params = {p["name"] for p in target.get("parameters", []) if p["in"] == "path"}
                    assert set(link["parameters"]) == path_params, link
                    body = answer["content"]["application/json"]["schema"]
                    for expression in link["parameters"].values():
                        assert expression.startswith("$response.body#/"), link
                        for reached in pointed_at(spec, body, expression.split("#", 1)[1]):
                            assert reached.get("type") == "integer", (link, reached)
                    followed.add(link["operationId"])
                sources += bool(answer.get("links"))
    assert sources >= 18
    assert followed == {"get_run_api_runs__run_id__get", "run_recording_api_runs__run_id__recording_get",
                        "resume_run_api_runs__run_id__resume_post", "version_api_library__version__get",
                        "remove_obstacle_api_obstacles__obstacle_id__delete"}


#: The reads of runs and their progress: each answers a typed body (the run's kind telling its params and
#: progress apart), and each status it can answer besides 200.
RUN_READS = {"/api/runs": {"401", "429"}, "/api/runs/active": {"401", "404", "429"},
             "/api/runs/{run_id}": {"401", "404", "429"}, "/api/train": {"401", "404", "429"},
             "/api/goals": {"401", "429"}}


def conforms(spec: dict, path: str, code: str, body: object, method: str = "get") -> None:
    """``body`` is valid against the schema the spec declares for ``method path`` answering ``code``."""
    schema = spec["paths"][path][method]["responses"][code]["content"]["application/json"]["schema"]
    jsonschema.Draft202012Validator({**schema, "components": spec["components"]}).validate(body)


def test_run_reads_declare_typed_answers_and_real_answers_conform(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    for path, codes in RUN_READS.items():
        responses = spec["paths"][path]["get"]["responses"]
        assert codes | {"200", "421", "422"} == set(responses), path
        for code in codes - {"200"}:
            assert responses[code]["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/Problem"}
    # Per kind of run, its params and progress are objects whose keys are declared with their types.
    for kind in ("Train", "Fit", "Goal", "Play"):
        for model in (f"{kind}Run", f"{kind}RunSummary", f"{kind}RunStatus"):
            properties = schemas[model]["properties"]
            assert properties["kind"]["const"] == kind.lower(), model
            for part in ("params", "progress"):
                declared = schemas[properties[part]["$ref"].rsplit("/", 1)[1]]
                assert declared["properties"] and declared["additionalProperties"] is True, (model, part)
    assert schemas["TrainProgress"]["properties"]["curve"]["anyOf"][0]["items"]["prefixItems"]
    assert spec["paths"]["/api/runs/active"]["get"]["responses"]["200"]["content"]["application/json"][
        "schema"]["discriminator"]["propertyName"] == "kind"

    # A run of each kind, read while it runs and after it ended: every answer is what the spec says.
    client.post("/api/enable")
    seen: set[str] = set()

    def live(started: object) -> int:
        run_id = started.json()["run_id"]  # type: ignore[attr-defined]
        active = client.get("/api/runs/active")
        assert active.status_code == 200 and active.json()["run_id"] == run_id
        conforms(spec, "/api/runs/active", "200", active.json())
        seen.add(active.json()["kind"])
        return int(run_id)

    play = client.post("/api/play", json={"primitive": "forward", "cycles": 1})
    assert play.status_code == 201, play.text
    conforms(spec, "/api/play", "201", play.json(), "post")
    run_ids = [live(play)]
    assert wait_for(lambda: client.get(f"/api/runs/{run_ids[0]}").json()["status"] == "done", timeout=15.0)

    goal = client.post("/api/goals", json={"x": 0.5, "y": 0.0, "max_cycles": 2})
    assert goal.status_code == 201, goal.text
    conforms(spec, "/api/goals", "201", goal.json(), "post")
    run_ids.append(live(goal))
    cancelled = client.post("/api/goals/cancel")
    if cancelled.status_code == 200:  # else it ended by itself (arrived or gave up) first
        conforms(spec, "/api/goals/cancel", "200", cancelled.json(), "post")

    fit = client.post("/api/fit", json={"cycles": 50})
    assert fit.status_code == 201, fit.text
    conforms(spec, "/api/fit", "201", fit.json(), "post")
    run_ids.append(live(fit))
    wait_for(lambda: client.get("/api/runs/active").json()["progress"]["played"] >= 1, timeout=15.0)
    conforms(spec, "/api/runs/active", "200", client.get("/api/runs/active").json())
    stopped = client.post("/api/runs/stop")  # before it saves a library version the other tests would see
    assert stopped.status_code == 200 and stopped.json()["kind"] == "fit"
    conforms(spec, "/api/runs/stop", "200", stopped.json(), "post")

    train = client.post("/api/train", json={"primitive": "forward", "iterations": 1, "cycles_per_iteration": 1,
                                            "updates_per_iteration": 0, "episode_cycles": 1})
    assert train.status_code == 201, train.text
    conforms(spec, "/api/train", "201", train.json(), "post")
    run_ids.append(live(train))
    progress = wait_for(lambda: p if "event" in (p := client.get("/api/train").json()["progress"]) else None,
                        timeout=60.0)
    assert progress["samples"] > 0 and isinstance(progress["motors"]["joints"], list)
    conforms(spec, "/api/train", "200", client.get("/api/train").json())
    stopped = client.post("/api/train/stop")
    assert stopped.status_code == 200
    conforms(spec, "/api/train/stop", "200", stopped.json(), "post")
    assert seen == {"play", "goal", "fit", "train"}

    after = client.get("/api/train").json()
    assert after["active"] is False
    conforms(spec, "/api/train", "200", after)
    conforms(spec, "/api/runs/active", "200", client.get("/api/runs/active").json())
    runs = client.get("/api/runs").json()
    assert {r["id"] for r in runs} >= set(run_ids)
    conforms(spec, "/api/runs", "200", runs)
    for run_id in run_ids:
        conforms(spec, "/api/runs/{run_id}", "200", client.get(f"/api/runs/{run_id}").json())
    conforms(spec, "/api/goals", "200", client.get("/api/goals").json())
    missing = client.get("/api/runs/999999")
    assert missing.status_code == 404
    conforms(spec, "/api/runs/{run_id}", "404", missing.json())
    # A run's answer holds the keys it wrote, no more: none invented as null.
    assert None not in client.get(f"/api/runs/{run_ids[0]}").json()["progress"].values()


def test_the_loop_s_stalls_are_answered_with_every_figure_the_loop_records(client: TestClient) -> None:
    """A tick made late on purpose (20 ms of work handed to the loop's thread) is a stall in ``GET /api/loop``,
    with every figure the loop records for it, ``cpu_wait_ms`` included, and the answer is what the spec says."""
    daemon: Daemon = client.app.state.daemon  # type: ignore[attr-defined]
    daemon.runner.call_on_loop(lambda: time.sleep(0.02)).result(timeout=10.0)
    stall = wait_for(lambda: next((s for s in client.get("/api/loop").json()["stalls"]
                                   if s["calls_before_ms"] >= 15.0), None), timeout=10.0)
    recorded = next(s for s in daemon.runner.stalls if s["tick"] == stall["tick"])
    assert set(stall) == set(recorded) and "cpu_wait_ms" in stall
    assert stall["cpu_wait_ms"] is None or stall["cpu_wait_ms"] >= 0.0
    spec = client.get("/openapi.json").json()
    conforms(spec, "/api/loop", "200", client.get("/api/loop").json())
    assert set(spec["components"]["schemas"]["Stall"]["properties"]) == set(recorded)


def test_requests_the_schema_refuses_are_refused_by_it(client: TestClient) -> None:
    client.post("/api/enable")
    empty = client.post("/api/goals", json={})
    assert empty.status_code == 422 and empty.json()["detail"][0]["loc"][0] == "body"
    assert client.post("/api/play", json={"primitive": ""}).status_code == 422
    repeated = client.get("/api/goals?limit=5&limit=abc")
    assert repeated.status_code == 422
    assert repeated.json()["detail"] == [{"loc": ["query", "limit"], "msg": "given more than once",
                                          "type": "repeated_parameter"}]
    assert client.get("/api/runs?kind=dance").status_code == 422
    big = client.post("/api/play", content=b'{"primitive": "' + b"f" * (2 << 20) + b'"}',
                      headers={"Content-Type": "application/json"})
    assert big.status_code == 413
    garbled = client.post("/api/goals", content=b'{"x": 1, "y": ', headers={"Content-Type": "application/json"})
    assert garbled.status_code == 422
    assert client.post("/api/sim/reset", json={"yaw": 1e9}).status_code == 422


def test_options_and_other_methods_name_the_allowed_ones(client: TestClient) -> None:
    options = client.options("/api/goals")
    assert options.status_code == 204 and options.headers["allow"] == "GET, OPTIONS, POST"
    put = client.put("/api/state")
    assert put.status_code == 405 and put.headers["allow"] == "GET, OPTIONS"
    assert client.options("/api/runs/3/resume").headers["allow"] == "OPTIONS, POST"
    assert client.get("/index.html").status_code == 200  # the dashboard's files are not API routes


@pytest.fixture(scope="module")
def strict_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """A daemon whose reads need the token and that refuses a client after 3 wrong tokens a minute."""
    d = tmp_path_factory.mktemp("daemon-strict")
    gait_library(d / "library", fit_cycles=0)
    daemon = Daemon(load_config(None, data_dir=str(d), camera_hz=0.0, allowed_hosts=["testserver"],
                                read_requires_token=True, auth_failures_per_minute=3, control_process=False))
    with TestClient(create_app(daemon)) as c:
        yield c


def test_reads_need_the_token_where_configured(strict_client: TestClient, client: TestClient) -> None:
    from daisyd.daemon.config import DaemonConfig

    c = strict_client
    token = c.app.state.daemon.token  # type: ignore[attr-defined]
    for path in ("/api/status", "/api/state", "/api/runs", "/api/events", "/api/library", "/api/models",
                 "/api/camera.jpg", "/api/loop", "/api/goals"):
        assert c.get(path).status_code == 401, path
    assert c.get("/api/status", headers={"Authorization": f"Bearer {token}"}).status_code == 200
    assert c.get("/api/health").status_code == 200  # liveness probes need no token
    assert c.get("/api/camera.jpg", headers={"Authorization": f"Bearer {token}"}).status_code == 404  # view off
    # Off on loopback unless configured, on beyond it.
    assert client.get("/api/status", headers={"Authorization": ""}).status_code == 200
    assert not DaemonConfig().reads_need_token and not DaemonConfig(host="::1").reads_need_token
    assert DaemonConfig(host="0.0.0.0").reads_need_token and DaemonConfig(host="192.168.1.20").reads_need_token
    assert not DaemonConfig(host="0.0.0.0", read_requires_token=False).reads_need_token


def test_wrong_tokens_are_rate_limited_and_recorded(strict_client: TestClient) -> None:
    c = strict_client
    daemon: Daemon = c.app.state.daemon  # type: ignore[attr-defined]
    right = {"Authorization": f"Bearer {daemon.token}"}
    for _ in range(3):
        assert c.post("/api/enable", headers={"Authorization": "Bearer guess"}).status_code == 401
    blocked = c.post("/api/enable", headers=right)
    assert blocked.status_code == 429 and int(blocked.headers["retry-after"]) >= 1
    assert c.get("/api/status", headers=right).status_code == 429
    assert c.post("/api/estop").status_code == 200  # the e-stop needs no token: never blocked
    daemon.events.flush()
    kinds = [e["kind"] for e in daemon.db.list_events(50)]
    assert kinds.count("auth_failed") == 2 and kinds.count("auth_blocked") == 1
    blocked_event = next(e for e in daemon.db.list_events(50) if e["kind"] == "auth_blocked")
    assert blocked_event["data"]["client"] == "testclient" and blocked_event["level"] == "warning"


def test_failure_limiter_window_and_tickets() -> None:
    from daisyd.daemon.auth import FailureLimiter, TicketBook

    now = [0.0]
    seen: list[str] = []
    limiter = FailureLimiter(2, 60.0, report=lambda kind, *a, **k: seen.append(kind), clock=lambda: now[0])
    limiter.failed("a", "x")
    assert limiter.retry_after("a") is None
    now[0] = 10.0
    limiter.failed("a", "x")
    assert limiter.retry_after("a") == pytest.approx(50.0) and limiter.retry_after("b") is None
    now[0] = 60.0  # the first failure has left the window
    assert limiter.retry_after("a") is None
    assert seen == ["auth_failed", "auth_blocked"]
    book = TicketBook(ttl_s=30.0, clock=lambda: now[0])
    ticket = book.issue()
    assert book.redeem(ticket) and not book.redeem(ticket) and not book.redeem("made-up")
    late = book.issue()
    now[0] += 31.0
    assert not book.redeem(late)


def test_the_websocket_opens_with_a_one_use_ticket_or_the_header_never_the_token_in_its_address(
        client: TestClient) -> None:
    """``/ws`` through the app itself: a ticket from ``POST /api/ws/ticket`` opens one connection and is spent
    by it; the bearer token in the query string is no credential (a URL ends up in logs and histories); the
    ``Authorization`` header, which clients other than browsers can send, opens it too."""
    from starlette.websockets import WebSocketDisconnect

    daemon: Daemon = client.app.state.daemon  # type: ignore[attr-defined]

    def opens(url: str, token: str = "") -> str:
        headers = {"Authorization": f"Bearer {token}" if token else ""}  # not the client's own header
        try:
            with client.websocket_connect(url, headers=headers) as ws:
                return str(ws.receive_json()["type"])
        except WebSocketDisconnect as e:  # closed before the upgrade: HTTP 403 to a real client
            return f"refused {e.code}: {e.reason}"

    assert opens("/ws") == "refused 1008: bearer token or ticket required"
    assert opens(f"/ws?token={daemon.token}") == "refused 1008: bearer token or ticket required"
    assert no_token(client, "POST", "/api/ws/ticket") == 401
    ticket = client.post("/api/ws/ticket").json()
    assert ticket["expires_in_s"] == daemon.tickets.ttl_s == 30.0 and len(ticket["ticket"]) >= 24
    assert opens(f"/ws?ticket={ticket['ticket']}") == "hello"
    assert opens(f"/ws?ticket={ticket['ticket']}") == "refused 1008: unknown, spent or expired ticket"
    # A token beside a spent ticket does not stand in for it.
    assert opens(f"/ws?ticket={ticket['ticket']}&token={daemon.token}").startswith("refused 1008")
    assert opens("/ws", token="not-the-token") == "refused 1008: wrong bearer token"
    assert opens("/ws", token=daemon.token) == "hello"


def test_a_separate_estop_page_may_send_the_estop_and_nothing_else(tmp_path: Path) -> None:
    """``[daemon] estop_origins``: a wall panel served from another origin may post /api/estop, and
    only that; other origins stay refused; a malformed origin in the configuration is an error."""
    from fastapi import FastAPI

    from daisyd.daemon.origin import OriginGuard

    app = FastAPI()

    @app.post("/api/estop")
    def estop() -> dict[str, bool]:
        return {"estop": True}

    @app.post("/api/enable")
    def enable() -> dict[str, bool]:
        return {"enabled": True}

    app.add_middleware(OriginGuard, allowed_hosts=("testserver",), estop_origins=("https://panel.lab:8443/",))
    panel = {"Origin": "https://panel.lab:8443"}
    with TestClient(app) as c:
        assert c.post("/api/estop", headers=panel).status_code == 200
        assert c.post("/api/enable", headers=panel).status_code == 403  # the panel may stop, not start
        assert c.post("/api/estop", headers={"Origin": "https://panel.lab"}).status_code == 403  # another origin
        assert c.post("/api/estop", headers={"Origin": "http://attacker.example"}).status_code == 403
    config = tmp_path / "daisyd.toml"
    config.write_text('[daemon]\nestop_origins = ["https://Panel.lab:8443/"]\n')
    assert load_config(config).estop_origins == ("https://panel.lab:8443",)
    config.write_text('[daemon]\nestop_origins = ["panel.lab"]\n')
    with pytest.raises(ValueError, match="estop_origins"):
        load_config(config)


def test_the_token_is_shown_only_at_a_terminal_and_never_logged(data_dir: Path, tmp_path: Path) -> None:
    """``daisyd serve`` prints the dashboard's address with the token only when stderr is a terminal; with
    stderr a pipe (under systemd: the journal) it names the token's file instead, and neither its output nor
    its events (a wrong token's included) ever hold the token."""
    data = tmp_path / "data"
    shutil.copytree(data_dir / "library", data / "library")
    served = Served(data, "--backend", "sim", "--camera-hz", "0")

    def answering() -> bool:  # 200 or 503: on a loaded machine the loop may be late enough to be unhealthy
        assert served.proc.poll() is None, served.proc.stderr.read()  # type: ignore[union-attr]
        try:
            return served.request("GET", "/api/health")[0] in (200, 503)
        except OSError:  # not listening yet
            return False

    try:
        wait_for(answering, timeout=300.0)  # a start at nice 15 beside training runs took 230 s
        token = (data / "token").read_text().strip()
        assert served.request("POST", "/api/enable", token="not-the-token")[0] == 401

        def events() -> list[dict[str, object]]:
            status, listed = served.request("GET", "/api/events?limit=1000", token=token)
            assert status == 200
            return list(listed)

        wait_for(lambda: any(e["kind"] == "auth_failed" for e in events()), timeout=10.0)  # the wrong one's
        assert token not in json.dumps(events())
    finally:
        served.terminate()
    logged = served.proc.stderr.read()  # type: ignore[union-attr]
    assert "dashboard:" in logged and f"the token is in {data / 'token'}" in logged
    assert token not in logged and token not in served.proc.stdout.read()  # type: ignore[union-attr]

    # At a terminal: the one-time address, token and all, for the person who started it.
    master, slave = pty.openpty()
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "daisyd", "serve", "--backend", "sim", "--data-dir", str(data),
                             "--port", str(port), "--camera-hz", "0"], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=slave, cwd=REPO)
    os.close(slave)
    shown = b""
    try:
        deadline = time.monotonic() + 300.0  # a loaded machine takes its time over the imports
        while b"dashboard:" not in shown and time.monotonic() < deadline and proc.poll() is None:
            if select.select([master], [], [], 0.5)[0]:
                try:
                    shown += os.read(master, 4096)
                except OSError:  # the terminal closed: the daemon exited
                    break
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        os.close(master)
    assert f"http://127.0.0.1:{port}/#token={token}".encode() in shown, shown[-500:]
