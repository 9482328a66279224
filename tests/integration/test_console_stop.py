"""STOP is never queued behind anything, and one page cannot starve another (issue 21).

In this process: a real console (aiohttp) and the real teaching service on one Zenoh
session, beside queryables standing for a hung registration service and for the driver
and the base answering STOP. Pages are real websockets (scripts with the session token).
With both sites: the real driver and base answer a STOP pressed while every worker of the
console and the teaching service's planning lane are busy.
"""

from __future__ import annotations

import asyncio
import json
import logging
import secrets
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import aiohttp
import numpy as np
import pytest

from common.keys import Keys
from common.messages import RegistrationRequest, Reply, StopRequest
from common.node import Node, wait_for
from common.processes import free_port
from common.zenoh_session import ZenohConfig, open_session
from local_site.robot_client import RobotClient
from local_site.teaching import program_io
from local_site.teaching.service import TeachingService
from local_site.teaching.taught_path import MAX_POINTS, TOOL_DOWN_WXYZ
from tests.sites import running_sites
from tests.integration.test_console_security import running_console
from tests.integration.test_teaching_jobs import ready_teaching, zigzag

HUNG_S = 20.0  # how long the stand-in registration service sits on each request


class Page:
    """One open console page: a websocket that sends requests and collects the answers."""

    def __init__(self, ws: aiohttp.ClientWebSocketResponse) -> None:
        self.ws = ws
        self.replies: dict[str, tuple[dict, float]] = {}  # request id -> (answer, monotonic arrival)
        self._reader = asyncio.create_task(self._read())

    async def _read(self) -> None:
        async for msg in self.ws:
            if msg.type == aiohttp.WSMsgType.TEXT:
                data = json.loads(msg.data)
                if data.get("type") == "reply":
                    self.replies[data["id"]] = (data, time.monotonic())

    async def send(self, request_id: str, **request: object) -> float:
        await self.ws.send_str(json.dumps({"id": request_id, **request}))
        return time.monotonic()

    async def answer(self, request_id: str, timeout_s: float) -> tuple[dict, float]:
        deadline = time.monotonic() + timeout_s
        while request_id not in self.replies:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no answer to {request_id} within {timeout_s} s")
            await asyncio.sleep(0.005)
        return self.replies[request_id]


async def open_pages(url: str, token: str, n: int, http: aiohttp.ClientSession) -> list[Page]:
    pages = []
    for _ in range(n):
        ws = await http.ws_connect(f"{url}ws", headers={"Authorization": f"Bearer {token}"}, heartbeat=None)
        pages.append(Page(ws))
    return pages


def stop_answers(answer: dict) -> list[str]:
    return sorted(r["reason"] for r in answer["replies"])


# --- in this process -------------------------------------------------------------------


@pytest.fixture
def local(tmp_path: Path) -> Iterator[tuple[Node, TeachingService, list[str]]]:
    """A console's node, the teaching service, a hung registration and the stop answerers."""
    stops: list[str] = []
    with open_session(ZenohConfig(mode="peer")) as session:
        keys = Keys(f"stop{time.time_ns() % 10**9}")
        with (
            Node(session, keys=keys, site="local", name="console") as console_node,
            Node(session, keys=keys, site="local", name="teaching") as teaching_node,
            Node(session, keys=keys, site="local", name="registration") as hung,
            Node(session, keys=keys, site="remote", name="driver") as driver,
            Node(session, keys=keys, site="remote", name="base") as base,
        ):
            lane = ThreadPoolExecutor(max_workers=32)
            hung.serve(
                keys.registration_run,
                RegistrationRequest,
                lambda _m: time.sleep(HUNG_S) or Reply(ok=False, reason="hung"),
                lane=lambda _m: lane,
            )
            for node, answer in ((driver, "arm holding"), (base, "base stopping")):
                node.serve(keys.stop, StopRequest, lambda m, a=answer: stops.append(a) or Reply(ok=True, reason=a))
            teaching = ready_teaching(teaching_node, files_dir=str(tmp_path / "files"))
            yield console_node, teaching, stops
            lane.shutdown(wait=False, cancel_futures=True)
            teaching.close()


def test_stop_is_answered_at_once_while_every_console_worker_waits_on_a_hung_service(local) -> None:
    node, teaching, stops = local
    with running_console(node) as console:

        async def go() -> tuple[float, float, list[str], list[str], int]:
            async with aiohttp.ClientSession() as http:
                busy = await open_pages(console.url, console.access.token, 3, http)
                for p, page in enumerate(busy):  # 3 pages x 4 in flight: more than the console's 8 workers
                    for i in range(console.config.page_max_in_flight):
                        await page.send(f"reg-{p}-{i}", type="register")
                await asyncio.sleep(0.5)
                held = sum(page.in_flight for page in console.pages)
                other = (await open_pages(console.url, console.access.token, 1, http))[0]
                sent = await other.send("stop-other", type="stop", reason="test stop")
                answer, at = await other.answer("stop-other", 5.0)
                sent_busy = await busy[0].send("stop-busy", type="stop", reason="test stop")
                answer_busy, at_busy = await busy[0].answer("stop-busy", 5.0)
                return at - sent, at_busy - sent_busy, stop_answers(answer), stop_answers(answer_busy), held

        waited_s, waited_busy_s, answers, answers_busy, held = asyncio.run(go())
    assert held >= console.config.request_workers, f"only {held} requests were waiting: the workers were not all busy"
    assert answers == answers_busy == ["arm holding", "base stopping"]
    # Before issue 21 a STOP here waited for a worker: HUNG_S. Its own threads answer it at
    # once; the bound is generous for a loaded CI host (the bench measures the real figure).
    assert waited_s < 2.0 and waited_busy_s < 2.0, (waited_s, waited_busy_s)


def test_a_flooding_page_is_throttled_alone_and_its_refusals_are_logged_once(local, caplog) -> None:
    node, teaching, _ = local
    with teaching._lock:
        teaching._accept(teaching.path.add(teaching.point_at_click("main", 350.0, 240.0)))
    with running_console(node) as console:

        async def go() -> tuple[list[dict], dict[str, int]]:
            async with aiohttp.ClientSession() as http:
                flood, operator = await open_pages(console.url, console.access.token, 2, http)
                caplog.clear()
                caplog.set_level(logging.INFO)
                good: list[dict] = []
                for k in range(2000):  # a bad edit every 5 ms for 10 s
                    await flood.send(f"bad-{k}", type="edit", op="delete", index=999)
                    if k % 100 == 0:  # the operator's own edits meanwhile: an identity reorder
                        await operator.send(f"good-{k}", type="edit", op="reorder", order=[0])
                    await asyncio.sleep(0.005)
                for k in range(0, 2000, 100):
                    good.append((await operator.answer(f"good-{k}", 10.0))[0])
                causes = {"rate": 0, "refused": 0}
                for answer, _ in flood.replies.values():
                    reason = answer["replies"][0]["reason"]
                    causes["rate" if "rate limit" in reason else "refused"] += 1
                return good, causes

        good, causes = asyncio.run(go())
        lines = [r for r in caplog.records if r.name.startswith("farside")]
    assert all(a["ok"] for a in good), [a["replies"][0]["reason"] for a in good if not a["ok"]]
    assert causes["rate"] > 1000 and causes["refused"] > 0  # throttled at the console, the rest refused by teaching
    assert len(lines) <= 5, [r.getMessage() for r in lines]  # one per cause, not one per refusal


# --- both sites ------------------------------------------------------------------------


def test_stop_from_the_page_holds_the_real_arm_and_stops_the_base_while_everything_is_busy(tmp_path: Path) -> None:
    files, port, token = tmp_path / "files", free_port(), secrets.token_urlsafe(32)
    files.mkdir()
    token_file = tmp_path / "console.token"
    token_file.write_text(token)
    token_file.chmod(0o600)
    program_io.save_json(
        files / "long.json", program_io.SavedPath(zigzag(MAX_POINTS), np.tile(TOOL_DOWN_WXYZ, (MAX_POINTS, 1)))
    )
    with running_sites(
        test_name="console_stop_test",
        local_args=(
            "--set",
            f"console.port={port}",
            "--set",
            f"console.token_file={token_file}",
            "--set",
            f"teaching.files_dir={files}",
        ),
    ) as sites:
        assert sites.wait_alive({"local/console", "local/teaching", "remote/driver", "remote/base"}, 90.0)
        robot = RobotClient(sites.node)
        assert robot.wait_arm_state(30.0) is not None
        url = f"http://127.0.0.1:{port}/"
        start = robot.arm_state.position_rad.copy()
        goal = start + np.array([0.4, 0.0, 0.0, 0.0, 0.0])  # a slow turn at the base joint, running when STOP comes

        async def go() -> tuple[float, list[str], float]:
            async with aiohttp.ClientSession() as http:
                await asyncio.sleep(0)
                assert wait_for(lambda: _serves(url), 60.0, period_s=0.5)
                pages = await open_pages(url, token, 4, http)
                await pages[0].send("load", type="teach", command="load", path="long.json")
                assert (await pages[0].answer("load", 30.0))[0]["ok"]
                for p, page in enumerate(pages):  # every page: its in-flight cap of plans and edits
                    for i in range(4):
                        await page.send(f"busy-{p}-{i}", type="teach", command="simulate" if i % 2 else "execute")
                _, started = robot.run_program(np.array([6.0]), goal[None, :])
                assert started.ok, started.reason
                assert wait_for(lambda: robot.arm_state.mode == "program", 5.0)
                robot.cmd_vel(0.2, 0.0, 0.0)  # the base is moving when STOP is pressed
                await asyncio.sleep(0.2)
                sent = await pages[-1].send("stop", type="stop", reason="test stop under load")
                answer, at = await pages[-1].answer("stop", 10.0)
                hold_at = time.monotonic() if wait_for(lambda: robot.arm_state.mode == "hold", 2.0) else float("inf")
                return at - sent, stop_answers(answer), hold_at - sent

        waited_s, answers, held_s = asyncio.run(go())
    assert any("arm holding" in a for a in answers) and any("base stopping" in a for a in answers), answers
    assert waited_s < 2.0 and held_s < 2.0, (waited_s, held_s)  # generous for CI; the figure is in the closing note
    print(f"STOP answered in {1000 * waited_s:.0f} ms, arm holding {1000 * held_s:.0f} ms after the click")


def _serves(url: str) -> bool:
    import urllib.request

    try:
        with urllib.request.urlopen(url, timeout=2.0) as r:
            return r.status == 200
    except OSError:
        return False
