"""The daemon's recordings: every run's MCAP file (GET /api/runs/{id}/recording) and the Foxglove WebSocket
server (--foxglove-port) with the token rules of /ws, on one in-process daemon on the simulated Daisy; the
session's rotating files ([daemon] record_session) on another."""

from __future__ import annotations

import asyncio
import io
import json
import struct
from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("mcap")
pytest.importorskip("foxglove")

import websockets  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from test_daemon_support import free_port, gait_library, wait_for  # noqa: E402

from daisyd import recording  # noqa: E402
from daisyd.daemon.app import create_app  # noqa: E402
from daisyd.daemon.config import load_config  # noqa: E402
from daisyd.daemon.service import Daemon  # noqa: E402

#: The Foxglove SDK server's WebSocket subprotocol, and its binary opcode for a message.
SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01


@pytest.fixture(scope="module")
def daemon_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, Daemon]]:
    data_dir = tmp_path_factory.mktemp("daemon-rec")
    gait_library(data_dir / "library")
    config = load_config(None, data_dir=str(data_dir), camera_hz=0.0, allowed_hosts=["testserver"],
                         foxglove_port=free_port(), read_requires_token=True)
    daemon = Daemon(config)
    with TestClient(create_app(daemon)) as c:
        c.headers["Authorization"] = f"Bearer {daemon.token}"
        yield c, daemon


def test_a_goal_run_is_recorded_and_served(daemon_client):
    client, daemon = daemon_client
    assert client.post("/api/enable").status_code == 200
    run = client.post("/api/goals", json={"x": 1.0, "y": 0.0, "max_cycles": 4})
    assert run.status_code == 201, run.text
    run_id = run.json()["run_id"]
    during = client.get(f"/api/runs/{run_id}/recording")
    assert during.status_code == 404 and "in progress" in during.json()["detail"]
    wait_for(lambda: client.get(f"/api/runs/{run_id}").json()["status"] == "done", timeout=60.0)
    client.post("/api/disable")
    r = client.get(f"/api/runs/{run_id}/recording")
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-mcap"
    assert client.get("/api/runs/99999/recording").status_code == 404
    assert client.get(f"/api/runs/{run_id}/recording", headers={"Authorization": ""}).status_code == 401
    topics: dict[str, list[tuple[int, bytes]]] = {}
    reader = make_reader(io.BytesIO(r.content))
    for _, channel, message in reader.iter_messages(log_time_order=False):
        topics.setdefault(channel.topic, []).append((message.log_time, message.data))
    metadata = {k: v for m in reader.iter_metadata() for k, v in m.metadata.items()}
    assert metadata["kind"] == "goal" and metadata["run_id"] == str(run_id) and metadata["status"] == "done"
    for topic in (recording.STATE, recording.POSE, recording.CYCLE, recording.PLAN, recording.PLAN_SCENE,
                  recording.EVENTS, recording.OUTCOME):
        assert topics.get(topic), f"no {topic} messages"
    for topic, messages in topics.items():
        stamps = [t for t, _ in messages]
        assert stamps == sorted(stamps), f"{topic}: log times go back"
    # Every tick of the daemon's loop while the run lasted: consecutive ticks, no gap of more than 2 periods.
    states = [recording.decode_state(d) for _, d in topics[recording.STATE]]
    ticks = np.array([s["tick"] for s in states])
    assert np.all(np.diff(ticks) == 1)
    gaps = np.diff([t for t, _ in topics[recording.STATE]]) / 1e9
    assert gaps.max() <= 2.0 / daemon.rate_hz + 1e-6
    cycles = [json.loads(d) for _, d in topics[recording.CYCLE] if json.loads(d)["tag"] == "goal"]
    plans = [json.loads(d) for _, d in topics[recording.PLAN]]
    assert len(plans) == len(cycles) >= 1
    outcome = json.loads(topics[recording.OUTCOME][-1][1])
    goal = client.get(f"/api/runs/{run_id}").json()["progress"]
    assert outcome["state"] == goal["state"] and outcome["cycles"] == goal["cycles"]


async def _foxglove_state(port: int, query: str = "", **connect: object) -> tuple[dict, dict]:
    """Connect, subscribe to the state topic, return the first state message and the channel advertised."""
    async with websockets.connect(f"ws://127.0.0.1:{port}/{query}", subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
                                  open_timeout=10, **connect) as ws:
        channel = None
        while channel is None:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg.get("op") == "advertise":
                channel = next((c for c in msg["channels"] if c["topic"] == recording.STATE), None)
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
        while True:
            data = await asyncio.wait_for(ws.recv(), 10)
            if isinstance(data, bytes) and data[0] == MESSAGE_DATA:
                sub_id, _log_time = struct.unpack_from("<IQ", data, 1)
                assert sub_id == 7
                return recording.decode_state(data[13:]), channel


def test_foxglove_client_receives_state_with_a_ticket_or_the_token(daemon_client):
    client, daemon = daemon_client
    port = daemon.config.foxglove_port
    assert daemon.foxglove is not None and daemon.foxglove.port == port
    ticket = client.post("/api/ws/ticket").json()["ticket"]
    state, channel = asyncio.run(_foxglove_state(port, f"?ticket={ticket}"))
    assert channel["schemaName"] == recording.STATE_SCHEMA_NAME and channel["encoding"] == "ros1"
    assert len(state["q"]) == 18 and state["tick"] > 0
    state2, _ = asyncio.run(_foxglove_state(port, additional_headers={"Authorization": f"Bearer {daemon.token}"}))
    assert state2["tick"] > state["tick"]


@pytest.mark.parametrize("connect", [{}, {"additional_headers": {"Authorization": "Bearer wrong"}}, "spent"])
def test_foxglove_server_refuses_what_ws_refuses(daemon_client, connect):
    client, daemon = daemon_client
    port = daemon.config.foxglove_port
    query = ""
    if connect == "spent":
        ticket = client.post("/api/ws/ticket").json()["ticket"]
        asyncio.run(_foxglove_state(port, f"?ticket={ticket}"))
        query, connect = f"?ticket={ticket}", {}

    async def attempt() -> None:
        async with websockets.connect(f"ws://127.0.0.1:{port}/{query}", subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
                                      open_timeout=10, **connect):
            pass

    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        asyncio.run(attempt())
    assert refused.value.response.status_code == 403



def test_the_daemons_session_is_recorded_in_rotating_files(tmp_path):
    """[daemon] record_session: every tick, the goal's plans and outcome and the events, runs recorded or not,
    in files of at most session_max_s, the newest session_keep kept."""
    gait_library(tmp_path / "library")
    config_file = tmp_path / "daisyd.toml"
    config_file.write_text("[daemon]\nrecord_runs = false\nrecord_session = true\nsession_max_s = 1\n"
                           "session_keep = 3\n")
    config = load_config(config_file, data_dir=str(tmp_path), camera_hz=0.0, allowed_hosts=["testserver"])
    assert (config.record_session, config.session_max_s, config.session_keep) == (True, 1.0, 3)
    daemon = Daemon(config)
    with TestClient(create_app(daemon)) as c:
        c.headers["Authorization"] = f"Bearer {daemon.token}"
        assert c.post("/api/enable").status_code == 200
        run_id = c.post("/api/goals", json={"x": 1.0, "y": 0.0, "max_cycles": 3}).json()["run_id"]
        wait_for(lambda: c.get(f"/api/runs/{run_id}").json()["status"] == "done", timeout=60.0)
        assert c.get(f"/api/runs/{run_id}/recording").status_code == 404  # record_runs = false
        events = [e["kind"] for e in c.get("/api/events?limit=100").json()]
        assert "session_recording" in events
    files = sorted(config.session_dir.glob(recording.SESSION_GLOB))
    # At least 4 s of ticks: rotated, the oldest removed. Three kept: the daemon's stop (with the control
    # core, its orderly stop too) can fill a file of its own after the one holding the goal's end.
    assert len(files) == 3 and int(files[-1].stem.rsplit("-", 1)[1]) > 3
    topics: dict[str, list[bytes]] = {}
    ticks = []
    for f in files:
        with f.open("rb") as fh:
            reader = make_reader(fh)
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                topics.setdefault(channel.topic, []).append(message.data)
                if channel.topic == recording.STATE:
                    ticks.append(recording.decode_state(message.data)["tick"])
    assert ticks == list(range(ticks[0], ticks[-1] + 1)), "a tick missing across the session's files"
    # The goal's end reached the session's newest files, with no run recording to carry it.
    outcome = json.loads(topics[recording.OUTCOME][-1])
    assert outcome["state"] in {"arrived", "cap"} and topics[recording.EVENTS]
    with pytest.raises(ValueError, match="session_keep"):
        load_config(None, data_dir=str(tmp_path), session_keep=0)
    with pytest.raises(ValueError, match="record_session"):
        config_file.write_text('[daemon]\nrecord_session = "yes"\n')
        load_config(config_file, data_dir=str(tmp_path))
