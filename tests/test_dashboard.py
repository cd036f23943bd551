"""The dashboard in a real headless Chromium (Debian's ``chromium``, driven by Playwright for Python):
the page loads and streams telemetry, a click on the map sends a goal, and the robot is seen moving. The
daemon behind it asks for the token on reads too (``read_requires_token``), as one listening on the
robot's network does."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_daemon_support import Served, gait_library

CHROMIUM = shutil.which("chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"]

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)")


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    data = tmp_path_factory.mktemp("dashboard")
    gait_library(data / "library")
    config = data / "daisyd.toml"
    config.write_text("[daemon]\nread_requires_token = true\n")
    with Served(data, "--camera-hz", "4", config=config) as s:
        yield s


@pytest.fixture(scope="module")
def page(served: Served) -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        page = browser.new_page(viewport={"width": 1280, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        sockets: list[str] = []
        page.on("websocket", lambda ws: sockets.append(ws.url))
        page.goto(f"{served.url}/#token={served.token}")
        page.sockets = sockets  # type: ignore[attr-defined]
        yield page
        browser.close()
        assert not errors, errors


def pose(page: object) -> tuple[float, float]:
    return float(page.text_content("#pose-x")), float(page.text_content("#pose-y"))  # type: ignore[attr-defined]


def test_page_loads_and_streams_telemetry(page: object, served: Served) -> None:
    p = page
    p.wait_for_selector("#conn.on", timeout=10_000)  # type: ignore[attr-defined]
    p.wait_for_function("Number(document.getElementById('frames').textContent) > 30", timeout=10_000)  # type: ignore[attr-defined]
    assert p.text_content("#loop-healthy") == "healthy"  # type: ignore[attr-defined]
    assert "240 Hz" in p.text_content("#loop-rate")  # type: ignore[attr-defined]
    # The coarse-model table lists the library's primitives.
    p.wait_for_function("document.querySelectorAll('#models tbody tr').length == 4", timeout=5_000)  # type: ignore[attr-defined]
    # The camera view shows rendered frames of the robot.
    p.wait_for_function("document.getElementById('camera').naturalWidth == 320", timeout=15_000)  # type: ignore[attr-defined]
    # The token never stays in the address bar, is not kept on disk, and never travels in a WebSocket's URL.
    assert "token" not in p.url  # type: ignore[attr-defined]
    assert p.evaluate("localStorage.getItem('daisyd-token')") is None  # type: ignore[attr-defined]
    assert p.evaluate("sessionStorage.getItem('daisyd-token')")  # type: ignore[attr-defined]
    assert p.sockets and all("ticket=" in u and served.token not in u for u in p.sockets)  # type: ignore[attr-defined]


def test_click_on_the_map_sends_a_goal_and_the_robot_walks(page: object, served: Served) -> None:
    p = page
    p.click("#enable")  # type: ignore[attr-defined]
    p.wait_for_selector("#robot-state.on", timeout=5_000)  # type: ignore[attr-defined]
    x0, y0 = pose(p)
    # The map spans x, y in [-10, 10] m over 600 px: (2, 0) m is at pixel (360, 300).
    p.click("#map", position={"x": 360, "y": 300})  # type: ignore[attr-defined]
    p.wait_for_function("document.getElementById('goal-status').textContent.startsWith('running')",  # type: ignore[attr-defined]
                        timeout=5_000)
    goals = served.call("GET", "/api/goals")
    (gx, gy), = goals[0]["waypoints"]
    assert gx == pytest.approx(2.0, abs=0.05) and gy == pytest.approx(0.0, abs=0.05)
    p.wait_for_function(f"Number(document.getElementById('pose-x').textContent) > {x0 + 0.5}",  # type: ignore[attr-defined]
                        timeout=20_000)
    x1, y1 = pose(p)
    assert x1 - x0 > 0.5 and abs(y1 - y0) < 0.5
    assert p.text_content("#plan-seq") != "-" or "arrived" in p.text_content("#goal-status")  # type: ignore[attr-defined]
    # The coarse models adapt while it walks: the table shows forward's drift from its fitted model.
    p.wait_for_function("/\\(\\d+\\)$/.test(document.getElementById('drift-forward').textContent)",  # type: ignore[attr-defined]
                        timeout=10_000)
    assert "cycles adapted" in p.text_content("#adapted-info")  # type: ignore[attr-defined]


def test_a_click_in_obstacle_mode_adds_a_keep_out_zone_that_the_map_draws(page: object, served: Served) -> None:
    p = page
    served.request("POST", "/api/goals/cancel", token=served.token)  # zones stay as they are while a goal runs
    p.select_option("#map-mode", "obstacle")  # type: ignore[attr-defined]
    p.fill("#obstacle-radius", "0.5")  # type: ignore[attr-defined]
    # (-5, 5) m is at pixel (150, 150) of the 600 px map over [-10, 10] m.
    p.click("#map", position={"x": 150, "y": 150})  # type: ignore[attr-defined]
    p.wait_for_function("document.getElementById('obstacle-count').textContent === '1'", timeout=5_000)  # type: ignore[attr-defined]
    assert "obstacle 1 added" in p.text_content("#message")  # type: ignore[attr-defined]
    zones = served.call("GET", "/api/obstacles")["obstacles"]
    assert len(zones) == 1 and zones[0]["kind"] == "circle" and zones[0]["radius"] == 0.5
    assert zones[0]["x"] == pytest.approx(-5.0, abs=0.05) and zones[0]["y"] == pytest.approx(5.0, abs=0.05)
    assert served.call("GET", "/api/goals")[0]["waypoints"] != [[zones[0]["x"], zones[0]["y"]]]  # no goal sent
    # The map paints the zone (its centre) and leaves the floor beside it (2 m off) unpainted.
    def colour(px: int, py: int) -> list[int]:
        return p.evaluate(f"Array.from(document.getElementById('map').getContext('2d')"  # type: ignore[attr-defined]
                          f".getImageData({px}, {py}, 1, 1).data)")
    assert colour(150, 150)[:3] == [0xc9, 0x48, 0x2b]
    assert colour(210, 150)[3] == 0 or colour(210, 150)[:3] != [0xc9, 0x48, 0x2b]
    p.select_option("#map-mode", "goal")  # type: ignore[attr-defined]
    p.click("#obstacles-clear")  # type: ignore[attr-defined]
    p.wait_for_function("document.getElementById('obstacle-count').textContent === '0'", timeout=5_000)  # type: ignore[attr-defined]
    assert served.call("GET", "/api/obstacles")["obstacles"] == []


def test_estop_button_stops_the_robot(page: object, served: Served) -> None:
    p = page
    p.click("#estop")  # type: ignore[attr-defined]
    p.wait_for_selector("#robot-state.bad", timeout=5_000)  # type: ignore[attr-defined]
    status = served.call("GET", "/api/status")
    assert status["estop"] and not status["enabled"]
    p.click("#estop-reset")  # type: ignore[attr-defined]
    p.wait_for_selector("#robot-state.off", timeout=5_000)  # type: ignore[attr-defined]


def test_training_panel_starts_and_stops_a_run(page: object, served: Served) -> None:
    p = page
    p.click("#enable")  # type: ignore[attr-defined]
    p.wait_for_selector("#robot-state.on", timeout=5_000)  # type: ignore[attr-defined]
    p.fill("#train-iterations", "2")  # type: ignore[attr-defined]
    p.click("#train-start")  # type: ignore[attr-defined]
    p.wait_for_function("document.getElementById('message').textContent.includes('training run')",  # type: ignore[attr-defined]
                        timeout=10_000)
    run = served.call("GET", "/api/train")
    assert run["active"] and run["params"]["iterations"] == 2 and run["params"]["primitive"] == "forward"
    p.wait_for_function("document.getElementById('train-info').textContent.includes('iteration')",  # type: ignore[attr-defined]
                        timeout=20_000)
    # The motors' table: one row per motor, the run's work on it (the simulator reports no temperatures).
    p.wait_for_function("document.querySelectorAll('#motors tbody tr').length == 18", timeout=5_000)  # type: ignore[attr-defined]
    assert "pause above 70" in p.text_content("#motors-note")  # type: ignore[attr-defined]
    p.click("#run-stop")  # type: ignore[attr-defined]
    p.wait_for_function("document.getElementById('message').textContent.includes('run stopped')",  # type: ignore[attr-defined]
                        timeout=30_000)
    assert served.call("GET", f"/api/runs/{run['run_id']}")["status"] == "stopped"
    # The runs table offers to resume it; resuming keeps its samples and continues it.
    button = f"#runs button.resume[data-run='{run['run_id']}']"
    p.wait_for_selector(button, timeout=5_000)  # type: ignore[attr-defined]
    p.click(button)  # type: ignore[attr-defined]
    p.wait_for_function("document.getElementById('message').textContent.includes('resumed as run')",  # type: ignore[attr-defined]
                        timeout=10_000)
    resumed = served.call("GET", "/api/train")
    assert resumed["active"] and served.call("GET", f"/api/runs/{resumed['run_id']}")["resumed_from"] == run["run_id"]
    served.call("POST", "/api/runs/stop")


def test_runs_table_links_each_finished_run_to_its_recording(page: object, served: Served) -> None:
    pytest.importorskip("foxglove")
    p = page
    runs = served.call("GET", "/api/runs")
    done = next(r for r in runs if r["status"] != "running")
    link = f"#runs a.recording[href='/api/runs/{done['id']}/recording']"
    p.wait_for_selector(link, timeout=10_000)  # type: ignore[attr-defined]
    # Reads need the token here: the page fetches the file with it and saves it.
    with p.expect_download(timeout=10_000) as download:  # type: ignore[attr-defined]
        p.click(link)  # type: ignore[attr-defined]
    path = download.value.path()
    assert download.value.suggested_filename == f"daisyd-run-{done['id']:05d}.mcap"
    assert Path(path).read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_dashboard_files_are_served(served: Served, tmp_path: Path) -> None:
    import urllib.request

    for name in ("index.html", "app.js", "style.css"):
        with urllib.request.urlopen(f"{served.url}/{name}") as r:
            assert r.status == 200 and len(r.read()) > 500
