"""JSON over HTTP to a running daemon, for the benchmarks and the tests that start one."""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from typing import Any


def json_request(url: str, method: str = "GET", body: Any = None, token: str | None = None,
                 raw: bytes | None = None, timeout: float = 10.0,
                 text_errors: bool = False) -> tuple[int, Any]:
    """``method url`` with ``body`` as JSON (or the bytes ``raw``) and the bearer ``token``; returns
    the status and the parsed JSON body (None when empty). An error status is returned, not raised;
    with ``text_errors`` an error body that is not JSON comes back as text instead of raising."""
    data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
    req = urllib.request.Request(url, data=data, method=method)
    if data is not None:
        req.add_header("Content-Type", "application/json")
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            text = r.read()
            return r.status, json.loads(text) if text else None
    except urllib.error.HTTPError as e:
        text = e.read()
        try:
            return e.code, json.loads(text) if text else None
        except ValueError:
            if not text_errors:
                raise
            return e.code, text.decode(errors="replace")
