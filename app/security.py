"""Who may talk to the studio: a Host allow-list, Origin / Sec-Fetch-Site checks and (for ``--allow-remote``) an
access token, applied to the HTTP API (:class:`AccessGuard`, ASGI middleware) and to the viser server's HTTP and
websocket requests (:func:`install_viser_guard`). One decision function, :meth:`AccessPolicy.check`, serves both.

Rules, in order (the first that fails answers; every refusal is a short JSON ``{"detail": ...}``):

1. ``Host`` must name an allowed host (port ignored): the loopback names ``127.0.0.1``, ``localhost``, ``::1``, the
   bound address, and what ``--allow-host`` / ``--allow-remote`` add (the machine's names and interface addresses).
   A DNS-rebinding page reaches 127.0.0.1 under its own name, so its requests carry a foreign Host -> 403.
2. ``Origin``, when the browser sends one, must name an allowed host (any port: the landing page on :8000 links to
   viser on :8080). ``Origin: null`` (sandboxed frames, file pages) is foreign -> 403. This covers cross-site form
   posts, ``fetch`` calls and websocket upgrades from other pages.
3. ``Sec-Fetch-Site: cross-site`` on anything but a top-level GET navigation -> 403 (an ``<img>`` or ``<script>``
   tag on another site would otherwise make the server run the model without sending an Origin).
4. With a token: the request carries it as ``?token=``, ``Authorization: Bearer``, ``X-Beverse-Token`` or the
   cookie the studio sets when a ``?token=`` URL is opened (cookies are per host, not per port, so the one cookie
   also lets the browser into the viser viewer) -> else 401. Compared in constant time.
"""
from __future__ import annotations

import http
import ipaddress
import json
import logging
import secrets
import socket
import threading
from dataclasses import dataclass, field
from http.cookies import CookieError, SimpleCookie
from typing import Any, Callable, Iterable
from urllib.parse import parse_qs, urlsplit

log = logging.getLogger("beverse.security")

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
TOKEN_QUERY = "token"
TOKEN_HEADER = "x-beverse-token"
MAX_SHOWN = 100
"""A refused Host / Origin is echoed at most this long."""


def _shown(text: str) -> str:
    return text if len(text) <= MAX_SHOWN else text[:MAX_SHOWN] + f"... ({len(text)} chars)"


def host_of(value: str) -> str:
    """The host part of a ``Host`` header value (``name``, ``name:port``, ``[v6]:port``), lower case."""
    v = value.strip().lower()
    if v.startswith("["):
        end = v.find("]")
        return v[1:end] if end > 0 else v
    if v.count(":") == 1:
        return v.split(":", 1)[0]
    return v  # a bare IPv6 address or a name without port


def _canonical(host: str) -> str:
    try:
        return str(ipaddress.ip_address(host.strip("[]")))
    except ValueError:
        return host.strip().rstrip(".").lower()


def machine_names() -> set[str]:
    """This machine's host names and interface addresses (what a remote browser may type to reach it)."""
    names = {socket.gethostname(), socket.getfqdn()}
    try:
        import psutil

        for addrs in psutil.net_if_addrs().values():
            for a in addrs:
                if a.family in (socket.AF_INET, socket.AF_INET6):
                    names.add(a.address.split("%", 1)[0])
    except Exception:  # psutil missing or the interfaces unreadable: the names above and --allow-host remain
        pass
    return {_canonical(n) for n in names if n}


@dataclass(frozen=True)
class Refusal:
    status: int
    message: str

    def body(self) -> bytes:
        return json.dumps({"detail": self.message}).encode()


@dataclass(frozen=True)
class Verdict:
    """``refusal`` None = allowed; ``set_cookie`` = a valid token arrived in the query (remember it)."""

    refusal: Refusal | None
    set_cookie: bool = False


@dataclass(frozen=True)
class AccessPolicy:
    hosts: frozenset[str]
    token: str | None = None
    cookie_name: str = "beverse_token"
    extra: tuple[str, ...] = field(default=())

    @classmethod
    def create(cls, bind_host: str = "127.0.0.1", allow_hosts: Iterable[str] = (), remote: bool = False,
               token: str | None = None, cookie_name: str = "beverse_token") -> "AccessPolicy":
        """The policy of a studio bound to ``bind_host``; ``remote`` adds the machine's names and addresses."""
        hosts = {_canonical(h) for h in LOOPBACK_NAMES}
        bound = _canonical(bind_host)
        try:
            unspecified = ipaddress.ip_address(bound).is_unspecified
        except ValueError:
            unspecified = False
        if not unspecified:  # the unspecified address is never a valid Host: pages served from it are foreign
            hosts.add(bound)
        if remote:
            hosts |= machine_names()
        extra = tuple(_canonical(h) for h in allow_hosts)
        hosts |= set(extra)
        return cls(frozenset(hosts), token, cookie_name, extra)

    @staticmethod
    def new_token() -> str:
        return secrets.token_urlsafe(24)

    def host_allowed(self, host_header: str | None) -> bool:
        return bool(host_header) and _canonical(host_of(host_header)) in self.hosts

    def origin_allowed(self, origin: str) -> bool:
        try:
            parts = urlsplit(origin.strip())
        except ValueError:
            return False
        return parts.scheme in ("http", "https") and parts.hostname is not None and \
            _canonical(parts.hostname) in self.hosts

    def _token_ok(self, candidate: str | None) -> bool:
        return candidate is not None and self.token is not None and \
            secrets.compare_digest(candidate.encode(), self.token.encode())

    def check(self, method: str, headers: Callable[[str], str | None], query: str = "",
              websocket: bool = False) -> Verdict:
        """Decide one request. ``headers(name)`` returns a header value (case-insensitive name) or None."""
        host = headers("host")
        if not self.host_allowed(host):
            allowed = ", ".join(sorted(self.hosts)[:8])
            return Verdict(Refusal(403, f"Host {_shown(host or '(none)')!r} is not allowed: this studio answers to "
                                        f"{allowed} (start it with --allow-host NAME to add a name)"))
        origin = headers("origin")
        if origin is not None and not self.origin_allowed(origin):
            what = "websocket connection" if websocket else f"{method} request"
            return Verdict(Refusal(403, f"a {what} from the foreign origin {_shown(origin)!r} is refused "
                                        f"(only pages of this studio may drive it)"))
        site = (headers("sec-fetch-site") or "").lower()
        navigation = (headers("sec-fetch-mode") or "").lower() == "navigate" and method in SAFE_METHODS
        if site == "cross-site" and not navigation:
            return Verdict(Refusal(403, "a cross-site request is refused (only pages of this studio may drive it)"))
        if self.token is None:
            return Verdict(None)
        from_query = parse_qs(query).get(TOKEN_QUERY, [None])[-1] if query else None
        if self._token_ok(from_query):
            return Verdict(None, set_cookie=True)
        auth = headers("authorization") or ""
        bearer = auth[7:].strip() if auth[:7].lower() == "bearer " else None
        if self._token_ok(bearer) or self._token_ok(headers(TOKEN_HEADER)):
            return Verdict(None)
        if self._token_ok(self._cookie(headers("cookie"))):
            return Verdict(None)
        return Verdict(Refusal(401, "this studio needs its access token: open the URL it printed at start "
                                    "(…/?token=…), or send 'Authorization: Bearer <token>'"))

    def _cookie(self, header: str | None) -> str | None:
        if not header:
            return None
        jar = SimpleCookie()
        try:
            jar.load(header)
        except CookieError:
            return None
        morsel = jar.get(self.cookie_name)
        return morsel.value if morsel is not None else None

    def cookie_header(self) -> str:
        """``Set-Cookie`` value remembering the token (HttpOnly; SameSite=Strict: never sent by other sites)."""
        assert self.token is not None
        return f"{self.cookie_name}={self.token}; Path=/; HttpOnly; SameSite=Strict"


class AccessGuard:
    """ASGI middleware applying an :class:`AccessPolicy` to every HTTP request and websocket upgrade."""

    def __init__(self, app: Any, policy: AccessPolicy) -> None:
        self.app, self.policy = app, policy

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        raw = {}
        for k, v in scope.get("headers") or []:
            raw.setdefault(k.decode("latin-1").lower(), v.decode("latin-1"))
        websocket = scope["type"] == "websocket"
        verdict = self.policy.check(scope.get("method", "GET"), raw.get,
                                    (scope.get("query_string") or b"").decode("latin-1"), websocket)
        if verdict.refusal is not None:
            if websocket:  # closing before accept makes the server answer the upgrade with 403
                await send({"type": "websocket.close", "code": 1008})
                return
            body = verdict.refusal.body()
            await send({"type": "http.response.start", "status": verdict.refusal.status,
                        "headers": [(b"content-type", b"application/json"),
                                    (b"content-length", str(len(body)).encode())]})
            await send({"type": "http.response.body", "body": body})
            return
        if not verdict.set_cookie:
            await self.app(scope, receive, send)
            return
        cookie = self.policy.cookie_header().encode()

        async def send_with_cookie(message: dict) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), (b"set-cookie", cookie)]}
            await send(message)

        await self.app(scope, receive, send_with_cookie)


# -- viser ------------------------------------------------------------------------------------------------------
# viser serves its page and its websocket from one ``websockets`` server whose per-connection hook
# (``process_request``) is a closure inside viser. Every connection of that server goes through
# ``ServerConnection.handshake(process_request, ...)``, so the guard wraps that method once: connections that arrive
# on a port registered here get the port's policy; connections to any other viser server in this process get the
# loopback policy; other websockets servers are untouched.

_VISER_POLICIES: dict[int, AccessPolicy] = {}
_DEFAULT_VISER_POLICY = AccessPolicy.create()
_install_lock = threading.Lock()
_installed = False


def _is_viser(connection: Any) -> bool:
    handler = getattr(getattr(connection, "server", None), "handler", None)
    return getattr(handler, "__module__", "").startswith("viser.")


def install_viser_guard(port: int | None = None, policy: AccessPolicy | None = None) -> None:
    """Guard viser servers of this process; ``port`` + ``policy`` register the policy of one server (call it
    before the server starts where the port is known, so no connection is ever accepted unguarded)."""
    global _installed
    from websockets.asyncio.server import ServerConnection
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    if port is not None and policy is not None:
        _VISER_POLICIES[int(port)] = policy
    with _install_lock:
        if _installed:
            return
        original = ServerConnection.handshake

        async def handshake(self: ServerConnection, process_request: Any = None, process_response: Any = None,
                            *args: Any, **kwargs: Any) -> None:
            try:
                local_port = self.local_address[1]
            except (TypeError, IndexError, OSError):
                local_port = None
            chosen = _VISER_POLICIES.get(local_port) if local_port is not None else None
            if chosen is None and _is_viser(self):
                chosen = _DEFAULT_VISER_POLICY
            if chosen is None:
                return await original(self, process_request, process_response, *args, **kwargs)
            state = {"cookie": False}

            def guarded_request(connection: ServerConnection, request: Any) -> Any:
                target = urlsplit(request.path)
                websocket = (request.headers.get("Upgrade") or "").lower() == "websocket"
                verdict = chosen.check("GET", request.headers.get, target.query, websocket)
                if verdict.refusal is not None:
                    body = verdict.refusal.body()
                    return Response(verdict.refusal.status, http.HTTPStatus(verdict.refusal.status).phrase,
                                    Headers([("Content-Type", "application/json"),
                                             ("Content-Length", str(len(body))), ("Connection", "close")]), body)
                state["cookie"] = verdict.set_cookie
                return process_request(connection, request) if process_request is not None else None

            def guarded_response(connection: ServerConnection, request: Any, response: Any) -> Any:
                if state["cookie"] and chosen.token is not None:
                    response.headers["Set-Cookie"] = chosen.cookie_header()
                return process_response(connection, request, response) if process_response is not None else None

            return await original(self, guarded_request, guarded_response, *args, **kwargs)

        ServerConnection.handshake = handshake  # type: ignore[method-assign]
        _installed = True


def forget_viser_port(port: int) -> None:
    _VISER_POLICIES.pop(int(port), None)
