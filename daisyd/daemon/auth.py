"""The bearer token that guards every command that can move the robot or change its library (and the
reads, with ``read_requires_token``).

The token is generated on first start and stored in ``DATA_DIR/token`` (or the configured file) with
mode 0600; later starts read it back. HTTP clients send ``Authorization: Bearer TOKEN``. The WebSocket
checks the same header at the handshake, or a :class:`TicketBook` ticket (``/ws?ticket=``): browsers
cannot set headers on a WebSocket, and a ticket in the address is good once for a few seconds, where the
token in it would end up in logs and history. E-stop is the one command accepted without the token.

Presented tokens that are wrong are counted per client (:class:`FailureLimiter`): past the limit, that
client's tokens are not even compared until the window has passed (429), and the daemon records it.
"""

from __future__ import annotations

import collections
import hmac
import os
import secrets
import stat
import threading
import time
from collections.abc import Callable
from pathlib import Path

TOKEN_BYTES = 32


def ensure_token(path: str | Path) -> str:
    """Read the token at ``path``, creating it (mode 0600) if there is none.

    A token file readable by group or others is tightened to 0600 rather than trusted as it is.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        mode = stat.S_IMODE(p.stat().st_mode)
        if mode & 0o077:
            os.chmod(p, 0o600)
        token = p.read_text().strip()
        if len(token) < 16:
            raise ValueError(f"token file {p} holds no usable token (delete it to generate a new one)") from None
        return token
    token = secrets.token_urlsafe(TOKEN_BYTES)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
        f.flush()
        os.fsync(f.fileno())
    return token


def token_matches(expected: str, presented: str | None) -> bool:
    """Constant-time comparison of a presented token with the expected one."""
    if not presented:
        return False
    return hmac.compare_digest(expected.encode(), presented.encode())


def bearer_of(header: str | None) -> str | None:
    """The token in an ``Authorization: Bearer TOKEN`` header value, or None."""
    if not header:
        return None
    scheme, _, value = header.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        return None
    return value.strip()


class FailureLimiter:
    """Wrong tokens per client (its address) in a sliding window; past ``max_failures`` the client is
    refused until its oldest failure leaves the window.

    ``report(kind, message, **data)`` records what happened (the daemon's event log): every failure
    while the client is under the limit, and once when it is blocked (not each refused attempt, so a
    client hammering the API cannot flood the events). Thread-safe.
    """

    def __init__(self, max_failures: int = 10, window_s: float = 60.0,
                 report: Callable[..., None] | None = None, clock: Callable[[], float] = time.monotonic,
                 max_clients: int = 1024):
        if max_failures < 1 or window_s <= 0:
            raise ValueError("max_failures must be >= 1 and window_s > 0")
        self.max_failures = max_failures
        self.window_s = window_s
        self.report = report
        self.clock = clock
        self.max_clients = max_clients
        self._failures: collections.OrderedDict[str, collections.deque[float]] = collections.OrderedDict()
        self._lock = threading.Lock()

    def _recent(self, client: str, now: float) -> collections.deque[float]:
        times = self._failures.get(client)
        if times is None:
            times = self._failures[client] = collections.deque()
            while len(self._failures) > self.max_clients:
                self._failures.popitem(last=False)
        while times and now - times[0] >= self.window_s:
            times.popleft()
        return times

    def retry_after(self, client: str) -> float | None:
        """Seconds until ``client`` may try again, or None if it may now."""
        with self._lock:
            now = self.clock()
            times = self._recent(client, now)
            if len(times) < self.max_failures:
                return None
            return max(0.0, self.window_s - (now - times[0]))

    def failed(self, client: str, where: str) -> None:
        """A wrong token from ``client`` at ``where`` (``"POST /api/enable"``, ``"/ws"``)."""
        with self._lock:
            now = self.clock()
            times = self._recent(client, now)
            times.append(now)
            self._failures.move_to_end(client)
            count = len(times)
        if self.report is None:
            return
        if count < self.max_failures:
            self.report("auth_failed", f"a wrong token from {client} ({where})", level="warning",
                        client=client, where=where)
        elif count == self.max_failures:
            self.report("auth_blocked", f"{count} wrong tokens from {client} within {self.window_s:g} s: its "
                        f"tokens are refused (429) until the window has passed", level="warning",
                        client=client, where=where, failures=count)


class TicketBook:
    """One-use WebSocket tickets, each good for ``ttl_s`` seconds after it was issued. Thread-safe."""

    def __init__(self, ttl_s: float = 30.0, max_outstanding: int = 64, clock: Callable[[], float] = time.monotonic):
        self.ttl_s = ttl_s
        self.max_outstanding = max_outstanding
        self.clock = clock
        self._tickets: collections.OrderedDict[str, float] = collections.OrderedDict()
        self._lock = threading.Lock()

    def issue(self) -> str:
        ticket = secrets.token_urlsafe(24)
        with self._lock:
            self._tickets[ticket] = self.clock() + self.ttl_s
            while len(self._tickets) > self.max_outstanding:
                self._tickets.popitem(last=False)
        return ticket

    def redeem(self, ticket: str | None) -> bool:
        """True once for a ticket issued less than ``ttl_s`` ago; it is spent either way."""
        if not ticket:
            return False
        with self._lock:
            expires = self._tickets.pop(ticket, None)
        return expires is not None and self.clock() < expires


def handshake_refusal(token: str, limiter: FailureLimiter, tickets: TicketBook, client: str,
                      authorization: str | None, ticket: str | None, where: str = "/ws") -> str | None:
    """Why a WebSocket handshake (``/ws``, the Foxglove server's) is refused (None: accepted). The token in
    ``Authorization: Bearer``, or a ticket from ``POST /api/ws/ticket`` in ``?ticket=`` (browsers cannot set
    the header); never the token in the address, which would end up in logs and the browser's history.
    Wrong tokens and tickets count towards ``client``'s failures in ``limiter``."""
    if limiter.retry_after(client) is not None:
        return "too many wrong tokens: try again later"
    presented = bearer_of(authorization)
    if presented is not None:
        if token_matches(token, presented):
            return None
        limiter.failed(client, where)
        return "wrong bearer token"
    if ticket is not None:
        if tickets.redeem(ticket):
            return None
        limiter.failed(client, f"{where} ticket")
        return "unknown, spent or expired ticket"
    return "bearer token or ticket required"
