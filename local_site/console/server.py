"""Console service: the operator's web page on the local site.

Listens:   what ConsoleView lists (path, registration, camera info, arm, health, liveliness),
           imu/attitude and imu/buttons (the device's clutch),
           and, while a page watches, camera/<cam>/color or teach/preview/<cam>.
Does:      serves the page (static/) to a logged-in browser of its own origin only (access.py:
           a login token, a session cookie, the Origin checked before the websocket upgrade,
           HTTPS with the site's certificates beyond loopback), and one websocket per page: state pushed at
           ``state_rate_hz``, the watched image as binary JPEG messages, and the page's
           requests, validated (inbound.py) and sent on as farside messages (actions.py);
           every answer, refusals included, goes back to the page that asked. Direct
           teleoperation (teleop.py): the held keys and jog buttons of the page holding the
           control lease stream as cmd_vel and arm targets, on a path of their own; so does
           the handheld device's attitude while its clutch is held (imu_live.py); the
           predictive display (predictive.py) is pushed to every page.
Publishes: imu/buttons (the console's start/stop/faster/slower), requests on teach/edit,
           teach/command, registration/run, arm/gripper and stop; base/cmd_vel and arm/target
           (teleoperation); its figures in its health stats.
"""

from __future__ import annotations

import asyncio
import itertools
import ssl
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from aiohttp import WSMsgType, web

from common.limits import TokenBucket
from common.messages import Reply
from common.node import Node
from common.security.certs import CertDir, host_names
from common.service_main import run_service
from local_site.console.access import SECURITY_HEADERS, Access, Refused, url_host
from local_site.console.actions import Actions
from local_site.console.config import LOOPBACK_HOSTS, ConsoleConfig
from local_site.console.feeds import JpegFeed
from local_site.console.imu_live import ImuLive
from local_site.console.inbound import (
    LAYERS,
    BadRequest,
    Control,
    FrameAck,
    ServiceRequest,
    TeleopInput,
    ViewChange,
    parse,
)
from local_site.console.page import PageSession
from local_site.console.predictive import PredictiveDisplay
from local_site.console.teleop import Outcome
from local_site.console.teleop import Teleop as TeleopService
from local_site.console.view import ConsoleView
from local_site.robot_client import RobotClient

STATIC = Path(__file__).parent / "static"
WS_KEY = "console/ws"  # how the page's rejected requests are counted in the health message
ACCESS_KEY = "console/access"  # how refused logins, origins and sessions are counted
WILDCARD_HOSTS = ("0.0.0.0", "::", "")


class Console:
    def __init__(self, node: Node, config: ConsoleConfig, loop: asyncio.AbstractEventLoop) -> None:
        self.node, self.config, self.loop = node, config, loop
        self.robot = RobotClient(node)
        self.view = ConsoleView(node, self.robot, cameras=config.cameras, health_stale_s=config.health_stale_s)
        self.actions = Actions(node, self.robot, config)
        self.teleop = TeleopService(node, self.robot, config, loop)
        self.predictive = PredictiveDisplay(self.view, self.teleop)
        self.imu_live = ImuLive(node, self.teleop, loop)  # the handheld device's clutch: the tool follows it
        self._predict_failed = False  # its failure is logged once, and the page's other feeds go on
        self._page_ids = itertools.count(1)
        keys = node.keys
        key = {"color": keys.camera_color, "preview": keys.teach_preview}
        self.feeds = {(cam, layer): JpegFeed(node, key[layer](cam), loop) for cam in config.cameras for layer in LAYERS}
        self.pages: set[PageSession] = set()
        self._requests: set[asyncio.Task] = set()  # requests waiting for their answers (the loop keeps only weak refs)
        # STOP has threads of its own: it never waits behind a Simulate or a flood holding
        # the shared workers. Both pools are bounded, and each page may hold only a few
        # requests in flight, so one page cannot take every worker.
        self._stop_pool = ThreadPoolExecutor(max_workers=config.stop_workers, thread_name_prefix="console-stop")
        self._pool = ThreadPoolExecutor(max_workers=config.request_workers, thread_name_prefix="console-request")
        self.access = Access.new(token_file=config.token_file, origins=config.origins, max_sessions=config.max_sessions)
        self.tls = _tls_context(config.tls_dir) if config.tls_dir else None
        self.url = ""  # without the token: safe to log and to show

    # --- the web app ---------------------------------------------------------------------

    def app(self) -> web.Application:
        app = web.Application(client_max_size=self.config.max_request_bytes)
        app.router.add_get("/", self._index)
        app.router.add_post("/login", self._login)
        app.router.add_get("/ws", self._websocket)
        app.router.add_static("/static", STATIC)
        app.on_response_prepare.append(_security_headers)
        app.on_shutdown.append(self._close_pages)
        return app

    async def _index(self, request: web.Request) -> web.StreamResponse:
        if "token" in request.query:  # the login URL the console printed
            return self._log_in(request, request.query["token"])
        if self.access.session_of(request) is None:
            return web.FileResponse(STATIC / "login.html")
        return web.FileResponse(STATIC / "index.html")

    async def _login(self, request: web.Request) -> web.StreamResponse:
        """The login form: the token (or the token file's password) typed in."""
        try:
            self.access.check_origin(request)  # a login posted by another site is refused too
        except Refused as exc:
            return self._refused(request, exc)
        form = await request.post()
        token = form.get("token")
        return self._log_in(request, token if isinstance(token, str) else "")

    def _log_in(self, request: web.Request, token: str) -> web.StreamResponse:
        if not self.access.token_ok(token):
            return self._refused(
                request,
                Refused(
                    "wrong or stale token: use the login URL the console printed at its last start", cause="bad token"
                ),
            )
        response = web.Response(status=303, headers={"Location": "/"})  # the token leaves the address bar
        operator = self.access.login(response, secure=self.tls is not None)
        self.node.log.info("%s logged in from %s", operator.operator_id, request.remote)
        return response

    def _refused(self, request: web.Request, exc: Refused) -> web.Response:
        """Refused before anything else is read: counted, logged once per cause, answered with why."""
        self.node.rejections.add(
            ACCESS_KEY, f"{exc} (from {request.remote}, {request.method} {request.path})", cause=exc.cause
        )
        response = web.Response(status=exc.status, text=f"farside console refused the request: {exc}\n")
        response.force_close()  # nothing more is read from a refused connection (e.g. frames sent behind it)
        return response

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        try:  # before the upgrade: a refused page never gets a websocket to send on
            operator = self.access.authorize(request)
        except Refused as exc:
            return self._refused(request, exc)
        ws = web.WebSocketResponse(max_msg_size=self.config.max_request_bytes, heartbeat=10.0)
        await ws.prepare(request)
        self.node.log.info("page of %s connected (%s)", operator.operator_id, operator.via)
        page = PageSession(
            ws,
            ack_timeout_s=self.config.frame_ack_timeout_s,
            budget=TokenBucket(self.config.page_rate_limit),
            teleop_budget=TokenBucket(self.config.teleop_rate_limit),
            operator=operator,
            page_id=next(self._page_ids),
        )
        self.pages.add(page)
        sender = asyncio.create_task(page.send_frames())
        try:
            await page.send_json(
                {
                    "type": "hello",
                    "cameras": list(self.config.cameras),
                    "layers": list(LAYERS),
                    "page": page.holder.label,
                    "teleop": self._teleop_settings(),
                }
            )
            await page.send_json(self.view.snapshot())
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    await self._on_text(page, msg.data)
                elif msg.type == WSMsgType.BINARY:
                    refused = BadRequest("binary messages are not requests; send JSON text", cause="binary")
                    await self._refuse(page, refused)
                elif msg.type == WSMsgType.ERROR:  # e.g. a message above max_msg_size: aiohttp closes the socket
                    self.node.rejections.add(WS_KEY, f"websocket error: {ws.exception()}", cause="websocket")
        finally:
            self.teleop.page_closed(page.holder)  # its held keys stop the base at once, not after the timeout
            sender.cancel()
            page.close()
            self.pages.discard(page)
        return ws

    async def _on_text(self, page: PageSession, text: str) -> None:
        try:
            request = parse(text, cameras=self.config.cameras, max_bytes=self.config.max_request_bytes)
        except BadRequest as exc:
            await self._refuse(page, exc)
            return
        if isinstance(request, FrameAck):
            page.on_ack(request)
        elif isinstance(request, ViewChange):
            page.watch((request.camera, request.layer), self.feeds[(request.camera, request.layer)])
            await page.send_json(
                {
                    "type": "reply",
                    "id": request.request_id,
                    "kind": "view",
                    "ok": True,
                    "replies": [{"ok": True, "reason": f"watching {request.camera} {request.layer}"}],
                }
            )
        elif isinstance(request, TeleopInput):  # streamed while held: never queued, newest wins
            await self._on_teleop(page, request)
        elif request.kind == "stop":  # never refused for the page's budget, never queued behind other work
            self.imu_live.end("STOP pressed: the arm holds", send=False)
            self.teleop.on_stop()
            self._start(page, request, self._stop_pool)
        elif request.kind == "gripper" and (reason := self.teleop.claim(page.holder)):
            await self._refuse(page, BadRequest(reason, cause="control", request_id=request.request_id))
        elif not page.budget.take():
            await self._refuse(
                page, BadRequest(page.budget.reason("this page"), cause="rate", request_id=request.request_id)
            )
        elif page.in_flight >= self.config.page_max_in_flight:
            await self._refuse(
                page,
                BadRequest(
                    f"{page.in_flight} requests of this page are still waiting for their answers; try again when one ends",
                    cause="busy",
                    request_id=request.request_id,
                ),
            )
        else:
            self._start(page, request, self._pool)

    async def _on_teleop(self, page: PageSession, request: TeleopInput) -> None:
        kind = type(request).__name__.lower()
        if page.teleop_budget.take():
            outcome = self.teleop.handle(page.holder, request)
        else:
            outcome = Outcome(False, page.teleop_budget.reason("this page's drive and jog stream"), "rate")
        if not outcome.ok:  # every refusal counted; logged once per cause
            self.node.rejections.add(WS_KEY, outcome.reason, cause=f"{kind} {outcome.cause}")
        if isinstance(request, Control) and request.op == "heartbeat":
            await page.send_json({"type": "heartbeat", **outcome.extra})
            return
        said = (kind, outcome.ok, outcome.reason)
        if isinstance(request, Control) or said != page.teleop_said:  # a stream's answer is said when it changes
            page.teleop_said = said
            await page.send_json(
                {
                    "type": "reply",
                    "id": request.request_id,
                    "kind": kind,
                    "ok": outcome.ok,
                    "replies": [{"ok": outcome.ok, "reason": outcome.reason}],
                }
            )

    def _teleop_settings(self) -> dict[str, float]:
        c = self.config
        return {
            "max_linear_m_s": c.drive_max_linear_m_s,
            "max_angular_rad_s": c.drive_max_angular_rad_s,
            "jog_joint_rad_s": c.jog_joint_rad_s,
            "jog_tool_m_s": c.jog_tool_m_s,
            "jog_tool_rad_s": c.jog_tool_rad_s,
            "control_timeout_s": c.control_timeout_s,
        }

    def _start(self, page: PageSession, request: ServiceRequest, pool: ThreadPoolExecutor) -> None:
        task = asyncio.create_task(self._forward(page, request, pool))  # the page may send more while this one waits
        self._requests.add(task)
        task.add_done_callback(self._requests.discard)

    async def _forward(self, page: PageSession, request: ServiceRequest, pool: ThreadPoolExecutor) -> None:
        page.in_flight += 1
        try:
            replies = await self.loop.run_in_executor(pool, self.actions.run, request)
        except Exception as exc:  # e.g. the Zenoh session closing under it: the page still gets an answer
            self.node.log.exception("sending %s failed", request.kind)
            replies = [Reply(ok=False, reason=f"the console could not send the request: {exc}")]
        finally:
            page.in_flight -= 1
        for r in replies:
            if not r.ok:  # counted, logged once per cause (the service that refused logs its own first one)
                self.node.rejections.add(WS_KEY, r.reason, cause=f"{request.kind} refused")
        await page.send_json(
            {
                "type": "reply",
                "id": request.request_id,
                "kind": request.kind,
                "ok": all(r.ok for r in replies),
                "replies": [{"ok": r.ok, "reason": r.reason, "request_id": r.request_id} for r in replies],
            }
        )

    async def _refuse(self, page: PageSession, exc: BadRequest) -> None:
        self.node.rejections.add(WS_KEY, str(exc), cause=exc.cause)
        await page.send_json(
            {
                "type": "reply",
                "id": exc.request_id,
                "kind": "invalid",
                "ok": False,
                "replies": [{"ok": False, "reason": f"console refused the request: {exc}"}],
            }
        )

    async def _close_pages(self, _app: web.Application) -> None:
        for page in list(self.pages):
            await page.ws.close()

    # --- running -------------------------------------------------------------------------

    def figures(self) -> dict[str, float]:
        """The pages' frame rate and latencies (the newest page that shows frames)."""
        out: dict[str, float] = {"pages": float(len(self.pages))}
        for page in self.pages:
            if page.frames_shown and page.view:
                lat50, lat99 = page.latency_ms.percentiles(50, 99)
                behind50, behind99 = page.behind_raw_ms.percentiles(50, 99)
                out.update(
                    {
                        "shown_fps": page.fps,
                        "shown_latency_p50_ms": lat50,
                        "shown_latency_p99_ms": lat99,
                        "behind_raw_p50_ms": behind50,
                        "behind_raw_p99_ms": behind99,
                        "frames_shown": float(page.frames_shown),
                    }
                )
                arrival50, arrival99 = self.feeds[page.view].arrival_latency_ms.percentiles(50, 99)
                out.update({"raw_latency_p50_ms": arrival50, "raw_latency_p99_ms": arrival99})
        return out

    async def _push_state(self, stop: threading.Event) -> None:
        period = 1.0 / self.config.state_rate_hz
        while not stop.is_set():
            await asyncio.sleep(period)
            figures = self.figures()
            self.node.stats.update(figures)
            if self.pages:
                state = {**self.view.snapshot(), "console": {k: round(v, 2) for k, v in figures.items()}}
                await asyncio.gather(
                    *(
                        p.send_json({**state, "control": {**self.teleop.status(p.holder), "imu": self.imu_live.status}})
                        for p in list(self.pages)
                    )
                )

    async def _push_prediction(self, stop: threading.Event) -> None:
        """The predictive display, to every page, faster than the state (it moves with the keys)."""
        period = 1.0 / self.config.predict_rate_hz
        while not stop.is_set():
            await asyncio.sleep(period)
            if not self.pages:
                continue
            try:
                prediction = self.predictive.snapshot()
            except Exception:
                if not self._predict_failed:
                    self.node.log.exception("predictive display failed")
                    self._predict_failed = True
                continue
            if prediction is not None:
                await asyncio.gather(*(p.send_json(prediction) for p in list(self.pages)))

    async def _watch_lease(self, stop: threading.Event) -> None:
        """A silent holder loses control within a tenth of the lease timeout."""
        while not stop.is_set():
            await asyncio.sleep(self.config.control_timeout_s / 10)
            self.teleop.tick()
            self.imu_live.tick(time.monotonic())

    async def serve(self, stop: threading.Event) -> None:
        runner = web.AppRunner(self.app(), access_log=None)  # no log line per request
        await runner.setup()
        try:
            await self._bind(runner, stop)
            tasks = [
                asyncio.create_task(self._push_state(stop)),
                asyncio.create_task(self._watch_lease(stop)),
                asyncio.create_task(self._push_prediction(stop)),
            ]
            while not stop.is_set():
                await asyncio.sleep(0.2)
            for task in tasks:
                task.cancel()
            self.teleop.let_go("the console is stopping")
        finally:
            await runner.cleanup()
            for feed in self.feeds.values():
                feed.close()
            for pool in (self._pool, self._stop_pool):
                pool.shutdown(wait=False, cancel_futures=True)

    async def _bind(self, runner: web.AppRunner, stop: threading.Event) -> None:
        """Listen on host:port; a busy port is retried (and said once), never a crash loop."""
        said = False
        while not stop.is_set():
            try:
                await web.TCPSite(runner, self.config.host, self.config.port, ssl_context=self.tls).start()
            except OSError as exc:
                if not said:
                    self.node.log.warning(
                        "cannot listen on %s:%d (%s); retrying every %.0f s",
                        self.config.host,
                        self.config.port,
                        exc,
                        self.config.bind_retry_s,
                    )
                    said = True
                self.node.stats["http_listening"] = 0.0
                await asyncio.sleep(self.config.bind_retry_s)
                continue
            port = runner.addresses[0][1]
            scheme, names = ("https" if self.tls else "http"), self._names()
            self.access.serving_at(scheme, names, port)
            self.url = f"{scheme}://{url_host(names[0])}:{port}/"
            self.node.stats["http_listening"] = 1.0
            self.node.stats["http_port"] = float(port)
            self.node.log.info("console at %s, accepting pages of %s", self.url, ", ".join(sorted(self.access.origins)))
            # The operator's link, on the site's terminal only (never in the log): it logs in.
            login = (
                f"{self.url} (log in with the token in {self.config.token_file})"
                if self.config.token_file
                else f"{self.url}?token={self.access.token}"
            )
            print(f"farside console: {login}", flush=True)
            return

    def _names(self) -> tuple[str, ...]:
        """The host names a browser may reach the console by; the first is the one printed."""
        host = self.config.host
        cert = host_names(CertDir(Path(self.config.tls_dir)).identity("console").certificate) if self.tls else ()
        if host in WILDCARD_HOSTS:  # every interface: the names in its certificate, and loopback
            remote = tuple(n for n in cert if n not in LOOPBACK_HOSTS)
            return tuple(dict.fromkeys((*remote, "127.0.0.1", "localhost", *cert)))
        if host in LOOPBACK_HOSTS:
            return tuple(dict.fromkeys((host, "127.0.0.1", "localhost")))
        return tuple(dict.fromkeys((host, *cert)))


def _tls_context(tls_dir: str) -> ssl.SSLContext:
    """HTTPS with the console identity of a `farside certs` directory (a missing file says so)."""
    identity = CertDir(Path(tls_dir)).identity("console")
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    context.load_cert_chain(identity.certificate, identity.private_key)
    return context


async def _security_headers(_request: web.Request, response: web.StreamResponse) -> None:
    response.headers.update(SECURITY_HEADERS)


class ConsoleService:
    """The console as a service process: its web server and Node on one asyncio loop."""

    def __init__(self, node: Node, config: ConsoleConfig) -> None:
        self.node, self.config = node, config

    def run(self, stop: threading.Event) -> None:
        async def serve() -> None:
            await Console(self.node, self.config, asyncio.get_running_loop()).serve(stop)

        asyncio.run(serve())


def main(argv: list[str] | None = None) -> int:
    return run_service(argv, ConsoleService, config_type=ConsoleConfig, default_name="console", default_site="local")


if __name__ == "__main__":
    sys.exit(main())
