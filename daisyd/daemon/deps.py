"""What the routes depend on: the daemon behind the app, and the bearer token for commands.

Kept apart from :mod:`daisyd.daemon.app` (which includes the routers) so that the routers import
their dependencies from here and nothing imports the app back.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request

from daisyd.daemon.auth import bearer_of, token_matches
from daisyd.daemon.service import Daemon


def get_daemon(request: Request) -> Daemon:
    daemon: Daemon = request.app.state.daemon
    return daemon


def require_token(request: Request) -> None:
    """Every command that can move the robot or change its library needs the bearer token."""
    daemon = get_daemon(request)
    if not token_matches(daemon.token, bearer_of(request.headers.get("authorization"))):
        raise HTTPException(401, "this command needs the bearer token (Authorization: Bearer TOKEN; the token "
                                 "is in DATA_DIR/token)", headers={"WWW-Authenticate": "Bearer"})


DaemonDep = Annotated[Daemon, Depends(get_daemon)]
TokenDep = Depends(require_token)
