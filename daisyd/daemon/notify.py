"""systemd's notify protocol (``Type=notify``), written out: datagrams to ``$NOTIFY_SOCKET``.

* ``READY=1`` once the control loop ticks and the API listens;
* ``WATCHDOG=1`` every half ``WatchdogSec``, *only while the control loop is healthy*: a stalled or
  failing loop stops the pings, and systemd restarts the service (``Restart=on-failure``);
* ``STATUS=...`` a one-line state for ``systemctl status``; ``STOPPING=1`` on shutdown.

Without ``$NOTIFY_SOCKET`` (not started by systemd) every call is a no-op.
"""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Callable


class Notifier:
    """Sends notify messages to ``socket_path`` (default ``$NOTIFY_SOCKET``)."""

    def __init__(self, socket_path: str | None = None):
        path = socket_path if socket_path is not None else os.environ.get("NOTIFY_SOCKET", "")
        if path.startswith("@"):  # an abstract socket
            path = "\0" + path[1:]
        self.address = path or None
        self.sent: list[str] = []

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, message: str) -> bool:
        if self.address is None:
            return False
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            try:
                s.sendto(message.encode(), self.address)
            except OSError:
                return False
        self.sent.append(message)
        return True

    def ready(self, status: str = "") -> bool:
        return self.send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, status: str) -> bool:
        return self.send(f"STATUS={status}")

    def stopping(self) -> bool:
        return self.send("STOPPING=1")


def watchdog_interval_s() -> float | None:
    """Half the ``WatchdogSec`` systemd asked for (``$WATCHDOG_USEC``), or None when it asked for none.

    ``$WATCHDOG_PID``, when set, must be this process (systemd sets it for the main process).
    """
    usec = os.environ.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = os.environ.get("WATCHDOG_PID")
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 2e6 if value > 0 else None


class Watchdog:
    """A thread that pings the watchdog every ``interval_s`` while ``healthy()`` says True.

    ``healthy`` returns (ok, reason); while not ok, the reason goes out as STATUS once and no ping is sent.
    """

    def __init__(self, notifier: Notifier, interval_s: float, healthy: Callable[[], tuple[bool, str]]):
        if interval_s <= 0:
            raise ValueError("watchdog interval must be > 0 s")
        self.notifier = notifier
        self.interval_s = interval_s
        self.healthy = healthy
        self.pings = 0
        self.withheld = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="daisyd-watchdog", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        was_ok = True
        while not self._stop.wait(self.interval_s):
            ok, reason = self.healthy()
            if ok:
                self.notifier.send("WATCHDOG=1")
                self.pings += 1
                if not was_ok:
                    self.notifier.status("control loop healthy again")
            else:
                self.withheld += 1
                if was_ok:
                    self.notifier.status(f"control loop unhealthy, watchdog withheld: {reason}")
            was_ok = ok
