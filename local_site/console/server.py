"""Console service: the operator's web page on the local site.

Listens:   what ConsoleView lists (path, registration, camera info, arm, health, liveliness),
           and, while a page watches, camera/<cam>/color or teach/preview/<cam>.
Does:      serves the page (static/) and one websocket per page: state pushed at
           ``state_rate_hz``, the watched image as binary JPEG messages, and the page's
           requests, validated (inbound.py) and sent on as farside messages (actions.py);
           every answer, refusals included, goes back to the page that asked.
Publishes: imu/buttons (the console's start/stop/faster/slower), requests on teach/edit,
           teach/command, registration/run and stop; its figures in its health stats.
"""

from __future__ import annotations

import asyncio
import sys
import threading
from pathlib import Path

from aiohttp import WSMsgType, web

from common.messages import Reply
from common.node import Node
from common.service_main import run_service
from local_site.console.actions import Actions
from local_site.console.config import ConsoleConfig
from local_site.console.feeds import JpegFeed
from local_site.console.inbound import LAYERS, BadRequest, FrameAck, ServiceRequest, ViewChange, parse
from local_site.console.page import PageSession
from local_site.console.view import ConsoleView
from local_site.robot_client import RobotClient

STATIC = Path(__file__).parent / "static"
WS_KEY = "console/ws"  # how the page's rejected requests are counted in the health message


class Console:
    def __init__(self, node: Node, config: ConsoleConfig, loop: asyncio.AbstractEventLoop) -> None:
        self.node, self.config, self.loop = node, config, loop
        self.robot = RobotClient(node)
        self.view = ConsoleView(node, self.robot, cameras=config.cameras, health_stale_s=config.health_stale_s)
        self.actions = Actions(node, self.robot, config)
        keys = node.keys
        key = {"color": keys.camera_color, "preview": keys.teach_preview}
        self.feeds = {(cam, layer): JpegFeed(node, key[layer](cam), loop) for cam in config.cameras for layer in LAYERS}
        self.pages: set[PageSession] = set()
        self._requests: set[asyncio.Task] = set()  # requests waiting for their answers (the loop keeps only weak refs)
        self.url = ""

    # --- the web app ---------------------------------------------------------------------

    def app(self) -> web.Application:
        app = web.Application(client_max_size=self.config.max_request_bytes)
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_static("/static", STATIC)
        app.on_shutdown.append(self._close_pages)
        return app

    async def _index(self, _request: web.Request) -> web.FileResponse:
        return web.FileResponse(STATIC / "index.html")

    async def _websocket(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(max_msg_size=self.config.max_request_bytes, heartbeat=10.0)
        await ws.prepare(request)
        page = PageSession(ws, ack_timeout_s=self.config.frame_ack_timeout_s)
        self.pages.add(page)
        sender = asyncio.create_task(page.send_frames())
        try:
            await page.send_json({"type": "hello", "cameras": list(self.config.cameras), "layers": list(LAYERS)})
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
            await page.send_json({"type": "reply", "id": request.request_id, "kind": "view", "ok": True,
                                  "replies": [{"ok": True, "reason": f"watching {request.camera} {request.layer}"}]})
        else:
            task = asyncio.create_task(self._forward(page, request))  # the page may send more while this one waits
            self._requests.add(task)
            task.add_done_callback(self._requests.discard)

    async def _forward(self, page: PageSession, request: ServiceRequest) -> None:
        try:
            replies = await self.loop.run_in_executor(None, self.actions.run, request)
        except Exception as exc:  # e.g. the Zenoh session closing under it: the page still gets an answer
            self.node.log.exception("sending %s failed", request.kind)
            replies = [Reply(ok=False, reason=f"the console could not send the request: {exc}")]
        for r in replies:
            if not r.ok:
                self.node.log.info("%s refused: %s", request.kind, r.reason)
        await page.send_json({"type": "reply", "id": request.request_id, "kind": request.kind,
                              "ok": all(r.ok for r in replies),
                              "replies": [{"ok": r.ok, "reason": r.reason, "request_id": r.request_id}
                                          for r in replies]})

    async def _refuse(self, page: PageSession, exc: BadRequest) -> None:
        self.node.rejections.add(WS_KEY, str(exc), cause=exc.cause)
        await page.send_json({"type": "reply", "id": exc.request_id, "kind": "invalid", "ok": False,
                              "replies": [{"ok": False, "reason": f"console refused the request: {exc}"}]})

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
                out.update({"shown_fps": page.fps, "shown_latency_p50_ms": lat50, "shown_latency_p99_ms": lat99,
                            "behind_raw_p50_ms": behind50, "behind_raw_p99_ms": behind99,
                            "frames_shown": float(page.frames_shown)})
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
                await asyncio.gather(*(p.send_json(state) for p in list(self.pages)))

    async def serve(self, stop: threading.Event) -> None:
        runner = web.AppRunner(self.app(), access_log=None)  # no log line per request
        await runner.setup()
        try:
            await self._bind(runner, stop)
            pusher = asyncio.create_task(self._push_state(stop))
            while not stop.is_set():
                await asyncio.sleep(0.2)
            pusher.cancel()
        finally:
            await runner.cleanup()
            for feed in self.feeds.values():
                feed.close()

    async def _bind(self, runner: web.AppRunner, stop: threading.Event) -> None:
        """Listen on host:port; a busy port is retried (and said once), never a crash loop."""
        said = False
        while not stop.is_set():
            try:
                await web.TCPSite(runner, self.config.host, self.config.port).start()
            except OSError as exc:
                if not said:
                    self.node.log.warning("cannot listen on %s:%d (%s); retrying every %.0f s", self.config.host,
                                        self.config.port, exc, self.config.bind_retry_s)
                    said = True
                self.node.stats["http_listening"] = 0.0
                await asyncio.sleep(self.config.bind_retry_s)
                continue
            host, port = runner.addresses[0][:2]
            self.url = f"http://{host}:{port}/"
            self.node.stats["http_listening"] = 1.0
            self.node.stats["http_port"] = float(port)
            self.node.log.info("console at %s", self.url)
            print(f"farside console: {self.url}", flush=True)  # the operator's link, on the site's terminal
            return


def body(node: Node, config: ConsoleConfig, stop: threading.Event) -> None:
    async def main() -> None:
        await Console(node, config, asyncio.get_running_loop()).serve(stop)

    asyncio.run(main())


def main(argv: list[str] | None = None) -> int:
    return run_service(argv, config_type=ConsoleConfig, body=body, default_name="console", default_site="local")


if __name__ == "__main__":
    sys.exit(main())
