"""Direct teleoperation through the page, in headless Chromium, against both sites running
for real: held keys drive the base, release, a lost focus or a hidden page stop it, the
on-screen joystick drives and stops, a joint jog moves the arm and stops at the limit with
the reason shown, the tool jogs in the base and the tool frame and refuses past the reach
with the reason shown, one page at a time holds control, STOP works from either page, and
the predictive display leads the odometry and is drawn where the base is in the image. The
test reads the robot through its own Zenoh client (odometry, arm state, and every cmd_vel
the console sends).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest

from common.camera_model import PinholeIntrinsics, project
from common.messages import RegistrationResult, Twist
from common.node import wait_for
from common.robot_model import ARM_LIMITS_RAD, ArmKinematics
from common.transforms import invert, transform_points
from local_site.console.predict import footprint_in_odom
from tests.integration.test_console_browser import PAGE_WAIT_MS, Console, Page, logged_in_console


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


BASE_LINEAR_LIMIT_M_S, BASE_ACCEL_LIMIT_M_S2 = 0.8, 0.5  # seed 002; the base's own limits
LEASE_S, HEARTBEAT_S = 1.0, 0.25  # the console's control lease; static/teleop.js HEARTBEAT_MS


@dataclass
class CmdVelLog:
    """Every cmd_vel on the wire, stamped on arrival at the test."""

    seen: list[tuple[float, Twist]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, msg: Twist) -> None:
        with self.lock:
            self.seen.append((time.monotonic(), msg))

    def zero_after(self, t_s: float) -> float | None:
        """When the first all-zero cmd_vel after ``t_s`` arrived, if one did."""
        with self.lock:
            return next((at for at, m in self.seen if at >= t_s and not (m.vx_m_s or m.vy_m_s or m.wz_rad_s)), None)

    def moving_after(self, t_s: float) -> int:
        with self.lock:
            return sum(1 for at, m in self.seen if at >= t_s and (m.vx_m_s or m.vy_m_s or m.wz_rad_s))


@dataclass
class Teleop:
    console: Console
    second: Page  # another browser context: another login, another operator
    cmd_vel: CmdVelLog
    imu_port: int  # where the local site's MAVLink bridge listens (udpin)

    @property
    def robot(self):
        return self.console.robot

    def pose(self) -> np.ndarray:
        o = self.robot.odom
        return np.array([o.x_m, o.y_m, o.yaw_rad])

    def at_rest(self) -> bool:
        """Told to stand still, and standing still (the wheels' measured twist)."""
        o = self.robot.odom
        return not np.any(np.abs(o.commanded) > 1e-6) and max(abs(o.vx_m_s), abs(o.vy_m_s), abs(o.wz_rad_s)) < 0.005


def _page_for(console: Console) -> Page:
    context = console.page.context.browser.new_context(viewport={"width": 1400, "height": 1000}, bypass_csp=True)
    page = context.new_page()
    page.goto(console.login_url)
    page.wait_for_function("window.farsideConsole.state && window.farsideConsole.teleop.limits", timeout=PAGE_WAIT_MS)
    return page


@pytest.fixture(scope="module")
def teleop(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Teleop]:
    imu_port = free_udp_port()
    for console in logged_in_console(
        tmp_path_factory.mktemp("teleop"), "--set", f"imu_bridge.device=udpin:127.0.0.1:{imu_port}"
    ):
        log = CmdVelLog()
        node = console.sites.node
        node.subscribe(node.keys.base_cmd_vel, Twist, log.add)
        assert wait_for(lambda: console.robot.odom is not None, 30.0)
        console.page.wait_for_function(
            "window.farsideConsole.state && window.farsideConsole.teleop.limits", timeout=PAGE_WAIT_MS
        )
        yield Teleop(console, _page_for(console), log, imu_port)


def _focus(page: Page) -> None:
    page.locator("h1").click()  # the page has the keyboard (not the speed slider)


def _answer(page: Page, text: str) -> str:
    js = "text => { const a = document.querySelector('#teleop-answer'); return a.textContent.includes(text) && a.textContent; }"
    return page.wait_for_function(js, arg=text, timeout=PAGE_WAIT_MS).json_value()


def _hold_until_moved(t: Teleop, page: Page, key: str, metres: float) -> np.ndarray:
    start = t.pose()
    _focus(page)
    page.keyboard.down(key)
    assert wait_for(lambda: np.hypot(*(t.pose() - start)[:2]) > metres, 15.0, period_s=0.01), (
        start,
        t.pose(),
        page.locator("#teleop-answer").inner_text(),
    )
    return start


def _zero_applied(t: Teleop, since_ns: int, out: list[int]) -> bool:
    """The base applies a zero cmd_vel sent after ``since_ns``: its odometry's stamp, in ``out``."""
    o = t.robot.odom
    with t.cmd_vel.lock:
        zero = next(
            (m for _, m in t.cmd_vel.seen if m.stamp_ns >= since_ns and not (m.vx_m_s or m.vy_m_s or m.wz_rad_s)), None
        )
    if zero is None or o.cmd_vel_stamp_ns < zero.stamp_ns:
        return False
    out.append(o.stamp_ns)
    return True


def _assert_stopped(t: Teleop, since_s: float) -> float:
    """The console sent a zero at once (not left to the base's timeout), and the base came to
    rest; returns when the zero arrived at the test's client."""
    assert wait_for(lambda: t.cmd_vel.zero_after(since_s) is not None, 5.0, period_s=0.005)
    assert wait_for(t.at_rest, 5.0, period_s=0.01)  # 0.24 m/s at 0.5 m/s² takes 0.5 s
    rest = t.pose()
    time.sleep(0.3)
    assert np.hypot(*(t.pose() - rest)[:2]) < 0.003 and t.at_rest()
    return t.cmd_vel.zero_after(since_s)


def test_a_held_key_drives_the_base_within_its_limits_and_release_stops_it(teleop: Teleop) -> None:
    t, page = teleop, teleop.console.page
    samples: list[tuple[float, np.ndarray]] = []
    start = _hold_until_moved(t, page, "s", 0.05)  # backwards: the table is in front
    for _ in range(30):  # 0.3 s of the applied twist
        samples.append((t.robot.odom.sim_time_s, np.array(t.robot.odom.commanded)))
        time.sleep(0.01)
    assert t.pose()[0] < start[0] - 0.04  # it went backwards
    released, released_ns = time.monotonic(), time.time_ns()
    page.keyboard.up("s")
    applied: list[int] = []  # the first odometry whose cmd_vel in force is the zero sent after the key up
    wait_for(lambda: _zero_applied(t, released_ns, applied), 5.0, period_s=0.002)
    latency_s = _assert_stopped(t, released) - released
    print(
        f"\nkey up -> zero cmd_vel at the test's client: {1000 * latency_s:.0f} ms; "
        f"-> applied by the base: {(applied[0] - released_ns) / 1e6 if applied else float('nan'):.0f} ms (one host's clock)"
    )
    speeds = np.array([np.hypot(*c[:2]) for _, c in samples])
    assert speeds.max() <= 0.3 * BASE_LINEAR_LIMIT_M_S + 1e-6  # the page's default 30 % speed scale
    page.wait_for_selector('#control-status[data-mine="true"]', timeout=PAGE_WAIT_MS)  # the key took control


def test_losing_focus_or_being_hidden_stops_the_base(teleop: Teleop) -> None:
    t, page = teleop, teleop.console.page
    _hold_until_moved(t, page, "a", 0.03)
    lost = time.monotonic()
    page.evaluate("window.dispatchEvent(new Event('blur'))")  # the operator clicked another window
    _assert_stopped(t, lost)
    assert t.cmd_vel.moving_after(lost + 0.2) == 0  # the key is still down, but nothing more is sent
    page.keyboard.up("a")
    _hold_until_moved(t, page, "d", 0.03)
    hidden = time.monotonic()
    page.evaluate("""() => { Object.defineProperty(document, 'visibilityState', {value: 'hidden', configurable: true});
                             document.dispatchEvent(new Event('visibilitychange')); }""")
    _assert_stopped(t, hidden)
    page.evaluate("() => { delete document.visibilityState; }")  # visible again (the prototype's getter)
    page.keyboard.up("d")
    beats = page.evaluate("window.farsideConsole.teleop.heartbeats")  # visible: its heartbeats resume
    page.wait_for_function(f"window.farsideConsole.teleop.heartbeats > {beats} + 2", timeout=PAGE_WAIT_MS)


def test_the_on_screen_joystick_drives_and_letting_go_stops(teleop: Teleop) -> None:
    t, page = teleop, teleop.console.page
    stick = page.locator("#joystick")
    stick.scroll_into_view_if_needed()
    box = stick.bounding_box()
    centre = (box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    before = t.pose()
    page.mouse.move(*centre)
    page.mouse.down()
    page.mouse.move(centre[0], centre[1] + 0.8 * box["height"] / 2, steps=4)  # pulled down: backwards
    back = lambda: -(np.cos(before[2]) * (t.pose()[0] - before[0]) + np.sin(before[2]) * (t.pose()[1] - before[1]))  # noqa: E731
    assert wait_for(lambda: back() > 0.03, 15.0, period_s=0.01), (
        before,
        t.pose(),
        page.locator("#teleop-answer").inner_text(),
    )
    let_go = time.monotonic()
    page.mouse.up()
    _assert_stopped(t, let_go)
    with t.cmd_vel.lock:
        late = [(round(at - let_go, 3), m.vx_m_s, m.vy_m_s) for at, m in t.cmd_vel.seen if at >= let_go - 0.3]
    assert t.cmd_vel.moving_after(let_go + 0.2) == 0, late


def _jog_until(t: Teleop, page: Page, jog: str, done, timeout_s: float = 15.0) -> None:
    button = page.locator(f'button[data-jog="{jog}"]')
    button.scroll_into_view_if_needed()
    button.hover()
    page.mouse.down()
    try:
        assert wait_for(done, timeout_s, period_s=0.02), (
            jog,
            t.robot.arm_state.position_rad,
            t.robot.arm_state.mode,
            page.locator("#teleop-answer").inner_text(),
        )
    finally:
        page.mouse.up()


def test_a_joint_jog_moves_the_arm_and_stops_at_the_limit_with_the_reason(teleop: Teleop) -> None:
    t, page = teleop, teleop.console.page
    page.evaluate("() => { const s = document.getElementById('speed-scale'); s.value = 100; }")
    start = t.robot.arm_state.position_rad.copy()
    lower = ARM_LIMITS_RAD[1, 0]
    button = page.locator('button[data-jog="joint:1:-1"]')  # joint 2 back: nothing behind the arm
    button.scroll_into_view_if_needed()
    button.hover()
    page.mouse.down()
    assert wait_for(lambda: t.robot.arm_state.position_rad[1] < start[1] - 0.1, 15.0, period_s=0.02)
    assert t.robot.arm_state.mode == "streaming"
    answer = _answer(page, "limit")  # held on past the limit
    page.mouse.up()
    assert f"joint 2 at its lower limit ({lower:.3f} rad)" in answer, answer
    assert "joint 2 at its lower limit" in page.locator("#error").inner_text()
    assert wait_for(lambda: abs(t.robot.arm_state.position_rad[1] - lower) < 0.02, 10.0), t.robot.arm_state.position_rad
    others = np.delete(t.robot.arm_state.position_rad - start, 1)
    assert np.max(np.abs(others)) < 0.02  # only joint 2 moved
    assert wait_for(lambda: t.robot.arm_state.mode == "hold", 5.0)  # targets stopped: the driver holds
    # The console never sent a target past the limit (one expired on a loaded host is not a refusal).
    assert not any(k.endswith("arm/target: refused") for k in t.console.sites.rejected("remote/driver")), (
        t.console.sites.rejected("remote/driver")
    )
    # Back off the limit (the other direction is allowed), and the gripper from its buttons.
    back = page.locator('button[data-jog="joint:1:1"]')
    back.hover()
    page.mouse.down()
    assert wait_for(lambda: t.robot.arm_state.position_rad[1] > lower + 0.2, 10.0, period_s=0.02)
    page.mouse.up()
    page.click('button[data-gripper="close"]')
    assert wait_for(lambda: t.robot.arm_state.gripper_target_m == 0.0, 10.0)
    page.evaluate("() => { document.getElementById('speed-scale').value = 30; }")


def test_the_tool_jogs_in_the_base_and_the_tool_frame_and_stops_past_the_reach_with_the_reason(teleop: Teleop) -> None:
    t, page = teleop, teleop.console.page
    page.evaluate("() => { document.getElementById('speed-scale').value = 100; }")
    q = lambda: t.robot.arm_state.position_rad  # noqa: E731
    # Bent into a working pose first (straight up is singular for a tool jog).
    _jog_until(t, page, "joint:1:1", lambda: q()[1] > 0.5)
    _jog_until(t, page, "joint:2:1", lambda: q()[2] > 0.9)
    _jog_until(t, page, "joint:3:1", lambda: q()[3] > 0.7)
    assert wait_for(lambda: t.robot.arm_state.mode == "hold", 5.0)
    kin = ArmKinematics()
    ee = lambda: kin.frame_in_base(q(), "ee")  # noqa: E731
    start = ee()
    _jog_until(t, page, "cart:2:1", lambda: ee()[2, 3] > start[2, 3] + 0.03)  # base frame: up
    assert wait_for(lambda: t.robot.arm_state.mode == "hold", 5.0)
    moved = ee()[:3, 3] - start[:3, 3]
    # Up, not along the tool's axes (at this pose the approach is ~45° from vertical). The
    # measured arm, not the targets: on a loaded host it tracks them late and a starved page
    # restarts the jog from where the arm is, so the path bends by a centimetre or two.
    assert moved[2] > 0.03 and np.hypot(moved[0], moved[1]) < 0.75 * moved[2], moved
    page.select_option("#tool-frame", "tool")
    start = ee()
    approach = start[:3, 2]  # the tool frame's z: out of the gripper
    _jog_until(t, page, "cart:2:-1", lambda: float((ee()[:3, 3] - start[:3, 3]) @ approach) < -0.03)  # pulled back
    assert wait_for(lambda: t.robot.arm_state.mode == "hold", 5.0)
    moved = ee()[:3, 3] - start[:3, 3]
    along = float(moved @ approach)
    assert along < -0.03 and np.linalg.norm(moved - along * approach) < 0.75 * abs(along), (moved, approach)
    # Forward in the base frame until the arm cannot follow: it stops there and the page says why.
    page.select_option("#tool-frame", "base")
    button = page.locator('button[data-jog="cart:0:1"]')
    button.hover()
    page.mouse.down()
    try:
        answer = _answer(page, "tool jog stopped")
    finally:
        page.mouse.up()
    assert "tool jog stopped" in page.locator("#error").inner_text(), answer
    position = q()
    assert np.all(position >= ARM_LIMITS_RAD[:, 0] - 1e-3) and np.all(position <= ARM_LIMITS_RAD[:, 1] + 1e-3)
    assert not any(k.endswith("arm/target: refused") for k in t.console.sites.rejected("remote/driver"))
    page.evaluate("() => { document.getElementById('speed-scale').value = 30; }")


def test_a_second_page_watches_until_control_is_released_or_lapses(teleop: Teleop) -> None:
    t, first, second = teleop, teleop.console.page, teleop.second
    # The first page took control with its keys; taken again here in case a loaded host
    # starved its heartbeats for a second since (the console then logs the lapse).
    first.click("#take-control")
    first.wait_for_selector('#control-status[data-mine="true"]', timeout=PAGE_WAIT_MS)
    second.wait_for_function(
        "document.querySelector('#control-status').dataset.holder.startsWith('operator-1')", timeout=PAGE_WAIT_MS
    )
    # The watcher's keys and jogs are refused with who holds control; nothing moves.
    before, t0 = t.pose(), time.monotonic()
    _focus(second)
    second.keyboard.down("w")
    answer = _answer(second, "control is held by operator-1")
    time.sleep(0.5)
    second.keyboard.up("w")
    assert "refused" in answer and t.cmd_vel.moving_after(t0) == 0 and np.allclose(t.pose(), before, atol=1e-3)
    second.click('button[data-gripper="open"]')
    assert "control is held by operator-1" in second.locator("#error").inner_text()
    # Released: the second page takes over.
    first.click("#release-control")
    first.wait_for_selector('#control-status[data-mine="false"]', timeout=PAGE_WAIT_MS)
    released = time.monotonic()
    _hold_until_moved(t, second, "d", 0.02)
    second.keyboard.up("d")
    _assert_stopped(t, released)
    second.wait_for_selector('#control-status[data-mine="true"]', timeout=PAGE_WAIT_MS)
    first.wait_for_function(
        "document.querySelector('#control-status').dataset.holder.startsWith('operator-2')", timeout=PAGE_WAIT_MS
    )
    # The holder goes silent (a hung page: its socket open, nothing sent): control lapses 1 s
    # after the last thing it sent, which was up to one heartbeat (250 ms) before this.
    try:
        second.evaluate("() => { window.farsideConsole.ws.send = () => {}; }")
        silent = time.monotonic()
        first.wait_for_function("document.querySelector('#control-status').dataset.holder === ''", timeout=PAGE_WAIT_MS)
        lapsed_s = time.monotonic() - silent
        assert LEASE_S - HEARTBEAT_S - 0.05 < lapsed_s < 5.0, lapsed_s
        _hold_until_moved(t, first, "a", 0.02)
        first.keyboard.up("a")
        first.wait_for_selector('#control-status[data-mine="true"]', timeout=PAGE_WAIT_MS)
        print(
            f"\ncontrol lapsed {lapsed_s:.2f} s after the holder went silent (lease 1 s, checked every 0.1 s, "
            "state shown at 5 Hz)"
        )
    finally:  # a fresh page of the second operator (one that sends again), for the STOP test
        second.reload()
        second.wait_for_function("window.farsideConsole.teleop.limits", timeout=PAGE_WAIT_MS)


@pytest.mark.parametrize("who", ["watcher", "holder"])
def test_stop_works_from_either_page(teleop: Teleop, who: str) -> None:
    t, holder = teleop, teleop.console.page
    presser = teleop.second if who == "watcher" else holder
    key = "q" if who == "watcher" else "e"
    _focus(holder)
    holder.keyboard.down(key)  # turning in place
    assert wait_for(lambda: abs(t.robot.odom.commanded[2]) > 0.05, 10.0)
    pressed = time.monotonic()
    presser.click("#stop")
    answer = presser.wait_for_function(
        "() => { const li = document.querySelector('#events li[data-kind=\"stop\"]'); return li && li.textContent; }",
        timeout=PAGE_WAIT_MS,
    ).json_value()
    assert "stop: ok" in answer and "base stopping" in answer and "arm holding" in answer, answer
    stopped = _assert_stopped(t, pressed)
    if who == "watcher":  # the holder's key is still down: it must be pressed again to move
        assert t.cmd_vel.moving_after(stopped) == 0
        assert "STOP was pressed" in holder.locator("#error").inner_text()
    holder.keyboard.up(key)
    presser.evaluate("() => { const li = document.querySelector('#events li[data-kind=\"stop\"]'); li.remove(); }")


def test_the_page_shows_the_video_delay_and_the_command_round_trip(teleop: Teleop) -> None:
    page = teleop.console.page
    page.wait_for_function(
        "window.farsideConsole.state.control.command_rtt_n > 0 && window.farsideConsole.teleop.wsRttMs !== null",
        timeout=PAGE_WAIT_MS,
    )
    delay = page.locator("#delay").inner_text()
    print(f"\n{delay}")
    assert "video delay" in delay and "command round trip" in delay and "– / –" not in delay.split("command")[1], delay


FAKE_PAD = """() => {
  window.__pad = { id: "test pad (standard)", index: 0, connected: true, mapping: "standard", axes: [0, 0, 0, 0],
                   buttons: Array.from({ length: 17 }, () => ({ pressed: false, value: 0 })) };
  Object.defineProperty(navigator, "getGamepads", { value: () => [window.__pad], configurable: true });
}"""


def _pad(page: Page, js: str) -> None:
    page.evaluate(f"() => {{ const p = window.__pad; {js}; }}")


def test_a_gamepad_drives_only_while_its_deadman_is_held(teleop: Teleop) -> None:
    """navigator.getGamepads faked with a standard-mapping pad: the sticks do nothing without
    the deadman (LB), drive with it, and letting it go stops at once; B opens the gripper."""
    t, page = teleop, teleop.console.page
    page.evaluate(FAKE_PAD)
    try:
        page.click("#take-control")
        page.wait_for_selector('#control-status[data-mine="true"]', timeout=PAGE_WAIT_MS)
        page.wait_for_function(
            "document.querySelector('#gamepad-status').textContent.includes('test pad')", timeout=PAGE_WAIT_MS
        )
        before, t0 = t.pose(), time.monotonic()
        _pad(page, "p.axes[1] = 1")  # left stick pulled back: reverse (the table is in front)
        time.sleep(0.6)
        assert t.cmd_vel.moving_after(t0) == 0 and np.allclose(t.pose(), before, atol=1e-3)  # no deadman: nothing
        _pad(page, "p.buttons[4].pressed = true; p.buttons[4].value = 1")
        back = lambda: -(np.cos(before[2]) * (t.pose()[0] - before[0]) + np.sin(before[2]) * (t.pose()[1] - before[1]))  # noqa: E731
        assert wait_for(lambda: back() > 0.03, 15.0, period_s=0.01), (
            before,
            t.pose(),
            page.locator("#teleop-answer").inner_text(),
        )
        moved = t.pose()[:2] - before[:2]
        lateral = -np.sin(before[2]) * moved[0] + np.cos(before[2]) * moved[1]  # in the base frame
        assert abs(lateral) < 0.02, (moved, before)  # straight back, no strafe
        let_go = time.monotonic()
        _pad(page, "p.buttons[4].pressed = false; p.buttons[4].value = 0")
        _assert_stopped(t, let_go)
        assert t.cmd_vel.moving_after(let_go + 0.2) == 0  # the stick is still pulled back
        _pad(page, "p.axes[1] = 0; p.buttons[0].pressed = true")  # A: close
        assert wait_for(lambda: t.robot.arm_state.gripper_target_m == 0.0, 10.0)
        _pad(page, "p.buttons[0].pressed = false; p.buttons[1].pressed = true")  # B: open
        assert wait_for(lambda: t.robot.arm_state.gripper_target_m > 0.0, 10.0)
        _pad(page, "p.buttons[1].pressed = false")
    finally:
        _pad(page, "p.connected = false")


def test_the_predictive_display_leads_the_odometry_and_is_drawn_where_the_base_is(teleop: Teleop) -> None:
    """The prediction runs ahead of the odometry in the direction the keys drive and meets
    it at rest; through a registered camera its footprint lands on the base in the image
    (the registration as the registration service publishes it, from the simulator's truth)."""
    t, page = teleop, teleop.console.page
    assert wait_for(t.at_rest, 10.0)
    node, info = t.console.sites.node, t.console.info
    base_from_camera = t.console.truth.base_from_camera("main")
    registration = node.publisher(node.keys.registration("main"), drop=False)
    registration.put(
        RegistrationResult(
            camera="main",
            ok=True,
            reason="from the simulator's truth (test)",
            base_from_camera=base_from_camera,
            marker_in_base_m=np.zeros((0, 3)),
            marker_in_camera_m=np.zeros((0, 3)),
            residuals_mm=np.zeros(0),
            inliers=np.zeros(0, bool),
            rms_mm=0.0,
            sim_time_s=0.0,
        )
    )
    page.wait_for_function(
        "(window.farsideConsole.state.cameras.main.registration || {}).ok === true", timeout=PAGE_WAIT_MS
    )
    page.wait_for_function(
        "(() => { const p = window.farsideConsole.teleop.prediction; return p && p.pixels.main && p.pending === 0; })()",
        timeout=PAGE_WAIT_MS,
    )
    prediction = page.evaluate("window.farsideConsole.teleop.prediction")
    assert np.allclose(prediction["predicted"], prediction["seen"], atol=0.005), prediction  # at rest
    intr = PinholeIntrinsics(info.width, info.height, info.fx, info.fy, info.cx, info.cy)
    truth = project(intr, transform_points(invert(base_from_camera), footprint_in_odom((0.0, 0.0, 0.0))))
    shown = np.array(prediction["pixels"]["main"]["footprint"], float)
    assert np.max(np.abs(shown - truth)) < 3.0, (shown, truth)  # on the base in the image
    # Drawn on the overlay: the predicted footprint's edge is green there.
    mid = (shown[0] + shown[1]) / 2
    page.evaluate("() => { document.getElementById('show-points').checked = true; }")
    green = page.wait_for_function(
        """([u, v]) => { const c = document.getElementById('overlay').getContext('2d');
             const d = c.getImageData(Math.round(u) - 2, Math.round(v) - 2, 5, 5).data;
             for (let i = 0; i < d.length; i += 4) if (d[i + 1] > 200 && d[i] < 160 && d[i + 3] > 200) return true;
             return false; }""",
        arg=[float(mid[0]), float(mid[1])],
        timeout=PAGE_WAIT_MS,
    )
    assert green.json_value()
    # Driving backwards: the prediction is behind the odometry's pose (ahead of it in motion).
    _focus(page)
    before = t.pose()
    page.keyboard.down("s")
    try:
        led = page.wait_for_function(
            """() => { const p = window.farsideConsole.teleop.prediction;
                 const back = (q) => -(Math.cos(p.seen[2]) * q[0] + Math.sin(p.seen[2]) * q[1]);
                 const lead = back([p.predicted[0] - p.seen[0], p.predicted[1] - p.seen[1]]);
                 return lead > 0.01 && p.command_delay_ms > 0 ? p : null; }""",
            timeout=PAGE_WAIT_MS,
        ).json_value()
    finally:
        page.keyboard.up("s")
    print(
        f"\nprediction while driving: {led['horizon_ms']} ms ahead (state {led['seen_age_ms']} ms old, command "
        f"{led['command_delay_ms']} ms one way, {led['pending']} on the way)"
    )
    assert "predicted base" in page.locator("#prediction").inner_text()
    assert wait_for(t.at_rest, 10.0) and np.hypot(*(t.pose() - before)[:2]) > 0.01
    page.wait_for_function(
        """() => { const p = window.farsideConsole.teleop.prediction;
             return p.pending === 0 && Math.hypot(p.predicted[0] - p.seen[0], p.predicted[1] - p.seen[1]) < 0.005; }""",
        timeout=PAGE_WAIT_MS,
    )


# The handheld device: level, the clutch pressed (nothing moves), tilted while held (the
# tool follows), the clutch let go, tilted again (nothing follows).
CLUTCH_SCRIPT = [
    {"t": 0.0, "rpy_deg": [0, 0, 0], "buttons": []},
    {"t": 2.0, "buttons": ["clutch"]},
    {"t": 5.0, "rpy_deg": [0, 0, 0]},
    {"t": 7.0, "rpy_deg": [12, 12, 0]},
    {"t": 9.0, "rpy_deg": [12, 12, 0], "buttons": []},
    {"t": 11.0, "rpy_deg": [-12, 0, 0]},
]
IN_FRONT = (0.0, 0.2, 1.4, 0.8, 0.0)  # the tool 0.49 m in front of the base: room to turn it


def _tool_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1))))


def test_the_tool_follows_the_handheld_device_while_its_clutch_is_held(teleop: Teleop) -> None:
    """A simulated device speaking MAVLink (its own process, through the local site's bridge):
    while the clutch is held the tool turns as the device does (q_w = Q * q_g, the tool as if
    fixed in the hand from the press) at the tool point where it stood, as near as the 5-DOF
    arm can hold it; once the clutch is let go it holds, however the device turns."""
    t, page = teleop, teleop.console.page
    page.evaluate("() => { document.getElementById('speed-scale').value = 100; }")
    q = lambda: t.robot.arm_state.position_rad  # noqa: E731
    for j, target in enumerate(IN_FRONT):  # a working pose first, by joint jogs
        if abs(q()[j] - target) > 0.05:
            sign = 1 if target > q()[j] else -1
            _jog_until(
                t, page, f"joint:{j}:{sign}", lambda j=j, target=target, sign=sign: sign * (q()[j] - target) > -0.03
            )
    page.evaluate("() => { document.getElementById('speed-scale').value = 30; }")
    page.click("#take-control")
    page.wait_for_function(
        "window.farsideConsole.state.control.mine && window.farsideConsole.state.control.robot_granted",
        timeout=PAGE_WAIT_MS,
    )
    assert wait_for(lambda: t.robot.arm_state.mode == "hold", 5.0)
    kin = ArmKinematics()
    ee = lambda: kin.frame_in_base(q(), "ee")  # noqa: E731
    device = subprocess.Popen(
        [sys.executable, "-m", "local_site.devices.sim_imu", "--target", f"udpout:127.0.0.1:{t.imu_port}",
         "--script", json.dumps(CLUTCH_SCRIPT), "--rate-hz", "50", "--log-level", "warning"],
    )  # fmt: skip
    imu = "window.farsideConsole.state.control.imu"
    try:
        page.wait_for_function(f"{imu}.includes('follows it')", timeout=PAGE_WAIT_MS)
        engaged, before = time.monotonic(), ee()  # the script's t = 2 s, give or take the link
        time.sleep(2.5)  # still level: nothing moved at the press
        pressed = ee()
        still = _tool_angle_deg(before, pressed)
        assert still < 1.0 and np.linalg.norm(pressed[:3, 3] - before[:3, 3]) < 0.003, (still, page.evaluate(imu))
        time.sleep(max(0.0, engaged + 6.3 - time.monotonic()))  # tilted 12°, 12° while held
        held = ee()
        turned = _tool_angle_deg(pressed, held)
        moved_mm = 1000 * np.linalg.norm(held[:3, 3] - pressed[:3, 3])
        print(f"\nclutch held, the device tilted: the tool turned {turned:.1f}°, its point moved {moved_mm:.1f} mm")
        assert turned > 5.0 and moved_mm < 15.0, (turned, moved_mm, page.evaluate(imu))
        page.wait_for_function(f"{imu}.includes('clutch released')", timeout=PAGE_WAIT_MS)
        assert wait_for(lambda: t.robot.arm_state.mode == "hold", 5.0)
        released = q().copy()
        time.sleep(max(0.0, engaged + 10.0 - time.monotonic()))  # the device turned again meanwhile
        assert np.max(np.abs(q() - released)) < 0.01, q() - released
    finally:
        device.terminate()
        device.wait(5.0)
