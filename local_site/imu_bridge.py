"""IMU bridge: the operator's handheld attitude-teaching device (paper §3.3) onto Zenoh.

Listens:   the device, through pymavlink: ``udpin:HOST:PORT`` or a serial device path
           (Bluetooth SPP, USB). ATTITUDE_QUATERNION is preferred; ATTITUDE is used only
           when no valid ATTITUDE_QUATERNION came within the last second; MANUAL_CONTROL
           carries the buttons (bit i of ``buttons`` is ``button_map[i]``).
Does:      follows one device: the sender (MAVLink system and component id) of the first
           HEARTBEAT heard, not from a ground station or onboard computer (autopilot
           MAV_AUTOPILOT_INVALID); what comes before it is ignored (counted). While it is
           followed, everything from any other sender on the same port is refused, counted per sender, and
           each sender is logged once: a second device never moves the robot or presses a
           button. Another sender is followed only after the followed one has been silent
           for ``relock_after_ms`` or its serial port was lost and reopened (a swapped
           device), and then only from its own HEARTBEAT.
           Rejects and counts bad frames (pymavlink's BAD_DATA: bad prefix, bad CRC) and
           attitudes that are not finite unit quaternions; marks the attitude stale after
           ``stale_ms`` without one; releases held buttons when MANUAL_CONTROL stops for
           ``stale_ms``; reopens a failed serial port with backoff.
Publishes: imu/attitude (ImuAttitude) at ``publish_rate_hz``, from the first attitude on
           (nothing before it: "no device yet" is not the identity attitude, and a consumer
           must not teach with it); imu/buttons (ImuButtons) on each change of the held set,
           ``pressed`` being the rising edges.
Keeps:     the device followed (its system and component id) in its journal
           (``state_dir``/<name>/device), written when the bridge locks onto it: a restarted
           bridge follows the same device, and another takes over only by the rules above
           (the restored one silent for ``relock_after_ms`` from the restart).

The quaternion is the device's own, unchanged: MAVLink's body frame (x front, y right,
z down) in the device's earth frame. Mapping it into the robot base is the teaching
service's calibration (paper eq. 8), not the bridge's.
"""

from __future__ import annotations

import importlib.util
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin
from pymavlink import mavutil

from common.errors import WireError
from common.journal import service_journal
from common.messages import IMU_BUTTONS, ImuAttitude, ImuButtons
from common.node import Node
from common.service_main import run_service, start_workers
from common.transforms import quat_from_matrix

UNIT_TOLERANCE = 1e-2  # devices send float32 quaternions; further off than this is a fault
QUATERNION_PREFERRED_S = 1.0  # ATTITUDE only counts when no quaternion came for this long
REOPEN_BACKOFF_S = (0.1, 2.0)  # first and longest wait between serial reopen attempts


@dataclass(frozen=True)
class ImuBridgeConfig:
    device: str = "udpin:127.0.0.1:14550"  # or a serial device path, e.g. /dev/rfcomm0
    baud: int = 57600  # serial only
    stale_ms: float = 500.0
    publish_rate_hz: float = 50.0
    button_map: tuple[str, ...] = IMU_BUTTONS  # bit i -> name; "" leaves a bit unused
    relock_after_ms: float = 3000.0  # silence of the followed device before another may take over (3 heartbeats)
    state_dir: str = ""  # the site's state directory (--state-dir); "" = the device followed is not journaled

    def __post_init__(self) -> None:
        if not (self.device.startswith("udpin:") or self.device.startswith("/")):
            raise ValueError(f"device {self.device!r} must be udpin:HOST:PORT or a serial device path")
        if not self.device.startswith("udpin:") and importlib.util.find_spec("serial") is None:
            raise ValueError("a serial device needs pyserial (pip install pyserial)")
        if self.baud <= 0 or self.stale_ms <= 0 or self.publish_rate_hz <= 0 or self.relock_after_ms <= 0:
            raise ValueError("baud, stale_ms, publish_rate_hz and relock_after_ms must be positive")
        named = [b for b in self.button_map if b]
        if len(self.button_map) > 16 or not set(named) <= set(IMU_BUTTONS) or len(set(named)) != len(named):
            raise ValueError(f"button_map: at most 16 distinct names from {IMU_BUTTONS} (or ''), got {self.button_map}")


# --- what the device says, as farside values (pure) ----------------------------------


def quat_from_device(q_wxyz: Sequence[float]) -> np.ndarray:
    """A device quaternion (w, x, y, z) checked finite and unit, renormalised, with w >= 0."""
    q = np.asarray(q_wxyz, dtype=float)
    if not np.all(np.isfinite(q)):
        raise WireError(f"device quaternion {q.tolist()} is not finite", cause="nan")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        raise WireError(f"device quaternion {q.tolist()} has norm {norm:.4f}, not 1", cause="not_unit")
    q = q / norm
    return -q if q[0] < 0 else q


def quat_from_rpy_rad(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """(w, x, y, z) of MAVLink ATTITUDE angles: R = Rz(yaw) Ry(pitch) Rx(roll), as Pinocchio's rpy."""
    rpy = np.array([roll_rad, pitch_rad, yaw_rad], dtype=float)
    if not np.all(np.isfinite(rpy)):
        raise WireError(f"device roll/pitch/yaw {rpy.tolist()} is not finite", cause="nan")
    return quat_from_matrix(pin.rpy.rpyToMatrix(rpy))


def held_from_mask(mask: int, button_map: Sequence[str]) -> tuple[str, ...]:
    """The named buttons whose bits are set, in ``button_map`` order."""
    return tuple(name for bit, name in enumerate(button_map) if name and mask >> bit & 1)


def bad_data_cause(reason: str) -> str:
    """A short, stable rejection tag for pymavlink's BAD_DATA reason text."""
    text = reason.lower()
    return "bad_crc" if "crc" in text else "bad_prefix" if "prefix" in text else "bad_data"


# --- the device connection -----------------------------------------------------------


class DeviceLink:
    """The connection to the device. ``receive`` returns what pymavlink parsed (BAD_DATA
    included) or None; a port that errors is closed and reopened with backoff. Each
    transition (lost, reopened) is logged once; failed retries are not."""

    def __init__(self, device: str, *, baud: int, log: logging.Logger) -> None:
        self.device, self.baud, self._log = device, baud, log
        self._conn: Any = None
        self._retry_at_s = 0.0
        self._backoff_s = REOPEN_BACKOFF_S[0]
        self._down = False  # a loss or open failure was logged; the next open is news
        self._opened_before = False
        self.reopens = 0  # opens after a loss

    @property
    def is_open(self) -> bool:
        return self._conn is not None

    def receive(self, timeout_s: float) -> Any | None:
        conn = self._conn if self._conn is not None else self._open()
        if conn is None:
            time.sleep(min(timeout_s, max(0.0, self._retry_at_s - time.monotonic())))
            return None
        try:
            msg = conn.recv_msg()
            if msg is None and conn.select(timeout_s):
                msg = conn.recv_msg()
            if msg is not None:
                self._backoff_s = REOPEN_BACKOFF_S[0]  # only a port that delivers has recovered
            return msg
        except OSError as exc:  # pyserial's SerialException is an OSError: unplugged, out of range
            self._fail(f"device {self.device} lost ({exc}); reopening with backoff")
            return None

    def reset(self) -> None:
        """Drop the connection (and pymavlink's parser state) and reopen it at once, quietly:
        the caller has already reported why."""
        self.close()

    def _open(self) -> Any | None:
        now_s = time.monotonic()
        if now_s < self._retry_at_s:
            return None
        try:
            if self.device.startswith("udpin:"):
                self._conn = mavutil.mavlink_connection(self.device)
            else:
                # mavserial directly: mavlink_connection sniffs paths (log files, "/bin/" runs it).
                self._conn = mavutil.mavserial(self.device, baud=self.baud)
        except OSError as exc:
            self._schedule_retry()
            if not self._down:
                self._log.warning(
                    "cannot open %s (%s); retrying every <= %.1f s", self.device, exc, REOPEN_BACKOFF_S[1]
                )
                self._down = True
            return None
        if self._opened_before:
            self.reopens += 1
        if self._down:
            self._log.info("device %s open%s", self.device, " again" if self._opened_before else "")
        elif not self._opened_before:
            self._log.info("listening to the device on %s", self.device)
        self._down, self._opened_before = False, True
        return self._conn

    def _fail(self, why: str) -> None:
        self.close()
        self._schedule_retry()
        if not self._down:
            self._log.warning("%s", why)
            self._down = True

    def _schedule_retry(self) -> None:
        self._retry_at_s = time.monotonic() + self._backoff_s
        self._backoff_s = min(2 * self._backoff_s, REOPEN_BACKOFF_S[1])

    def close(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except OSError as exc:  # closing a vanished port can fail; it is gone either way
                self._log.debug("closing %s: %s", self.device, exc)


# --- the device followed --------------------------------------------------------------


class Sender(NamedTuple):
    """A MAVLink sender, from the header of each of its messages."""

    system_id: int
    component_id: int


@dataclass
class Followed:
    """The device the bridge takes attitudes and buttons from."""

    ids: Sender
    heard_s: float  # its newest message, monotonic
    reopens: int  # the link's reopen count when it was locked onto

    def released(self, now_s: float, relock_after_s: float, reopens: int) -> bool:
        """Another device may take over: this one is silent, or its serial port was lost."""
        return now_s - self.heard_s >= relock_after_s or reopens != self.reopens


DEVICE_RECORD = "device"  # the journal record of the device followed (v1)


def _sender_from_record(body: Any) -> Sender:
    ids = Sender(int(body["system_id"]), int(body["component_id"]))
    if not (0 <= ids.system_id <= 255 and 0 <= ids.component_id <= 255):
        raise ValueError(f"MAVLink ids are 0..255, not {tuple(ids)}")
    return ids


# --- the service ---------------------------------------------------------------------


class ImuBridge:
    def __init__(self, node: Node, config: ImuBridgeConfig) -> None:
        self.node, self.config = node, config
        self.link = DeviceLink(config.device, baud=config.baud, log=node.log)
        self.attitude_out = node.publisher(node.keys.imu_attitude)
        self.buttons_out = node.publisher(node.keys.imu_buttons)  # edges: at once, every one (common/wiring.py)
        self._lock = threading.Lock()
        self._quat: np.ndarray | None = None
        self._attitude_at_s = -math.inf
        self._quaternion_at_s = -math.inf
        self._held: tuple[str, ...] = ()
        self._buttons_at_s = -math.inf
        self._stale = False
        self.followed: Followed | None = None  # set by the reader thread only
        self.messages_total = self.bad_messages = self.attitudes = 0
        self.other_messages = self.unannounced_messages = 0  # refused: another sender; before any heartbeat
        self._rate_mark = (time.monotonic(), 0)
        self.journal = service_journal(config.state_dir, node.name, logger=node.log)
        restored = self.journal.restore(DEVICE_RECORD, version=1, parse=_sender_from_record)
        if restored is not None:  # as if just heard: another device takes over only by the usual rules
            self.followed = Followed(restored.body, heard_s=time.monotonic(), reopens=self.link.reopens)
            node.log.info("following the journaled device system %d component %d", *restored.body)

    # --- the device (reader thread) ---------------------------------------------------

    def read_device(self, stop: threading.Event) -> None:
        try:
            while not stop.is_set():
                try:
                    msg = self.link.receive(timeout_s=0.05)
                    if msg is not None:
                        self.handle(msg, time.monotonic())
                except Exception as exc:  # pymavlink's MAVError is per dialect module: no one class to name
                    # Counted and logged once here; a fresh connection is a fresh parser.
                    self.node.rejections.add(self.config.device, f"parser or handler raised {exc!r}", cause="parser")
                    self.link.reset()
        finally:
            self.link.close()

    def handle(self, msg: Any, now_s: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.bad_messages += 1
            cause = bad_data_cause(msg.reason)
            self.node.rejections.add(self.config.device, f"bad MAVLink frame: {msg.reason}", cause=cause)
            return
        self.messages_total += 1
        if not self._from_followed(msg, now_s):
            return
        if kind == "ATTITUDE_QUATERNION":
            self._on_attitude(lambda: quat_from_device((msg.q1, msg.q2, msg.q3, msg.q4)), now_s, quaternion=True)
        elif kind == "ATTITUDE" and now_s - self._quaternion_at_s > QUATERNION_PREFERRED_S:
            self._on_attitude(lambda: quat_from_rpy_rad(msg.roll, msg.pitch, msg.yaw), now_s, quaternion=False)
        elif kind == "MANUAL_CONTROL":
            self._on_buttons(held_from_mask(msg.buttons, self.config.button_map), now_s)

    def _from_followed(self, msg: Any, now_s: float) -> bool:
        """True if ``msg`` comes from the device this bridge follows, locking onto (or
        moving to) its sender if it is a device's HEARTBEAT and the lock is free."""
        sender = Sender(msg.get_srcSystem(), msg.get_srcComponent())
        followed = self.followed
        if followed is not None and sender == followed.ids:
            followed.heard_s = now_s
            return True
        free = followed is None or followed.released(now_s, self.config.relock_after_ms / 1000.0, self.link.reopens)
        if free and msg.get_type() == "HEARTBEAT" and msg.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID:
            if followed is None:
                self.node.log.info(
                    "following the device system %d component %d (type %d autopilot %d)",
                    *sender,
                    msg.type,
                    msg.autopilot,
                )
            else:
                self.node.log.warning(
                    "device system %d component %d silent for %.1f s or its port reopened: "
                    "now following system %d component %d",
                    *followed.ids,
                    now_s - followed.heard_s,
                    *sender,
                )
            self.followed = Followed(sender, heard_s=now_s, reopens=self.link.reopens)
            self.journal.write(DEVICE_RECORD, {"system_id": sender[0], "component_id": sender[1]}, version=1)
            return True
        if free:  # joined mid-stream, or a sender that never announces itself: not an error
            if not self.unannounced_messages:
                self.node.log.info(
                    "waiting for a device's heartbeat; ignoring %s from system %d component %d until then",
                    msg.get_type(),
                    *sender,
                )
            self.unannounced_messages += 1
            return False
        # Cause per sender: each one is logged once and counted apart.
        self.node.rejections.add(
            self.config.device,
            f"{msg.get_type()} from system {sender[0]} component {sender[1]}, "
            f"not the device followed (system {followed.ids[0]} component {followed.ids[1]})",
            cause=f"sender_{sender[0]}_{sender[1]}",
        )
        self.other_messages += 1
        return False

    def _on_attitude(self, convert: Callable[[], np.ndarray], now_s: float, *, quaternion: bool) -> None:
        try:
            quat = convert()
        except WireError as exc:
            self.node.rejections.add(self.config.device, exc)
            return
        with self._lock:
            self._quat, self._attitude_at_s = quat, now_s
            if quaternion:
                self._quaternion_at_s = now_s
            self.attitudes += 1

    def _on_buttons(self, held: tuple[str, ...], now_s: float) -> None:
        with self._lock:
            self._buttons_at_s = now_s
            if held != self._held:
                self._publish_buttons(held)

    def _publish_buttons(self, held: tuple[str, ...]) -> None:
        """Called with the lock held, so edges go out in the order they happened."""
        pressed = [name for name in held if name not in self._held]
        self._held = held
        self.buttons_out.put(ImuButtons(held=list(held), pressed=pressed))

    # --- publishing (publisher thread) ------------------------------------------------

    def tick(self, now_s: float) -> None:
        stale_s = self.config.stale_ms / 1000.0
        with self._lock:
            quat, attitude_at_s = self._quat, self._attitude_at_s
            if self._held and now_s - self._buttons_at_s > stale_s:
                self.node.log.warning("no button state for %.0f ms: releasing %s", self.config.stale_ms, self._held)
                self._publish_buttons(())  # a vanished device must not hold "faster" forever
        self._update_stats(now_s)
        if quat is None:
            return
        age_ms = 1000.0 * (now_s - attitude_at_s)
        stale = age_ms > self.config.stale_ms
        if stale != self._stale:
            if stale:
                self.node.log.warning("no attitude from %s for %.0f ms: stale", self.config.device, age_ms)
            else:
                self.node.log.info("attitude from %s fresh again", self.config.device)
            self._stale = stale
        self.attitude_out.put(ImuAttitude(quat_wxyz=quat, stale=stale, age_ms=age_ms, source=self.config.device))

    def _update_stats(self, now_s: float) -> None:
        mark_s, mark_n = self._rate_mark
        if now_s - mark_s >= 1.0:
            self.node.stats["attitude_hz"] = (self.attitudes - mark_n) / (now_s - mark_s)
            self._rate_mark = (now_s, self.attitudes)
            self.journal.report(self.node.stats, self.node.notes)
        self.node.stats.update(
            messages_total=float(self.messages_total), bad_messages=float(self.bad_messages),
            stale=float(self._stale), device_open=float(self.link.is_open), reopens=float(self.link.reopens),
            other_sender_messages=float(self.other_messages), unannounced_messages=float(self.unannounced_messages),
            device_system_id=float(self.followed.ids[0] if self.followed else -1),
            device_component_id=float(self.followed.ids[1] if self.followed else -1),
        )  # fmt: skip

    def run(self, stop: threading.Event) -> None:
        """Read the device and publish what it says, each in its thread, until ``stop``."""
        start_workers(stop, self.read_device, self.publish)()

    def publish(self, stop: threading.Event) -> None:
        period_s = 1.0 / self.config.publish_rate_hz
        next_s = time.monotonic()
        while not stop.is_set():
            self.tick(time.monotonic())
            next_s = max(next_s + period_s, time.monotonic() - period_s)  # no burst after a stall
            stop.wait(max(0.0, next_s - time.monotonic()))


def main(argv: list[str] | None = None) -> int:
    return run_service(argv, ImuBridge, config_type=ImuBridgeConfig, default_name="imu_bridge", default_site="local")


if __name__ == "__main__":
    sys.exit(main())
