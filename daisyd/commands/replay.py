"""``daisyd replay FILE.mcap``: what a recording holds (duration, topics and their message counts, the
run's metadata, a goal run's outcome), read with the ``mcap`` reader.

``--json`` prints ``{"path", "duration_s", "start_ns", "end_ns", "messages", "topics": {TOPIC: {"schema",
"encoding", "messages"}}, "metadata": {...}, "outcome": {...} | null, "cycles", "learning_curve": [...]}``.
A file that is not MCAP (or is cut short) exits 2.

``--serve`` plays the recording back into the dashboard instead: ``web/`` at http://HOST:PORT/ (``--host``
127.0.0.1, ``--port`` 8081), its WebSocket fed from the file at the recorded speed (``--speed`` times it,
``--loop`` to start again at the end; see daisyd.daemon.replay_server)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from daisyd.playback import DEFAULT_RATE_HZ
from daisyd.recording import CYCLE, LEARNING_CURVE, OUTCOME, require


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("replay", help="summarise an MCAP recording of a run", description=__doc__)
    parser.add_argument("path", metavar="FILE.mcap", help="a recording (daisyd goto/train --record, or a run's)")
    parser.add_argument("--json", action="store_true", help="print only the summary as JSON")
    parser.add_argument("--serve", action="store_true",
                        help="play the recording back into the dashboard (http://HOST:PORT/) instead")
    parser.add_argument("--host", default="127.0.0.1", help="--serve: the address to listen on (127.0.0.1)")
    parser.add_argument("--port", type=int, default=8081, help="--serve: the port (8081)")
    parser.add_argument("--speed", type=float, default=1.0, help="--serve: times the recorded speed (1)")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ,
                        help=f"--serve: telemetry frames per second of the recording ({DEFAULT_RATE_HZ:g})")
    parser.add_argument("--loop", action="store_true", help="--serve: play it again from the start at the end")
    parser.set_defaults(func=_main)


def summarise(path: str | Path) -> dict[str, Any]:
    """The summary of the recording at ``path`` (see the module docstring). Raises ValueError for a file
    that is not a readable MCAP recording."""
    require()
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no recording at {path}")
    with path.open("rb") as f:
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise ValueError(f"{path} has no summary section (a recording cut short?)")
            metadata: dict[str, str] = {}
            for record in reader.iter_metadata():
                metadata.update(record.metadata)
            outcome = None
            curve: list[dict[str, Any]] = []
            cycles = 0
            for _schema, channel, message in reader.iter_messages(topics=[OUTCOME, LEARNING_CURVE, CYCLE]):
                if channel.topic == CYCLE:
                    cycles += 1
                    continue
                body = json.loads(message.data)
                if channel.topic == OUTCOME:
                    outcome = body
                else:
                    curve.append(body)
        except (McapError, EOFError, ValueError, KeyError) as e:
            raise ValueError(f"{path} is not a readable MCAP recording: {e}") from None
    stats = summary.statistics
    counts = stats.channel_message_counts if stats is not None else {}
    topics = {}
    for cid, channel in sorted(summary.channels.items(), key=lambda kv: kv[1].topic):
        schema = summary.schemas.get(channel.schema_id)
        topics[channel.topic] = {"schema": schema.name if schema is not None else "",
                                 "encoding": channel.message_encoding, "messages": int(counts.get(cid, 0))}
    start = int(stats.message_start_time) if stats is not None else 0
    end = int(stats.message_end_time) if stats is not None else 0
    return {"path": str(path), "duration_s": round((end - start) / 1e9, 3), "start_ns": start, "end_ns": end,
            "messages": int(stats.message_count) if stats is not None else 0, "topics": topics,
            "metadata": metadata, "outcome": outcome, "cycles": cycles, "learning_curve": curve}


def _main(args: argparse.Namespace) -> int:
    s = summarise(args.path)
    if args.serve:
        from daisyd.daemon.replay_server import serve

        if not (args.speed > 0 and args.rate > 0):
            raise ValueError("--speed and --rate must be > 0")

        print(f"replaying {s['path']} ({s['duration_s']:.3f} s) at {args.speed:g}x: http://{args.host}:{args.port}/",
              flush=True)
        serve(Path(args.path), args.host, args.port, speed=args.speed, rate_hz=args.rate, loop=args.loop)
        return 0
    if args.json:
        print(json.dumps(s))
        return 0
    print(f"{s['path']}: {s['duration_s']:.3f} s, {s['messages']} messages, {s['cycles']} cycles")
    for key in ("kind", "command"):
        if key in s["metadata"]:
            print(f"  {key}: {s['metadata'][key]}")
    width = max((len(t) for t in s["topics"]), default=0)
    for topic, t in s["topics"].items():
        print(f"  {topic:<{width}}  {t['messages']:>8}  {t['schema']} ({t['encoding']})")
    o = s["outcome"]
    if o is not None:
        verdict = "reached" if o["reached"] else "did not reach"
        distance = f"{o['distance_m']:.3f} m" if o["distance_m"] is not None else "unknown distance"
        print(f"  goal: {verdict} after {o['cycles']} cycles ({o['state'].replace('_', ' ')}), {distance} from the "
              "last waypoint" + (f": {o['reason']}" if o["reason"] else ""))
    if s["learning_curve"]:
        last = s["learning_curve"][-1]
        print(f"  learning curve: {len(s['learning_curve'])} iterations, last return {last.get('return')}")
    return 0
