"""The console refuses other web sites and wants a login; the routers refuse the network in the clear.

A real console (aiohttp, in this process) on a Zenoh session shared with a witness that
serves the stop and task keys and listens to the IMU buttons, as the driver, the planner
and the teaching service do. An attacker's upgrade carries a stop, a button and a task
confirm right behind the handshake; the witness must see none of them. Real websockets,
real HTTP, real TLS, and headless Chromium for the browser cases.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import socket
import ssl
import struct
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import aiohttp
import pytest
from aiohttp import web

from common.keys import Keys
from common.messages import ImuButtons, Reply, StopRequest, TaskRequest
from common.node import Node, wait_for
from common.processes import free_port
from common.security.certs import make_certs
from common.zenoh_session import ZenohConfig, open_session
from local_site.console.access import COOKIE, CSP
from local_site.console.config import ConsoleConfig
from local_site.console.server import ACCESS_KEY, STATIC, Console
from tests.sites import farside

CHROMIUM = Path(os.environ.get("FARSIDE_CHROMIUM", "/usr/bin/chromium"))
ATTACK = (
    '{"type": "stop", "reason": "attacker"}',
    '{"type": "button", "name": "faster"}',
    '{"type": "task", "op": "confirm", "plan_id": "p1"}',
)
QUIET_S = 1.0  # what got through would have reached the witness well within this


@dataclass
class Witness:
    """What reached the services: every stop, task request and button press."""

    seen: list[str] = field(default_factory=list)

    def wait_for(self, what: str, timeout_s: float = 5.0) -> bool:
        return wait_for(lambda: any(what in s for s in self.seen), timeout_s)


@pytest.fixture(scope="module")
def zenoh_nodes() -> Iterator[tuple[Node, Witness]]:
    with (
        open_session(ZenohConfig(mode="peer")) as session,
        Node(session, keys=Keys(), site="local", name="console") as console_node,
        Node(session, keys=Keys(), site="remote", name="witness") as witness_node,
    ):
        witness, keys = Witness(), witness_node.keys

        def on_stop(msg: StopRequest) -> Reply:
            witness.seen.append(f"stop {msg.reason}")
            return Reply(ok=True, reason="witness stopped")

        def on_task(msg: TaskRequest) -> Reply:
            witness.seen.append(f"task {msg.op}")
            return Reply(ok=True, reason="witness task")

        witness_node.serve(keys.stop, StopRequest, on_stop)
        witness_node.serve(keys.planning_task, TaskRequest, on_task)
        witness_node.subscribe(keys.imu_buttons, ImuButtons, lambda m: witness.seen.append(f"button {m.pressed}"))
        yield console_node, witness


@contextmanager
def running_console(node: Node, **settings: object) -> Iterator[Console]:
    """A console serving on a free port until the block ends."""
    config = ConsoleConfig(port=0, cameras=("main",), **settings)
    stop, made = threading.Event(), []

    def serve() -> None:
        loop = asyncio.new_event_loop()
        made.append(Console(node, config, loop))
        loop.run_until_complete(made[0].serve(stop))
        loop.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    assert wait_for(lambda: made and made[0].url, 10.0), "the console did not start"
    try:
        yield made[0]
    finally:
        stop.set()
        thread.join(10.0)


@pytest.fixture(scope="module")
def console(zenoh_nodes: tuple[Node, Witness]) -> Iterator[Console]:
    with running_console(zenoh_nodes[0]) as c:
        yield c


@pytest.fixture
def witness(zenoh_nodes: tuple[Node, Witness]) -> Witness:
    zenoh_nodes[1].seen.clear()
    return zenoh_nodes[1]


def port_of(c: Console) -> int:
    return int(c.url.rsplit(":", 1)[1].strip("/"))


def origin_of(c: Console) -> str:
    return c.url.rstrip("/")


def refusals(c: Console, cause: str) -> int:
    return c.node.rejections.counts.get(f"{ACCESS_KEY}: {cause}", 0)


def ws_frame(text: str) -> bytes:
    """One masked text frame, as a client sends it (RFC 6455 section 5.2)."""
    payload, mask = text.encode(), os.urandom(4)
    size = bytes([0x80 | len(payload)]) if len(payload) < 126 else bytes([0x80 | 126]) + struct.pack("!H", len(payload))
    return b"\x81" + size + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def raw_upgrade(port: int, headers: dict[str, str], path: str = "/ws") -> bytes:
    """An upgrade with the attack's three requests written right behind it; what came back."""
    key = base64.b64encode(os.urandom(16)).decode()
    head = (
        f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
        + "".join(f"{k}: {v}\r\n" for k, v in headers.items())
        + "\r\n"
    )
    with socket.create_connection(("127.0.0.1", port), timeout=5.0) as s:
        s.sendall(head.encode() + b"".join(ws_frame(m) for m in ATTACK))
        s.settimeout(QUIET_S)
        answer = b""
        try:
            while chunk := s.recv(4096):
                answer += chunk
        except TimeoutError:
            pass
    return answer


def log_in(c: Console) -> str:
    """The session cookie a browser gets for the printed login URL."""

    async def go() -> str:
        async with aiohttp.ClientSession() as http:
            async with http.get(f"{c.url}?token={c.access.token}", allow_redirects=False) as r:
                assert r.status == 303 and r.headers["Location"] == "/"
                cookie = r.cookies[COOKIE]
                assert cookie["httponly"] and cookie["samesite"] == "Strict" and cookie["path"] == "/"
                return cookie.value

    return asyncio.run(go())


@pytest.mark.parametrize(
    "case, headers, cause",
    [
        ("foreign origin", {"Origin": "http://evil.example"}, "foreign origin"),
        (
            "foreign origin even with the token",
            {"Origin": "http://evil.example", "Authorization": "Bearer {token}"},
            "foreign origin",
        ),
        ("another port of this host", {"Origin": "http://127.0.0.1:1"}, "foreign origin"),
        ("no origin and no token", {}, "no token"),
        ("own origin, no session", {"Origin": "{origin}"}, "no session"),
        ("own origin, a forged session", {"Origin": "{origin}", "Cookie": f"{COOKIE}=forged"}, "no session"),
    ],
)
def test_an_upgrade_without_origin_and_session_is_refused_before_any_message(
    console: Console, witness: Witness, case: str, headers: dict, cause: str
):
    headers = {k: v.format(token=console.access.token, origin=origin_of(console)) for k, v in headers.items()}
    before = refusals(console, cause)
    answer = raw_upgrade(port_of(console), headers)
    assert answer.startswith(b"HTTP/1.1 403"), answer[:200]
    assert b"101 Switching" not in answer and b'"hello"' not in answer  # no websocket, no message read
    time.sleep(QUIET_S)
    assert witness.seen == [], f"{case}: the attack reached the services: {witness.seen}"
    assert refusals(console, cause) == before + 1


def test_a_stale_token_and_a_stale_session_are_refused(zenoh_nodes: tuple[Node, Witness], witness: Witness):
    node = zenoh_nodes[0]
    with running_console(node) as earlier:
        old_token, old_cookie = earlier.access.token, log_in(earlier)
    with running_console(node) as c:  # the console started again: a new token, no sessions
        assert c.access.token != old_token
        for headers, cause in (
            ({"Authorization": f"Bearer {old_token}"}, "bad token"),
            ({"Origin": origin_of(c), "Cookie": f"{COOKIE}={old_cookie}"}, "no session"),
        ):
            before = refusals(c, cause)  # counted on the node, which both consoles share
            answer = raw_upgrade(port_of(c), headers)
            assert answer.startswith(b"HTTP/1.1 403") and b"101 Switching" not in answer, answer[:200]
            assert refusals(c, cause) == before + 1
        answer = raw_upgrade(port_of(c), {}, path=f"/ws?token={old_token}")
        assert answer.startswith(b"HTTP/1.1 403") and b"stale" in answer
        time.sleep(QUIET_S)
        assert witness.seen == []


def test_the_logged_in_page_and_a_script_with_the_token_are_served(console: Console, witness: Witness):
    cookie = log_in(console)

    async def go() -> tuple[list[str], list[tuple[str, str]]]:
        got = []
        async with aiohttp.ClientSession(cookies={COOKIE: cookie}) as page, aiohttp.ClientSession() as script:
            async with (
                page.ws_connect(f"{console.url}ws", headers={"Origin": origin_of(console)}) as ws1,
                script.ws_connect(
                    f"{console.url}ws",  # a script: no Origin, no cookie, the token
                    headers={"Authorization": f"Bearer {console.access.token}"},
                ) as ws2,
            ):
                got += [(await ws1.receive_json(timeout=5.0))["type"], (await ws2.receive_json(timeout=5.0))["type"]]
                operators = sorted((p.operator.operator_id, p.operator.via) for p in list(console.pages))
                await ws1.send_str('{"type": "button", "name": "faster", "id": "1"}')
                await ws2.send_str('{"type": "stop", "reason": "script stop", "id": "2"}')
                while (msg := await ws2.receive_json(timeout=5.0))["type"] != "reply":
                    pass
                got.append(msg["replies"][0]["reason"])
        return got, operators

    got, operators = asyncio.run(go())
    assert got == ["hello", "hello", "witness stopped"]
    assert witness.wait_for("button ['faster']") and witness.wait_for("stop script stop")
    # Each login and each token connection is an operator of its own (a control lease binds there).
    assert len(operators) == 2 and operators[0][0] != operators[1][0]
    assert {via for _, via in operators} == {"login", "token"}


def test_the_printed_login_url_logs_in_and_the_page_has_security_headers(console: Console):
    assert console.url.startswith("http://127.0.0.1:") and console.access.token not in console.url

    async def go() -> tuple:
        # unsafe: aiohttp's client keeps no cookies of IP-address hosts unless told to (browsers do)
        async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as http:
            async with http.get(console.url) as r:
                login_status, login = r.status, await r.text()
            async with http.get(f"{console.url}?token={console.access.token}") as r:  # follows the 303
                page_status, page, headers = r.status, await r.text(), dict(r.headers)
            async with http.post(
                f"{console.url}login",
                data={"token": console.access.token},
                headers={"Origin": "http://evil.example"},
                allow_redirects=False,
            ) as r:
                forged = r.status
            async with http.post(
                f"{console.url}login",
                data={"token": "guess-guess-guess"},
                headers={"Origin": origin_of(console)},
                allow_redirects=False,
            ) as r:
                guessed = r.status, await r.text()
        return login_status, login, page_status, page, headers, forged, guessed

    login_status, login, page_status, page, headers, forged, guessed = asyncio.run(go())
    assert login_status == 200 and 'action="/login"' in login and "<script" not in login
    assert page_status == 200 and 'id="stop"' in page
    assert headers["Content-Security-Policy"] == CSP and "unsafe-inline" not in CSP and "frame-ancestors 'none'" in CSP
    assert headers["X-Frame-Options"] == "DENY" and headers["Referrer-Policy"] == "no-referrer"
    assert forged == 403 and guessed[0] == 403 and "wrong or stale token" in guessed[1]
    for html in STATIC.glob("*.html"):  # no inline script anywhere: every <script> loads a file
        text = html.read_text()
        assert text.count("<script") == text.count('<script src="/static/'), html


def test_a_token_file_is_the_password_and_must_be_owner_only(zenoh_nodes: tuple[Node, Witness], tmp_path: Path):
    token_file = tmp_path / "console.token"
    token_file.write_text("correct horse battery staple\n")
    token_file.chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        Console(zenoh_nodes[0], ConsoleConfig(token_file=str(token_file)), asyncio.new_event_loop())
    token_file.chmod(0o600)
    with running_console(zenoh_nodes[0], token_file=str(token_file)) as c:

        async def go() -> int:
            async with aiohttp.ClientSession() as http:
                async with http.post(
                    f"{c.url}login",
                    data={"token": "correct horse battery staple"},
                    headers={"Origin": origin_of(c)},
                    allow_redirects=False,
                ) as r:
                    return r.status

        assert asyncio.run(go()) == 303


def test_beyond_loopback_the_console_needs_https_and_serves_it(zenoh_nodes: tuple[Node, Witness], tmp_path: Path):
    with pytest.raises(ValueError, match="needs HTTPS"):
        ConsoleConfig(host="0.0.0.0")
    certs = make_certs(tmp_path / "certs", console_hosts=("ops.example",))
    with running_console(zenoh_nodes[0], host="0.0.0.0", tls_dir=str(certs.path)) as c:
        assert c.url.startswith("https://ops.example:")
        port = port_of(c)
        assert f"https://127.0.0.1:{port}" in c.access.origins and f"https://ops.example:{port}" in c.access.origins
        tls = ssl.create_default_context(cafile=str(certs.ca_certificate))

        async def go() -> tuple[str, str]:
            async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as http:
                url = f"https://127.0.0.1:{port}/"
                async with http.get(f"{url}?token={c.access.token}", ssl=tls, allow_redirects=False) as r:
                    cookie = r.cookies[COOKIE]
                async with http.ws_connect(
                    f"wss://127.0.0.1:{port}/ws", ssl=tls, headers={"Origin": f"https://127.0.0.1:{port}"}
                ) as ws:
                    return cookie["secure"], (await ws.receive_json(timeout=5.0))["type"]

        secure, first = asyncio.run(go())
        assert secure and first == "hello"
        answer = raw_upgrade(port, {"Origin": f"http://127.0.0.1:{port}"})  # plain HTTP to the TLS port
        assert b"101 Switching" not in answer


# --- the routers -----------------------------------------------------------------------------

EMPTY_SITE = 'site = "remote"\nrobot = "youbot"\n'


def test_a_router_listening_beyond_loopback_in_the_clear_is_refused(tmp_path: Path):
    site = tmp_path / "empty_remote.toml"
    site.write_text(EMPTY_SITE)
    port = free_port()
    for cmd in (
        ("remote", "--listen", f"tcp/0.0.0.0:{port}"),
        ("local", "--connect", "tcp/127.0.0.1:1", "--listen", f"tcp/0.0.0.0:{port}"),
    ):
        done = subprocess.run(farside(*cmd), capture_output=True, text=True, timeout=60)
        assert done.returncode == 2, done.stderr
        assert "beyond loopback" in done.stderr and "farside certs" in done.stderr and "--insecure" in done.stderr
    started = time.monotonic()
    proc = subprocess.Popen(
        farside("remote", "--config", str(site), "--listen", f"tcp/0.0.0.0:{port}", "--insecure"),
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        warned = ""
        while time.monotonic() - started < 60 and "listening in the clear" not in warned:
            warned += proc.stderr.readline()
        assert "WARNING" in warned and "--insecure" in warned
        assert wait_for(lambda: _accepts(port), 30.0), "--insecure: the router does not listen"  # as asked
    finally:
        proc.terminate()
        proc.wait(20)


def _accepts(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=1.0):
            return True
    except OSError:
        return False


# --- headless Chromium ------------------------------------------------------------------------

try:
    from playwright.sync_api import expect, sync_playwright
except ImportError:  # pragma: no cover - depends on the machine
    sync_playwright = None

EVIL_PAGE = """<!doctype html><title>cat pictures</title><script>
window.result = "pending";
const ws = new WebSocket("ws://127.0.0.1:%d/ws");
ws.onopen = () => { window.result = "open";
  for (const m of %s) ws.send(m); };
ws.onclose = () => { if (window.result === "pending") window.result = "refused"; };
</script>"""


@contextmanager
def evil_site(console_port: int) -> Iterator[str]:
    """Another origin on this host: an aiohttp server on another port with the attack page."""
    page = EVIL_PAGE % (console_port, json.dumps(list(ATTACK)))
    ready, stop, port = threading.Event(), threading.Event(), free_port()

    async def attack_page(_request: web.Request) -> web.Response:
        return web.Response(text=page, content_type="text/html")

    def serve() -> None:
        async def main() -> None:
            app = web.Application()
            app.router.add_get("/", attack_page)
            runner = web.AppRunner(app)
            await runner.setup()
            await web.TCPSite(runner, "127.0.0.1", port).start()
            ready.set()
            while not stop.is_set():
                await asyncio.sleep(0.05)
            await runner.cleanup()

        asyncio.run(main())

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    assert ready.wait(10.0)
    try:
        yield f"http://127.0.0.1:{port}/"
    finally:
        stop.set()
        thread.join(10.0)


@pytest.mark.skipif(
    sync_playwright is None or not CHROMIUM.exists(),
    reason=f"needs playwright and Chromium at {CHROMIUM} (apt-get install chromium)",
)
def test_in_chromium_the_console_page_works_and_another_sites_page_is_refused(console: Console, witness: Witness):
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
        try:
            context = browser.new_context()
            page = context.new_page()
            violations: list[str] = []
            page.on("console", lambda m: violations.append(m.text) if "Content Security Policy" in m.text else None)
            page.goto(f"{console.url}?token={console.access.token}")  # the printed login URL
            assert "token" not in page.url  # redirected: the token is not left in the address bar
            # A locator, not a string predicate: Playwright runs those with eval, which the CSP forbids.
            expect(page.locator("#connection")).to_have_text("connected", timeout=20_000)
            page.click("#stop")
            assert witness.wait_for("stop operator stop from the console")
            assert violations == []
            # The same browser, logged in (its cookie is same-site for another port of this
            # host), opens another site's page: only the Origin check stands in its way.
            witness.seen.clear()
            before = refusals(console, "foreign origin")
            with evil_site(port_of(console)) as evil:
                attacker = context.new_page()
                attacker.goto(evil)
                attacker.wait_for_function("window.result !== 'pending'", timeout=20_000)
                assert attacker.evaluate("window.result") == "refused"
            time.sleep(QUIET_S)
            assert witness.seen == []
            assert refusals(console, "foreign origin") == before + 1
        finally:
            browser.close()
