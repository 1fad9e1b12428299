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
import json
from typing import Any
from urllib.parse import urlsplit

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


NO_TOKEN = "control endpoints need the dashboard token"


def token_given(expected: str, header: str | None, bearer: str | None) -> bool:
    """Whether the X-Nullguard-Token header, or else the Bearer credentials, is `expected`."""
    given = header if header is not None else bearer
    return given is not None and hmac.compare_digest(given.encode(), expected.encode())


def require_token(request: Request,
                  bearer: HTTPAuthorizationCredentials | None = Depends(_bearer),
                  header: str | None = Depends(_header)) -> None:
    """FastAPI dependency of every control endpoint: either header carries the token."""
    expected: str | None = getattr(request.app.state, "token", None)
    if not expected:
        return
    if not token_given(expected, header, None if bearer is None else bearer.credentials):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, detail=NO_TOKEN,
                            headers={"WWW-Authenticate": "Bearer"})


#: the largest request body the API reads [bytes]: a command is well under 1 KiB
MAX_BODY_BYTES = 64 * 1024


def is_control(path: str) -> bool:
    """The paths of the endpoints that `require_token` guards: /api/robots/<id>/cmd/<verb>
    and /api/robots/<id>/recording."""
    parts = path.strip("/").split("/")
    return len(parts) >= 4 and parts[:2] == ["api", "robots"] and (
        parts[3] == "cmd" or (parts[3] == "recording" and len(parts) == 4))


CROSS_SITE = "cross-site request refused: this dashboard takes commands only from its own page"


def _hostname(netloc: str) -> str | None:
    """The host of a Host header or an Origin's netloc ('[::1]:8000' → '::1')."""
    try:
        return urlsplit("//" + netloc).hostname
    except ValueError:
        return None


def browser_refusal(headers: dict[str, str], loopback: bool, token: str | None,
                    unsafe: bool = True) -> str | None:
    """Why a request a browser may have sent for another site is refused, or None.

    - Bound to loopback, the dashboard answers only to loopback names: a page of another
      site whose name resolves to 127.0.0.1 (DNS rebinding) sends its own name as Host.
    - Without a token (loopback only, `check_bind`), anyone on this machine may command,
      and a browser on it is "on this machine" for every site it visits: a page of another
      origin can send a command without reading the answer (a bodiless POST needs no CORS
      preflight). So an `unsafe` request (not GET / HEAD / OPTIONS, or a WebSocket) that a
      browser marks as cross-origin (`Origin` not this host, `Sec-Fetch-Site` cross-site or
      same-site) is refused. With a token, another page cannot send it (a header CORS would
      have to allow)."""
    host = headers.get("host", "")
    if loopback and not is_loopback(_hostname(host) or ""):
        return f"unknown host {host!r}: this dashboard answers to loopback names only " \
            "(localhost, 127.0.0.1, ::1)"
    if token or not unsafe:
        return None
    origin = headers.get("origin")
    if origin is not None and (origin == "null" or urlsplit(origin).netloc.lower()
                               != host.lower()):
        return CROSS_SITE
    if headers.get("sec-fetch-site") in ("cross-site", "same-site"):
        return CROSS_SITE
    return None


class BodyGuard:
    """ASGI middleware in front of the API, before any body is read: a request a browser
    sent for another site is a 403 (`browser_refusal`; a WebSocket is closed), a control
    request without the token is a 401, and a body over `MAX_BODY_BYTES` a 413 (one 8 MB
    body took the server's event loop for 5 s, REST and the live stream with it, and its
    422 echoed it back). A body without Content-Length is read up to the limit first, then
    handed on."""

    def __init__(self, app: Any, token: str | None, max_body: int = MAX_BODY_BYTES,
                 loopback: bool = True) -> None:
        self.app, self.token, self.max_body = app, token, max_body
        self.loopback = loopback

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1")
                   for k, v in scope.get("headers", [])}
        unsafe = kind == "websocket" or scope["method"] not in ("GET", "HEAD", "OPTIONS")
        why = browser_refusal(headers, self.loopback, self.token, unsafe)
        if why is not None:
            if kind == "websocket":
                await receive()  # websocket.connect
                await send({"type": "websocket.close", "code": 1008, "reason": why[:120]})
            else:
                await _reply(send, 403, why)
            return
        if kind != "http" or scope["method"] not in ("POST", "PUT", "PATCH"):
            await self.app(scope, receive, send)
            return
        scheme, _, bearer = headers.get("authorization", "").partition(" ")
        if self.token and is_control(scope["path"]) and not token_given(
                self.token, headers.get("x-nullguard-token"),
                bearer.strip() if scheme.lower() == "bearer" else None):
            await _reply(send, 401, NO_TOKEN, [(b"www-authenticate", b"Bearer")])
            return
        too_big = f"request body over {self.max_body} bytes"
        length = headers.get("content-length")
        if length is not None:
            if not length.isdigit() or int(length) > self.max_body:
                await _reply(send, 413, too_big)
                return
            await self.app(scope, receive, send)
            return
        chunks, size = [], 0  # chunked: read it here, up to the limit
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went away
            chunks.append(message.get("body", b""))
            size += len(chunks[-1])
            if size > self.max_body:
                await _reply(send, 413, too_big)
                return
            if not message.get("more_body", False):
                break
        body, sent = b"".join(chunks), False

        async def replay() -> Any:
            nonlocal sent
            if sent:
                return await receive()
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}

        await self.app(scope, replay, send)


async def _reply(send: Any, code: int, detail: str,
                 extra: list[tuple[bytes, bytes]] | None = None) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": code,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()), *(extra or [])]})
    await send({"type": "http.response.body", "body": body})
