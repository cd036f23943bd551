"""The bearer token that guards every command that can move the robot or change its library.

The token is generated on first start and stored in ``DATA_DIR/token`` (or the configured file) with
mode 0600; later starts read it back. HTTP clients send ``Authorization: Bearer TOKEN``; the WebSocket
checks the same token at the handshake (the header, or ``?token=`` for browsers, which cannot set
headers on a WebSocket). E-stop is the one command accepted without it.
"""

from __future__ import annotations

import hmac
import os
import secrets
import stat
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
