"""Who may use the console: a page of its own origin, logged in.

Browsers do not apply the same-origin policy to websockets, and any web site open in the
operator's browser can send requests to a console on localhost (cross-site websocket
hijacking): without these checks it could move the arm and the base. So the websocket
upgrade and every state-changing request pass here first, before anything is read:

- an Origin header, when sent (browsers always send one on a websocket), must be one of
  the console's own (the scheme, host and port it is served from) or one configured;
- and the request must belong to a session: the HttpOnly, SameSite=Strict cookie the page
  got in exchange for the login token, or the token itself (non-browser clients, which
  send no Origin header and so must always show the token).

The token is made fresh at each start (``secrets.token_urlsafe``) and printed in the login
URL, as Jupyter does, or read from an owner-only ``token_file`` on a shared host (then it
works as a password). Each login or token connection is a session of its own, with an
``Operator`` identity that a control lease can be bound to.
"""

from __future__ import annotations

import hmac
import secrets
import stat
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from aiohttp import web

COOKIE = "farside_session"
TOKEN_BYTES = 32  # 256 bits: not guessable, even at many tries a second
# The page: only its own scripts, styles, images and websocket; never framed (clickjacking).
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
    "connect-src 'self'; form-action 'self'; base-uri 'none'; frame-ancestors 'none'"
)
SECURITY_HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Frame-Options": "DENY",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",  # the login URL holds the token: never pass it on
}


class Refused(Exception):
    """A request the console will not serve, with the reason (sent back) and a cause (counted)."""

    def __init__(self, reason: str, *, cause: str, status: int = 403) -> None:
        super().__init__(reason)
        self.cause, self.status = cause, status


@dataclass(frozen=True)
class Operator:
    """One authenticated session: a logged-in browser, or one token connection of a script.

    A second browser or script logs in on its own and is a second operator; the control
    lease of direct teleoperation is to be bound to ``operator_id``.
    """

    operator_id: str  # not secret: shown and logged ("operator-3")
    via: str  # "login" (cookie) or "token"
    since_s: float  # wall clock of the login


def read_token_file(path: Path) -> str:
    """The token or password in ``path``; refused unless only its owner can read it."""
    try:
        mode = path.stat().st_mode
        token = path.read_text().strip()
    except OSError as exc:
        raise ValueError(f"token_file {path}: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(f"token_file {path} is readable by others (mode {stat.S_IMODE(mode):o}); chmod 600 it")
    if len(token) < 12:
        raise ValueError(f"token_file {path}: the token or password must be at least 12 characters")
    return token


class Access:
    """The console's login token, its sessions and its own origins."""

    def __init__(self, *, token: str, origins: tuple[str, ...] = (), max_sessions: int = 32) -> None:
        self._token = token.encode()
        self._configured = frozenset(origins)
        self.origins: frozenset[str] = self._configured  # completed by serving_at once the port is known
        self._sessions: OrderedDict[str, Operator] = OrderedDict()  # cookie value -> operator
        self._max_sessions = max_sessions
        self._operators = 0

    @classmethod
    def new(cls, *, token_file: str = "", origins: tuple[str, ...] = (), max_sessions: int = 32) -> Access:
        token = read_token_file(Path(token_file)) if token_file else secrets.token_urlsafe(TOKEN_BYTES)
        return cls(token=token, origins=origins, max_sessions=max_sessions)

    @property
    def token(self) -> str:
        return self._token.decode()

    def serving_at(self, scheme: str, hosts: tuple[str, ...], port: int) -> None:
        """The console's own origins: each name it answers to, at its scheme and port."""
        default = {"http": 80, "https": 443}[scheme]
        own = {f"{scheme}://{url_host(h)}" + ("" if port == default else f":{port}") for h in hosts}
        self.origins = self._configured | own

    # --- the checks ----------------------------------------------------------------------

    def check_origin(self, request: web.Request) -> bool:
        """Whether the request came with an Origin header (then one of ours); a foreign one is refused."""
        origin = request.headers.get("Origin")
        if origin is None:
            return False
        if origin not in self.origins:
            raise Refused(
                f"origin {origin} is not this console's (it accepts {', '.join(sorted(self.origins))}); "
                "add it to the console's origins setting if it is yours",
                cause="foreign origin",
            )
        return True

    def authorize(self, request: web.Request) -> Operator:
        """The operator a websocket or state-changing request belongs to; anything else is Refused."""
        has_origin = self.check_origin(request)
        offered = request.query.get("token") or _bearer(request)
        if offered is not None:
            if not self.token_ok(offered):
                raise Refused(
                    "the token is wrong or stale (a new one is made at every start: use the URL "
                    "the console printed last)",
                    cause="bad token",
                )
            return self._new_operator("token")
        if not has_origin:
            raise Refused(
                "a request without an Origin header (not from a browser) needs the console's token: "
                "?token=... or 'Authorization: Bearer ...'",
                cause="no token",
            )
        operator = self.session_of(request)
        if operator is None:
            raise Refused(
                "not logged in, or the session is from an earlier start of the console: open the "
                "login URL the console printed",
                cause="no session",
            )
        return operator

    def session_of(self, request: web.Request) -> Operator | None:
        """The operator whose session cookie the request carries, if any."""
        return self._sessions.get(request.cookies.get(COOKIE, ""))

    def token_ok(self, offered: str) -> bool:
        return hmac.compare_digest(offered.encode(), self._token)  # constant time: no timing oracle

    def login(self, response: web.StreamResponse, *, secure: bool) -> Operator:
        """A new session for a browser that showed the token: its cookie set on ``response``."""
        session = secrets.token_urlsafe(TOKEN_BYTES)
        operator = self._new_operator("login")
        self._sessions[session] = operator
        while len(self._sessions) > self._max_sessions:
            self._sessions.popitem(last=False)  # the oldest login is forgotten
        response.set_cookie(COOKIE, session, httponly=True, samesite="Strict", secure=secure, path="/")
        return operator

    def _new_operator(self, via: str) -> Operator:
        self._operators += 1
        return Operator(operator_id=f"operator-{self._operators}", via=via, since_s=time.time())


def _bearer(request: web.Request) -> str | None:
    scheme, _, value = request.headers.get("Authorization", "").partition(" ")
    return value.strip() if scheme.lower() == "bearer" and value.strip() else None


def url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host  # IPv6 literals are bracketed in URLs
