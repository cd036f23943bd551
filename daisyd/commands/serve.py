"""``daisyd serve``: the daemon, beside the control core it starts; serves the API and dashboard.

The control core (:mod:`daisyd.core`) owns the robot and its loop in a process of its own
(``--no-control-process``: the loop on a thread of this one).

SIGTERM or SIGINT: the motors are stopped at once (inside the signal handler, before anything else),
then the server closes its connections, the active run is saved as ``interrupted`` (resumable), and the
process exits 0. Under systemd (``Type=notify``) it sends READY once the loop ticks and the API
listens, and feeds the watchdog only while the loop is healthy.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import socket
import sys
from collections.abc import Iterator
from types import FrameType
from typing import Any

from daisyd.daemon.config import BACKENDS, load_config


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    parser = sub.add_parser("serve", help="run the daemon: control loop, REST/WebSocket API, dashboard",
                            description=__doc__.split("\n")[0] if __doc__ else None)
    parser.add_argument("--backend", choices=BACKENDS, default=None, help="robot to drive (default: sim)")
    parser.add_argument("--config", metavar="FILE", default=None, help="TOML configuration (see daisyd.daemon.config)")
    parser.add_argument("--data-dir", metavar="DIR", default=None, help="library, database and token (default ./data)")
    parser.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=None, help="port (default 8080)")
    parser.add_argument("--rate", type=float, default=None, metavar="HZ",
                        help="control loop rate (default: sim 240, hardware 200)")
    parser.add_argument("--telemetry-hz", type=float, default=None, help="WebSocket frames per second (default 30)")
    parser.add_argument("--camera-hz", type=float, default=None, help="camera view frames per second (0 = off)")
    parser.add_argument("--control-process", action=argparse.BooleanOptionalAction, default=None,
                        help="run the control loop and the backend in a control-core process of their own "
                             "([daemon] control_process; default on); --no-control-process: on a thread of "
                             "the daemon's own process")
    parser.add_argument("--foxglove-port", type=int, default=None, metavar="PORT",
                        help="serve the live topics to Foxglove over WebSocket on PORT (needs the record extra; "
                             "the same token rules as /ws)")
    parser.add_argument("--record-runs", action=argparse.BooleanOptionalAction, default=None,
                        help="write every run's MCAP recording into its run directory ([daemon] record_runs; "
                             "default on where the record extra is installed)")
    parser.set_defaults(func=_main)


#: Kernel send buffer of every connection (bytes). Fixed rather than auto-tuned (which grows to megabytes),
#: so that a client that stops reading blocks its sender within seconds and is dropped (see
#: daisyd.daemon.telemetry) instead of piling up frames in the kernel.
SEND_BUFFER_BYTES = 64 * 1024


def bind_socket(host: str, port: int) -> socket.socket:
    """The listening socket; accepted connections inherit its send buffer size."""
    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except socket.gaierror as e:
        raise ValueError(f"cannot resolve host {host!r}: {e}") from None
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
    try:
        sock.bind(address)
    except OSError as e:
        sock.close()
        raise ValueError(f"cannot listen on {host}:{port}: {e.strerror}") from None
    sock.set_inheritable(True)
    return sock


def _main(args: argparse.Namespace) -> int:
    import uvicorn

    from daisyd.daemon.app import create_app
    from daisyd.daemon.loop import API_PRIORITY_BELOW, set_thread_scheduling
    from daisyd.daemon.notify import Notifier, Watchdog, watchdog_interval_s
    from daisyd.daemon.service import Daemon

    config = load_config(args.config, backend=args.backend, data_dir=args.data_dir, host=args.host, port=args.port,
                         rate_hz=args.rate, telemetry_hz=args.telemetry_hz, camera_hz=args.camera_hz,
                         control_process=args.control_process, foxglove_port=args.foxglove_port,
                         record_runs=args.record_runs)
    listener = bind_socket(config.host, config.port)
    if config.realtime_priority > 0 and not config.control_process:
        # Before any thread starts, so that they all inherit it (see daisyd.daemon.loop). With the control
        # core the loop is in its own process, which takes real-time priority; the daemon keeps normal priority.
        set_thread_scheduling(max(1, config.realtime_priority - API_PRIORITY_BELOW))
    daemon = Daemon(config)
    app = create_app(daemon)
    notifier = Notifier()

    class Server(uvicorn.Server):
        """uvicorn, with the motors stopped first on a signal and READY sent once it listens."""

        @contextlib.contextmanager
        def capture_signals(self) -> Iterator[None]:
            # uvicorn's own version re-raises the signal after shutting down, so the process would die of
            # SIGTERM before saving; here the signal only starts the orderly shutdown, and we exit 0.
            original = {sig: signal.signal(sig, self.handle_exit) for sig in (signal.SIGINT, signal.SIGTERM)}
            try:
                yield
            finally:
                for sig, handler in original.items():
                    signal.signal(sig, handler)

        def handle_exit(self, sig: int, frame: FrameType | None) -> None:
            if not self.should_exit:
                notifier.stopping()
                daemon.stop_motors(f"signal {sig}")
            super().handle_exit(sig, frame)

        async def startup(self, sockets: Any = None) -> None:
            await super().startup(sockets)
            if self.should_exit:
                return
            url = f"http://{config.host}:{config.port}/"
            # The token opens every command: shown to a person at a terminal, never written to a log
            # (under systemd stderr is the journal, which other users of the machine may read).
            where = (f"{url}#token={daemon.token}" if sys.stderr.isatty()
                     else f"{url} (the token is in {config.token_path})")
            print(f"daisyd: serving {url} ({config.backend} backend, {daemon.rate_hz:g} Hz loop); "
                  f"dashboard: {where}", file=sys.stderr, flush=True)
            notifier.ready(f"control loop at {daemon.rate_hz:g} Hz; API on {url}")

    uv_config = uvicorn.Config(app, host=config.host, port=config.port, log_level="warning", ws="websockets-sansio",
                               timeout_graceful_shutdown=3, lifespan="on")
    server = Server(uv_config)
    interval = watchdog_interval_s()
    watchdog = None
    if interval is not None:
        watchdog = Watchdog(notifier, interval, daemon.watchdog_health)
        watchdog.start()
    try:
        server.run(sockets=[listener])
    finally:
        if watchdog is not None:
            watchdog.stop()
        daemon.shutdown("exiting")
    return 0 if server.started else 1
