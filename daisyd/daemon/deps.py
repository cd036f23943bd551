"""What the routes depend on: the daemon behind the app, and the bearer token.

Kept apart from :mod:`daisyd.daemon.app` (which includes the routers) so that the routers import
their dependencies from here and nothing imports the app back. ``TokenDep`` guards every command
that can move the robot or change its library; ``ReadDep`` guards the reads when the daemon's
``read_requires_token`` says so. Both count wrong tokens per client (``Daemon.auth``): past the
limit the client gets 429 with ``Retry-After`` and its tokens are not compared.
"""

from __future__ import annotations

import math
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from daisyd.daemon.auth import token_matches
from daisyd.daemon.responses import Responses, problem
from daisyd.daemon.service import Daemon

bearer = HTTPBearer(auto_error=False, description="the token in DATA_DIR/token: every command but the e-stop; "
                                                   "reads too where `read_requires_token` is on")
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


def get_daemon(request: Request) -> Daemon:
    daemon: Daemon = request.app.state.daemon
    return daemon


def client_of(request: Request) -> str:
    return request.client.host if request.client is not None else "unknown"


def authenticate(daemon: Daemon, client: str, presented: str | None, where: str) -> None:
    """Raise 429 while ``client`` is over its failure limit, 401 unless ``presented`` is the token."""
    retry = daemon.auth.retry_after(client)
    if retry is not None:
        raise HTTPException(429, f"too many wrong tokens from {client}: try again in {math.ceil(retry)} s",
                            headers={"Retry-After": str(max(1, math.ceil(retry)))})
    if token_matches(daemon.token, presented):
        return
    if presented:
        daemon.auth.failed(client, where)
    raise HTTPException(401, "this needs the bearer token (Authorization: Bearer TOKEN; the token is in "
                             "DATA_DIR/token)", headers={"WWW-Authenticate": "Bearer"})


def require_token(request: Request, credentials: Credentials) -> None:
    """Every command that can move the robot or change its library needs the bearer token."""
    authenticate(get_daemon(request), client_of(request), credentials.credentials if credentials else None,
                 f"{request.method} {request.url.path}")


def require_read_token(request: Request, credentials: Credentials) -> None:
    """Reads need the token where the daemon's ``read_requires_token`` is on."""
    daemon = get_daemon(request)
    if daemon.config.reads_need_token:
        authenticate(daemon, client_of(request), credentials.credentials if credentials else None,
                     f"{request.method} {request.url.path}")


DaemonDep = Annotated[Daemon, Depends(get_daemon)]
TokenDep = Depends(require_token)
ReadDep = Depends(require_read_token)

#: What the token checks can answer, for the routes' ``responses``.
AUTH: Responses = {
    401: problem("the bearer token is missing or wrong"),
    429: problem("too many wrong tokens from this client: try again after Retry-After seconds"),
}
