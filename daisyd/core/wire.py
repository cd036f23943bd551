"""What the daemon and the control core say to each other: constants, the socket's address, the core's
configuration and its report of a stand it made on its own. Messages are tuples whose first item names
them (see :mod:`daisyd.core` for who sends which)."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any

#: The daemon's heartbeat period (s).
HEARTBEAT_S = 0.02
#: A core without a daemon for this long (s) stops the motors (the backend's stop) and exits.
ORPHAN_EXIT_S = 600.0
#: How long (s) after a stand of its own the core watches the body's height for its report.
HELD_WATCH_S = 2.0
#: Messages kept for a daemon that is attached but not reading (a stall); the oldest go first.
OUTBOX_MAX = 5000
#: A silence of the daemon (s, between two of its messages) longer than this is reported (event
#: ``core_feed_late``), whether or not it reached ``core_timeout_ms``.
FEED_LATE_S = 0.1
#: The core's statistics are sent this often (s).
STATS_EVERY_S = 0.25
#: Longest AF_UNIX path; a longer data directory gets an abstract socket named after its path.
_MAX_PATH = 100


def address(data_dir: Path) -> str:
    """The core's socket: ``DATA_DIR/core.sock`` (or, for a very long path, an abstract socket)."""
    path = str(Path(data_dir).resolve() / "core.sock")
    if len(path) <= _MAX_PATH:
        return path
    return "\0daisyd-core-" + hashlib.sha256(path.encode()).hexdigest()[:24]


def backend_settings(config: Any) -> dict[str, Any]:
    """The part of a :class:`daisyd.daemon.config.DaemonConfig` that makes the core: a core started with
    other settings is not the one a daemon asks for."""
    return {"backend": config.backend, "rate_hz": config.rate_hz, "loop_rate_hz": config.loop_rate_hz,
            "realtime_priority": config.realtime_priority, "core_timeout_ms": config.core_timeout_ms,
            "sim": dataclasses.asdict(config.sim), "area": dataclasses.asdict(config.area),
            "hardware": dict(config.hardware), "hebi": dict(getattr(config, "hebi", {}))}


@dataclasses.dataclass
class HeldReport:
    """The core stood the robot on its own: why, when, and the body meanwhile.

    ``at``: wall time (s) of the decision; ``held_at``: of the first tick holding the joints after it;
    ``fed_before_s``: how long before ``at`` the last message from the daemon came (``silent_s``: until
    the next). ``z_at_stop``: the
    body's height (m, tracked) at the decision; ``z_min``: its lowest over the next :data:`HELD_WATCH_S` or until
    the report is sent (NaN where the tracker did not see it). ``was_playing``: the cycle cut short (or ``hold``/``idle``).
    """

    reason: str
    at: float
    fed_before_s: float
    enabled: bool
    was_playing: str
    z_at_stop: float
    held_at: float | None = None
    z_min: float = float("nan")
    ticks_watched: int = 0
    #: How long (s) the daemon was silent in all, from its last message before the stand to its first after
    #: (None while it is gone; a daemon that attaches anew was not silent, it was another).
    silent_s: float | None = None

    def message(self) -> str:
        drop = self.z_at_stop - self.z_min
        latency = f", holding {1e3 * (self.held_at - self.at):.1f} ms later" if self.held_at is not None else ""
        body = f"; body at {self.z_at_stop:.3f} m, lowest {self.z_min:.3f} m after (drop {drop:.3f} m)" \
            if drop == drop else ""
        if not self.enabled:
            what = "left the robot disabled"
        elif self.was_playing in ("hold", "idle"):
            what = "held the joints (the robot stood already)"
        else:
            what = f"cut {self.was_playing} short and held the joints"
        return f"the control core {what}: {self.reason}{latency}{body}"
