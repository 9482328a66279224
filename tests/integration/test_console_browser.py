"""The operator console end to end: both sites, the console service and headless Chromium.

The browser does what a person does (clicks on the image, drags a point, presses buttons);
the test checks what the page shows and, through its own Zenoh client, what the robot did.
Only the test reads sim/truth, to know where the workpiece is in the image.
"""

from __future__ import annotations

import json
import os
import secrets
import threading
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from common.camera_model import PinholeIntrinsics, project
from common.messages import CameraInfo, ObjectList, PlannedRoute
from common.node import wait_for
from common.processes import free_port
from common.transforms import invert, transform_points
from local_site.robot_client import RobotClient
from local_site.scenarios.scoring import box_top_corners, inset_polygon_px
from local_site.scenarios.truth import TruthView
from tests.sites import Sites, children_of, running_sites, stop_process


CHROMIUM = Path(os.environ.get("FARSIDE_CHROMIUM", "/usr/bin/chromium"))
CONSOLE = "local/console"
PAGE_WAIT_MS = 30_000  # generous: two cores shared by both sites, the browser and the test
REGISTRATION_WAIT_MS = 150_000

try:
    from playwright.sync_api import Page, sync_playwright
except ImportError:  # pragma: no cover - depends on the machine
    sync_playwright = None


def _skip_reason() -> str | None:
    if sync_playwright is None:
        return "playwright is not installed (pip install playwright; no browser download needed)"
    if not CHROMIUM.exists():
        return f"no Chromium at {CHROMIUM} (apt-get install chromium, or set FARSIDE_CHROMIUM)"
    return None


@dataclass
class Console:
    sites: Sites
    page: Page
    process_id: int  # the console service's, started by the local site's supervisor
    robot: RobotClient
    truth: TruthView
    info: CameraInfo
    recording: Path  # where the local site saves its Rerun recording when it stops
    login_url: str  # the URL with the token: another browser context logs in as another operator
    first_point_mm: list[float] | None = None

    def pixel_to_page(self, u: float, v: float) -> tuple[float, float]:
        """Where on the page a person clicks to hit image pixel (u, v)."""
        self.page.locator("#overlay").scroll_into_view_if_needed()
        box = self.page.locator("#overlay").bounding_box()
        return (
            box["x"] + (u + 0.5) * box["width"] / self.info.width,
            box["y"] + (v + 0.5) * box["height"] / self.info.height,
        )

    def click_pixel(self, u: float, v: float) -> None:
        self.page.mouse.click(*self.pixel_to_page(u, v))

    def workpiece_pixels(self, inset_px: float = 5.0) -> np.ndarray:
        """The workpiece's top corners in the image, ``inset_px`` inside the face."""
        i = self.info
        intr = PinholeIntrinsics(i.width, i.height, i.fx, i.fy, i.cx, i.cy)
        box, half = self.truth.box_in_base("workpiece")
        corners = box_top_corners(box, half)
        return inset_polygon_px(
            project(intr, transform_points(invert(self.truth.base_from_camera("main")), corners)), inset_px
        )

    def points(self) -> int:
        return self.page.locator("#points tbody tr").count()

    def wait_points(self, n: int) -> None:
        self.page.wait_for_function(
            f"document.querySelectorAll('#points tbody tr').length === {n}", timeout=PAGE_WAIT_MS
        )

    def wait_answer(self, kind: str, text: str) -> str:
        """The newest answer of ``kind`` shown in the page once it contains ``text``."""
        js = f"""() => {{ const li = document.querySelector('#events li[data-kind="{kind}"]');
                         return li && li.textContent.includes({json.dumps(text)}) ? li.textContent : null; }}"""
        return self.page.wait_for_function(js, timeout=PAGE_WAIT_MS).json_value()

    def state(self, expr: str):
        return self.page.evaluate(f"() => window.farsideConsole.state && window.farsideConsole.state.{expr}")


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    # The local site's services log into a saved Rerun recording (checked by the last test).
    here = tmp_path_factory.mktemp("console")
    yield from logged_in_console(here, "--rerun", "save", str(here / "local.rrd"))


def logged_in_console(here: Path, *local_args: str) -> Iterator[Console]:
    """Both sites as deployed, the console on a port of this run's own, and a page logged in."""
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    recording, port, token = here / "local.rrd", free_port(), secrets.token_urlsafe(32)
    # The console's login token, known to the test: from an owner-only token file (its
    # printed login URL is checked in test_console_security.py).
    token_file = here / "console.token"
    token_file.write_text(token)
    token_file.chmod(0o600)
    yield from _console(
        recording,
        port,
        token,
        ("--set", f"console.port={port}", "--set", f"console.token_file={token_file}", *local_args),
    )


def _console_pid(sites: Sites) -> int | None:
    for pid in children_of(sites.processes["local"].pid):
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            if b"local_site.console.server" in f.read():
                return pid
    return None


def _console(recording: Path, port: int, token: str, local_args: tuple[str, ...]) -> Iterator[Console]:
    with running_sites(test_name="console_browser_test", local_args=local_args) as sites:
        url = f"http://127.0.0.1:{port}/"
        assert wait_for(lambda: _serves(url), 60.0, period_s=0.5), "the console does not serve its page"
        process_id = _console_pid(sites)
        assert process_id is not None
        node = sites.node
        infos: list[CameraInfo] = []
        node.subscribe(node.keys.camera_info("main"), CameraInfo, infos.append)
        robot, truth = RobotClient(node), TruthView(node)
        assert sites.wait_alive({"local/teaching", "local/registration", CONSOLE}, 60.0)
        assert wait_for(lambda: infos and robot.arm_state is not None, 30.0)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
            # Playwright evaluates the tests' string predicates with eval, which the console's
            # Content-Security-Policy forbids (as it should): the harness bypasses it here, and
            # test_console_security.py runs the page under its real policy.
            page = browser.new_page(viewport={"width": 1400, "height": 1000}, bypass_csp=True)
            page.goto(f"{url}?token={token}")  # the login URL: the page then holds a session cookie
            assert page.url == url  # redirected, the token gone from the address bar
            yield Console(sites, page, process_id, robot, truth, infos[-1], recording, f"{url}?token={token}")
            browser.close()


def _serves(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2.0) as r:
            return r.status == 200 and b"farside console" in r.read()
    except OSError:
        return False


def test_the_page_shows_the_live_image_and_who_is_alive(console: Console) -> None:
    page = console.page
    page.wait_for_function("window.farsideConsole.framesShown > 10", timeout=PAGE_WAIT_MS)
    for name in ("remote/driver", "remote/camera_main", "local/teaching", "local/monitor"):
        page.wait_for_selector(f'#services li[data-name="{name}"][data-alive="true"]', timeout=PAGE_WAIT_MS)
    # The monitor's link figures reach the page.
    page.wait_for_function("window.farsideConsole.state.link.cameras.main.fps > 0", timeout=PAGE_WAIT_MS)
    assert "STALE" not in page.locator("#link").inner_text()


def _register_once(console: Console) -> tuple[str, str]:
    """Press "Start registration": the service's answer, and the result the page then shows."""
    page, events = console.page, '#events li[data-kind="register"]'
    n, sent_ms = page.locator(events).count(), page.evaluate("Date.now()")
    page.click("#register")
    page.wait_for_function(f"document.querySelectorAll('{events}').length > {n}", timeout=PAGE_WAIT_MS)
    answer = page.locator(events).first.inner_text()
    if "refused" in answer:
        return answer, ""
    page.wait_for_function(
        f"(window.farsideConsole.state.cameras.main.registration || {{}}).stamp_ms > {sent_ms}",
        timeout=REGISTRATION_WAIT_MS,
    )
    return answer, page.locator('#registration div[data-camera="main"]').inner_text()


def test_registration_starts_from_the_page_and_its_result_is_shown(console: Console) -> None:
    deadline, attempts = time.monotonic() + 30.0, 0
    while True:
        answer, result = _register_once(console)
        # Just after start-up the service may lack its first arm state (it refuses to start);
        # on an overloaded machine the operator heartbeat can lapse, and the driver then holds
        # the arm mid-run (the run is refused with that reason): both are asked again.
        transient = ("refused" in answer and time.monotonic() < deadline) or (
            "operator silent" in result and attempts < 2
        )
        if not transient:
            break
        attempts += "operator silent" in result
        time.sleep(1.0)
    assert "started" in answer, answer
    assert "main: registered" in result, result  # else the service's reason for refusing


def test_a_click_on_the_image_becomes_a_taught_point_in_the_list_and_the_overlay(console: Console) -> None:
    page = console.page
    page.select_option("#layer", "preview")  # the teaching service's AR preview: its drawing of the points
    page.wait_for_function(
        "window.farsideConsole.lastFrame && window.farsideConsole.lastFrame.layer === 'preview'", timeout=PAGE_WAIT_MS
    )
    u, v = console.workpiece_pixels()[0]
    before = _red_pixels(page, u, v)
    console.click_pixel(u, v)
    console.wait_points(1)
    assert "add point 0" in console.wait_answer("edit", "ok")
    # The console's own overlay puts the point where it was clicked (projected from the base frame).
    page.wait_for_function("window.farsideConsole.state.path.points.length === 1", timeout=PAGE_WAIT_MS)
    px = console.state("path.points[0].pixels.main")
    assert px is not None and np.hypot(px[0] - u, px[1] - v) < 3.0, (px, u, v)
    console.first_point_mm = console.state("path.points[0].xyz_mm")
    # The AR preview draws it too: a red ring around the click appears in the image.
    assert wait_for(lambda: _red_pixels(page, u, v) > before + 8, 20.0, period_s=0.3), (before, _red_pixels(page, u, v))


def test_dragging_a_point_moves_it(console: Console) -> None:
    page = console.page
    assert console.points() == 1
    start = console.state("path.points[0]")
    u0, v0 = start["pixels"]["main"]
    u1, v1 = console.workpiece_pixels()[2]
    page.mouse.move(*console.pixel_to_page(u0, v0))
    page.mouse.down()
    page.mouse.move(*console.pixel_to_page(u1, v1), steps=8)
    page.mouse.up()
    assert "move point 0" in console.wait_answer("edit", "move")
    assert wait_for(
        lambda: np.linalg.norm(np.subtract(console.state("path.points[0].xyz_mm"), start["xyz_mm"])) > 20.0,
        10.0,
        period_s=0.2,
    )
    assert console.points() == 1
    px = console.state("path.points[0].pixels.main")
    assert np.hypot(px[0] - u1, px[1] - v1) < 3.0


def test_a_click_outside_the_workspace_shows_the_services_error(console: Console) -> None:
    page = console.page
    revision = console.state("path.revision")
    console.click_pixel(30.0, console.info.height - 30.0)  # the floor far behind the table
    answer = console.wait_answer("edit", "refused")
    assert "reach" in answer, answer
    assert "reach" in page.locator("#error").inner_text()
    assert page.locator("#error").is_visible()
    assert console.points() == 1 and console.state("path.revision") == revision


@pytest.mark.parametrize(
    "raw, why",
    [
        ('{"type": "edit", "op": "add", "u": ', "malformed JSON"),
        ('["edit"]', "JSON object"),
        ('{"type": "edit", "op": "add", "camera": "main", "u": "left", "v": 3}', "expected a number"),
        ('{"type": "warp"}', "is not one of"),
        (
            '{"type": "edit", "op": "add", "camera": "main", "u": -40.5, "v": 12}',
            "outside",
        ),  # the teaching service says
    ],
)
def test_bad_input_from_the_browser_gets_a_clear_error_and_changes_nothing(
    console: Console, raw: str, why: str
) -> None:
    page = console.page
    revision = console.state("path.revision")
    page.evaluate("raw => window.farsideConsole.ws.send(raw)", raw)
    page.wait_for_function(
        "why => document.querySelector('#error').textContent.includes(why)", arg=why, timeout=PAGE_WAIT_MS
    )
    assert _console_pid(console.sites) == console.process_id, "the console died and was restarted"
    assert page.locator("#connection").inner_text() == "connected"
    assert console.state("path.revision") == revision


def test_the_console_counts_what_it_refused(console: Console) -> None:
    assert wait_for(lambda: any(k.startswith("console/ws: json") for k in console.sites.rejected(CONSOLE)), 5.0), (
        console.sites.rejected(CONSOLE)
    )


def test_speed_buttons_and_delete(console: Console) -> None:
    page = console.page
    page.click('button[data-button="faster"]')
    page.wait_for_function("window.farsideConsole.state.path.speed_scale > 1.2", timeout=PAGE_WAIT_MS)
    page.click('button[data-button="slower"]')
    page.wait_for_function("Math.abs(window.farsideConsole.state.path.speed_scale - 1.0) < 1e-6", timeout=PAGE_WAIT_MS)
    u, v = console.workpiece_pixels()[1]
    console.click_pixel(u, v)
    console.wait_points(2)
    page.locator('#points tbody tr[data-index="1"] button.delete').click()
    console.wait_points(1)


def test_stop_halts_the_arm(console: Console) -> None:
    page, robot = console.page, console.robot
    u, v = console.workpiece_pixels()[3]
    console.click_pixel(u, v)
    console.wait_points(2)
    page.click('button[data-teach="execute"]')
    answer = console.wait_answer("teach", "")
    assert ": ok:" in answer, answer
    assert wait_for(lambda: robot.arm_state.mode == "program", 30.0, period_s=0.02), answer
    assert wait_for(lambda: float(np.max(np.abs(robot.arm_state.velocity_rad_s))) > 0.02, 10.0, period_s=0.02)
    program_id = robot.arm_state.program_id
    page.click("#stop")
    answer = console.wait_answer("stop", "")
    assert ": ok:" in answer, answer  # every replier (the driver and the base) agreed
    status = robot.wait_program(program_id, 10.0)
    assert status is not None and status.state == "aborted", status
    assert wait_for(lambda: float(np.max(np.abs(robot.arm_state.velocity_rad_s))) < 0.01, 10.0, period_s=0.05)
    held = robot.arm_state.position_rad.copy()
    assert not wait_for(lambda: np.max(np.abs(robot.arm_state.position_rad - held)) > 0.01, 1.5)
    assert robot.arm_state.mode == "hold"
    page.wait_for_function("window.farsideConsole.state.arm.mode === 'hold'", timeout=PAGE_WAIT_MS)


class PickPlaceData:
    """What perception and the planner publish in the pick-and-place world, published by the
    test in the standard scene (where perception finds no floor markers and publishes nothing,
    and the planner has no plan): objects where the scene's cubes really are, and a route.
    The requests go to the real planning service, whose answers the page must show."""

    def __init__(self, console: Console) -> None:
        node, truth = console.sites.node, console.truth.wait()
        base_from_world = invert(console.truth.world_from_base())
        names = [n for n in truth.body_names if n.startswith("object_")]
        world = np.array([truth.body_positions_m[truth.body_names.index(n)] for n in names])
        plate_in_base = console.truth.box_in_base("workpiece")[0][:3, 3]  # the place target, as a "box"
        plate_in_world = transform_points(invert(base_from_world), plate_in_base[None])[0]
        ids = list(range(1, len(names) + 1)) + [9]
        labels = [n.split("_", 1)[1] + " cube" for n in names] + ["box"]
        in_base = np.vstack([transform_points(base_from_world, world), plate_in_base])
        self.objects = ObjectList(
            camera="main",
            ids=ids,
            labels=labels,
            positions_in_base_m=in_base,
            positions_in_world_m=np.vstack([world, plate_in_world]),
            hits=[10] * len(ids),
        )
        self.route = PlannedRoute(
            plan_id="plan-1",
            algorithm="astar",
            waypoints_xy_m=np.array([[0.0, 0.0], [-0.5, 0.4], [-0.5, 1.0], [0.2, 1.2]]),
            headings_rad=np.zeros(3),
            via_xy_m=np.array([[-0.5, 0.4], [-0.5, 1.0]]),
            stand_xy_m=np.array([0.2, 1.2]),
            length_m=2.0,
            revision=1,
        )
        self._objects_out = node.publisher(node.keys.perception_objects)
        self._route_out = node.publisher(node.keys.planning_route)
        self._stop = threading.Event()
        threading.Thread(target=self._publish, daemon=True).start()

    def _publish(self) -> None:
        while not self._stop.wait(0.5):
            self._objects_out.put(self.objects)
            self._route_out.put(self.route)

    def close(self) -> None:
        self._stop.set()


@pytest.fixture(scope="module")
def pick_place(console: Console) -> Iterator[PickPlaceData]:
    if not console.sites.wait_alive({"local/planning"}, 30.0):
        pytest.skip("no planning service in deploy/local_site.toml to answer the pick-and-place requests")
    data = PickPlaceData(console)
    yield data
    data.close()


def _last_sent(console: Console, kind: str) -> dict:
    return console.page.evaluate(f"() => window.farsideConsole.sent.filter(r => r.type === '{kind}').at(-1)")


def test_objects_are_selected_in_the_image_and_sent_for_pick_and_place(
    console: Console, pick_place: PickPlaceData
) -> None:
    page = console.page
    page.click("#task-plan")  # nothing selected yet: the console refuses before anything is sent
    assert "select 1..16 objects" in console.wait_answer("invalid", "object_ids")
    page.select_option("#click-mode", "select")
    page.wait_for_function("window.farsideConsole.state.task.objects.length === 4", timeout=PAGE_WAIT_MS)
    px = console.state("task.objects[0].pixels.main")
    if px is None:
        pytest.skip("needs the camera registered by test_registration_starts_from_the_page_and_its_result_is_shown")
    assert 0 <= px[0] < console.info.width and 0 <= px[1] < console.info.height, px
    console.click_pixel(*px)
    page.wait_for_selector('#objects tr[data-id="1"] input:checked', timeout=PAGE_WAIT_MS)
    assert page.locator("#box").input_value() == "9"  # the object labelled "box" is the place target
    page.click("#task-plan")
    answer = console.wait_answer("task", "refused")  # the planner has no floor map in this scene: it says so
    assert "floor map" in answer, answer
    assert "floor map" in page.locator("#error").inner_text()
    sent = _last_sent(console, "task")
    assert (sent["op"], sent["object_ids"], sent["box_id"], sent["algorithm"]) == ("plan", [1], 9, "astar")
    page.select_option("#click-mode", "teach")


def test_dragging_a_route_via_point_sends_the_edit(console: Console, pick_place: PickPlaceData) -> None:
    page = console.page
    page.wait_for_function("window.farsideConsole.state.task.route !== null", timeout=PAGE_WAIT_MS)
    page.locator("#map").scroll_into_view_if_needed()  # a person scrolls to the map too
    start = page.evaluate("() => window.farsideConsole.mapPixel(-0.5, 0.4)")
    end = page.evaluate("() => window.farsideConsole.mapPixel(-0.8, 0.7)")
    page.mouse.move(*start)
    page.mouse.down()
    page.mouse.move(*end, steps=8)
    page.mouse.up()
    sent = _last_sent(console, "task")
    assert sent is not None and sent["op"] == "edit", sent
    answer = console.wait_answer("task", "plan-1")  # the real planner knows no such plan: it says so
    assert "no plan plan-1 to edit" in answer, answer
    sent = _last_sent(console, "task")
    assert (sent["op"], sent["edit_op"], sent["index"], sent["plan_id"]) == ("edit", "move", 0, "plan-1")
    assert np.linalg.norm(np.subtract(sent["xy_m"], [-0.8, 0.7])) < 0.05, sent


def test_console_frame_rate_and_latency_behind_the_raw_stream(console: Console) -> None:
    """Reported, not judged by speed: the page shows frames, and the figures are consistent."""
    page = console.page
    page.select_option("#layer", "color")
    page.wait_for_function("window.farsideConsole.lastFrame.layer === 'color'", timeout=PAGE_WAIT_MS)
    time.sleep(10.0)  # a window of frames to measure over
    figures = console.state("console")
    link = console.state("link.cameras.main")
    print(f"\nconsole: {figures}\nmonitor (raw stream at the local site): {link}")
    if os.environ.get("FARSIDE_CONSOLE_SCREENSHOT"):  # a picture of the page, for people reviewing it
        page.screenshot(path=os.environ["FARSIDE_CONSOLE_SCREENSHOT"], full_page=True)
    assert figures["shown_fps"] > 0 and figures["frames_shown"] > 0
    # Latency to the page counts from the same capture as the raw stream's: never less than it.
    assert figures["shown_latency_p50_ms"] >= figures["raw_latency_p50_ms"]
    assert figures["behind_raw_p50_ms"] >= 0


def test_the_taught_points_are_in_the_recording(console: Console) -> None:
    """Last: stops the local site, which merges its services' parts into one recording."""
    from rerun.chunk import RrdReader

    if console.first_point_mm is None:
        pytest.skip("needs the point of test_a_click_on_the_image_becomes_a_taught_point_in_the_list_and_the_overlay")
    final_mm = [p["xyz_mm"] for p in console.state("path.points")]
    stop_process(console.sites.processes["local"])
    assert console.recording.exists(), "the local site saved no recording"
    logged: list[np.ndarray] = []
    for chunk in RrdReader(str(console.recording)).store().stream():
        if chunk.entity_path == "/world/base/teach/taught":
            batch = chunk.to_record_batch()
            rows = batch.column("Points3D:positions").to_pylist()
            logged += [np.array(p, float).reshape(-1, 3) * 1000 for p in rows if p]
    assert any(len(p) == 1 and np.allclose(p[0], console.first_point_mm, atol=0.5) for p in logged), (
        f"the first click's point {console.first_point_mm} is not in the recording ({len(logged)} rows)"
    )
    assert any(len(p) == len(final_mm) and np.allclose(p, final_mm, atol=0.5) for p in logged), (
        f"the final path {final_mm} is not in the recording"
    )


def _red_pixels(page: Page, u: float, v: float, radius_px: int = 9) -> int:
    """Strongly red pixels (the AR preview's taught-point ring) around (u, v) in the shown image."""
    return page.evaluate(
        """([u, v, r]) => {
        const c = document.getElementById('image');
        const d = c.getContext('2d').getImageData(Math.round(u) - r, Math.round(v) - r, 2 * r + 1, 2 * r + 1).data;
        let n = 0;
        for (let i = 0; i < d.length; i += 4) if (d[i] > 180 && d[i + 1] < 110 && d[i + 2] < 110) n++;
        return n; }""",
        [u, v, radius_px],
    )
