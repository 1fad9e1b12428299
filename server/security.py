"""Who may send commands: anyone on loopback, only token holders when bound elsewhere.

The dashboard binds 127.0.0.1 by default. Binding any other address without a configured
token is refused at start-up (`check_bind`); with a token, every control endpoint requires
`Authorization: Bearer <token>` (or the `X-Nullguard-Token` header). There is no default
token. A configured token is enforced on loopback too. Both headers are FastAPI security
schemes, so /openapi.json states them on every endpoint that needs the token (only when
one is configured: `create_app` drops them from the document otherwise).
"""

from __future__ import annotations

import hmac
import ipaddress

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from detector.errors import ConfigError


def is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind(host: str, token: str | None) -> None:
    """Refuse to expose the control endpoints beyond this machine without a token."""
    if not is_loopback(host) and not token:
        raise ConfigError(
            f"binding the dashboard to {host!r} exposes its control endpoints: configure a "
            "token (--token or NULLGUARD_TOKEN), or bind 127.0.0.1")
    if token is not None and len(token) < 8:
        raise ConfigError("the dashboard token must be at least 8 characters long")


def token_required(request: Request) -> bool:
    return bool(getattr(request.app.state, "token", None))


def rest_client(request: Request) -> str:
    """Who asked the dashboard for a command, for the audit: the HTTP client's address, and
    whether it presented the dashboard token (there is one token, no user names)."""
    peer = request.client
    where = f"{peer.host}:{peer.port}" if peer is not None else "unknown"
    return f"rest {where} ({'token' if token_required(request) else 'no token configured'})"


_bearer = HTTPBearer(auto_error=False, scheme_name="bearer",
                     description="Authorization: Bearer <the dashboard token>")
_header = APIKeyHeader(name="X-Nullguard-Token", auto_error=False, scheme_name="token",
                       description="the dashboard token")


def require_token(request: Request,
                  bearer: HTTPAuthorizationCredentials | None = Depends(_bearer),
                  header: str | None = Depends(_header)) -> None:
    """FastAPI dependency of every control endpoint: either header carries the token."""
    expected: str | None = getattr(request.app.state, "token", None)
    if not expected:
        return
    given = header if header is not None else (bearer.credentials if bearer else None)
    if given is None or not hmac.compare_digest(given.encode(), expected.encode()):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED,
                            detail="control endpoints need the dashboard token",
                            headers={"WWW-Authenticate": "Bearer"})
