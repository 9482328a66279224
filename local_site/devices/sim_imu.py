"""A simulated handheld attitude device speaking real MAVLink (the paper's §3.3 teaching device).

Sends, with pymavlink: HEARTBEAT at 1 Hz; ATTITUDE_QUATERNION and ATTITUDE at ``rate_hz``;
MANUAL_CONTROL with the buttons bitmask (bit i = IMU_BUTTONS[i]: start, stop, faster, slower, clutch).

What it does is a script, a JSON list of keyframes::

    [{"t": 0.0, "rpy_deg": [0, 0, 0], "buttons": []},
     {"t": 2.0, "rpy_deg": [20, 0, 0]},         # attitude slerped from the previous keyframe
     {"t": 3.0, "buttons": ["start"]},          # held until a later keyframe sets buttons
     {"t": 4.0, "silent_s": 1.0}]               # sends nothing at all for 1 s

Targets: ``udpout:HOST:PORT``; a serial device path (opened with pymavlink, ``baud`` applies);
``pty:LINK``, which makes a pseudo-terminal pair, points the symlink LINK at its slave end
(what a bridge opens as its serial device, as with socat's ``pty,link=``) and writes to the
master end; killing this process makes that serial device vanish.

    python -m local_site.devices.sim_imu --target udpout:127.0.0.1:14550 --script FILE_OR_JSON
"""

from __future__ import annotations

import argparse
import bisect
import json
import logging
import os
import signal
import sys
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from pathlib import Path

import numpy as np
import pinocchio as pin
from pymavlink import mavutil

from common.messages import IMU_BUTTONS
from common.transforms import matrix_from_quat, quat_from_matrix

log = logging.getLogger("farside.local.sim_imu")

DEMO_SCRIPT = [
    {"t": 0.0, "rpy_deg": [0, 0, 0], "buttons": []},
    {"t": 2.0, "rpy_deg": [20, -10, 30], "buttons": ["start"]},
    {"t": 2.2, "buttons": []},
    {"t": 4.0, "rpy_deg": [-15, 10, -20], "buttons": ["faster"]},
    {"t": 4.2, "buttons": []},
    {"t": 6.0, "rpy_deg": [0, 0, 0], "buttons": ["stop"]},
    {"t": 6.2, "buttons": []},
]
_KEYS = {"t", "rpy_deg", "buttons", "silent_s"}


# --- the script ----------------------------------------------------------------------


@dataclass(frozen=True)
class Keyframe:
    t_s: float
    rpy_deg: tuple[float, float, float] | None = None
    buttons: tuple[str, ...] | None = None
    silent_s: float = 0.0


def parse_script(source: str | list) -> list[Keyframe]:
    """Keyframes from a JSON list, JSON text or a file holding it; ValueError says what is wrong."""
    if isinstance(source, str):
        text = source if source.lstrip().startswith("[") else Path(source).read_text()  # JSON text or a file
        source = json.loads(text)
    if not isinstance(source, list) or not source:
        raise ValueError("a script is a non-empty JSON list of keyframes")
    frames = []
    for i, raw in enumerate(source):
        if not isinstance(raw, dict) or "t" not in raw or set(raw) - _KEYS:
            raise ValueError(f"keyframe {i}: needs 't' and only keys {sorted(_KEYS)}, got {raw!r}")
        try:
            frame = _keyframe(raw)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"keyframe {i}: {exc}") from exc
        if frame.silent_s < 0 or (frames and frame.t_s < frames[-1].t_s) or frame.t_s < 0:
            raise ValueError(f"keyframe {i}: times must be >= 0 and non-decreasing, silent_s >= 0")
        frames.append(frame)
    return frames


def _keyframe(raw: dict) -> Keyframe:
    rpy, buttons = raw.get("rpy_deg"), raw.get("buttons")
    if rpy is not None and (len(rpy) != 3 or not all(np.isfinite(float(v)) for v in rpy)):
        raise ValueError("rpy_deg must be 3 finite numbers (roll, pitch, yaw)")
    if buttons is not None and not set(buttons) <= set(IMU_BUTTONS):
        raise ValueError(f"buttons must be among {IMU_BUTTONS}, got {buttons!r}")
    return Keyframe(
        t_s=float(raw["t"]),
        rpy_deg=None if rpy is None else tuple(float(v) for v in rpy),
        buttons=None if buttons is None else tuple(buttons),
        silent_s=float(raw.get("silent_s", 0.0)),
    )


def quat_from_rpy_deg(rpy_deg: tuple[float, float, float]) -> np.ndarray:
    """(w, x, y, z) of MAVLink's roll, pitch, yaw (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    return quat_from_matrix(pin.rpy.rpyToMatrix(np.radians(np.asarray(rpy_deg, dtype=float))))


class Timeline:
    """What the device shows at script time ``t_s``: attitude, held buttons, silence."""

    def __init__(self, frames: list[Keyframe], *, loop: bool = False) -> None:
        self._loop = loop
        posed = [f for f in frames if f.rpy_deg is not None]
        self._att_t = [f.t_s for f in posed]
        self._att_q = [pin.Quaternion(matrix_from_quat(quat_from_rpy_deg(f.rpy_deg))) for f in posed]
        pressed = [f for f in frames if f.buttons is not None]
        self._btn_t = [f.t_s for f in pressed]
        self._btn = [f.buttons for f in pressed]
        self._silent = [(f.t_s, f.t_s + f.silent_s) for f in frames if f.silent_s > 0]
        self.duration_s = max(max(f.t_s + f.silent_s for f in frames), 0.0)

    def _wrap(self, t_s: float) -> float:
        return t_s % self.duration_s if self._loop and self.duration_s > 0 else t_s

    def attitude_wxyz(self, t_s: float) -> np.ndarray:
        t_s = self._wrap(t_s)
        if not self._att_q:
            return np.array([1.0, 0.0, 0.0, 0.0])
        i = bisect.bisect_right(self._att_t, t_s)
        if i == 0 or i == len(self._att_q):
            q = self._att_q[max(i - 1, 0)]
        else:
            t0, t1 = self._att_t[i - 1], self._att_t[i]
            q = self._att_q[i - 1].slerp((t_s - t0) / (t1 - t0), self._att_q[i])
        return quat_from_matrix(q.toRotationMatrix())

    def buttons(self, t_s: float) -> tuple[str, ...]:
        i = bisect.bisect_right(self._btn_t, self._wrap(t_s))
        return self._btn[i - 1] if i > 0 else ()

    def silent(self, t_s: float) -> bool:
        t_s = self._wrap(t_s)
        return any(a <= t_s < b for a, b in self._silent)


def buttons_mask(held: tuple[str, ...]) -> int:
    return sum(1 << IMU_BUTTONS.index(name) for name in held)


# --- where the bytes go --------------------------------------------------------------


class _PtyWriter:
    """The master end of a pty pair whose slave end is reachable at ``link``."""

    def __init__(self, link: Path) -> None:
        self.master_fd, self._slave_fd = os.openpty()
        # Raw before anyone reads: a cooked, echoing line discipline would mangle MAVLink.
        # This process keeps the slave open so the settings hold across reader reopens.
        tty.setraw(self._slave_fd)
        os.set_blocking(self.master_fd, False)
        self.link = link
        tmp = link.with_name(f"{link.name}.{os.getpid()}.tmp")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(self._slave_fd))
        os.replace(tmp, link)  # atomic: a reader never sees a half-made link
        self._pending = b""  # the unwritten tail of a frame the full buffer cut short
        self.dropped_bytes = 0

    def write(self, buf: bytes) -> None:
        """Whole frames or nothing: with nobody reading, the pty buffer fills and frames are
        dropped (as over a radio link), but a frame is never cut, which would be line noise."""
        self._pending = self._write_some(self._pending)
        if self._pending:
            self.dropped_bytes += len(buf)
            return
        self._pending = self._write_some(bytes(buf))

    def _write_some(self, data: bytes) -> bytes:
        if not data:
            return data
        try:
            return data[os.write(self.master_fd, data) :]
        except BlockingIOError:
            return data

    def close(self) -> None:
        if self.link.is_symlink() and os.readlink(self.link) == os.ttyname(self._slave_fd):
            self.link.unlink()
        os.close(self.master_fd)
        os.close(self._slave_fd)


def open_target(target: str, *, baud: int, system_id: int) -> tuple[Any, Callable[[bytes], object], Callable[[], None]]:
    """(encoder with the *_send methods, raw write(bytes), closer) for a target string."""
    comp = mavutil.mavlink.MAV_COMP_ID_IMU
    if target.startswith("pty:"):
        writer = _PtyWriter(Path(target[4:]))
        mav = mavutil.mavlink.MAVLink(writer, srcSystem=system_id, srcComponent=comp)
        return mav, writer.write, writer.close
    if target.startswith("udpout:"):
        conn = mavutil.mavlink_connection(target, source_system=system_id, source_component=comp)
    elif target.startswith("/"):
        # mavserial directly: mavlink_connection would sniff the path (log file, executable...).
        conn = mavutil.mavserial(target, baud=baud, source_system=system_id, source_component=comp)
    else:
        raise ValueError(f"target {target!r} is not udpout:HOST:PORT, pty:LINK or a serial device path")
    return conn.mav, conn.write, conn.close


# --- the device ----------------------------------------------------------------------


class SimImu:
    """The simulated device. ``run(stop)`` blocks; ``start()``/``stop()`` run it in a thread."""

    def __init__(
        self,
        *,
        target: str,
        frames: list[Keyframe],
        rate_hz: float = 100.0,
        loop: bool = False,
        garbage_every: int = 0,
        send_quaternion: bool = True,
        baud: int = 57600,
        system_id: int = 1,
        seed: int = 0,
    ) -> None:
        if rate_hz <= 0 or garbage_every < 0:
            raise ValueError("rate_hz must be positive and garbage_every >= 0")
        if not target.startswith(("udpout:", "pty:", "/")):
            raise ValueError(f"target {target!r} is not udpout:HOST:PORT, pty:LINK or a serial device path")
        self.target, self.rate_hz, self.garbage_every = target, rate_hz, garbage_every
        self.send_quaternion, self.baud, self.system_id = send_quaternion, baud, system_id
        self.timeline = Timeline(frames, loop=loop)
        self._rng = np.random.default_rng(seed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0  # MAVLink messages
        self.junk_bursts = 0

    def run(self, stop: threading.Event) -> None:
        mav, write_raw, close = open_target(self.target, baud=self.baud, system_id=self.system_id)
        log.info("sending to %s at %.0f Hz (quaternion %s)", self.target, self.rate_hz, self.send_quaternion)
        start_s = next_s = time.monotonic()
        next_heartbeat_s, was_silent = start_s, False
        try:
            while not stop.wait(max(0.0, next_s - time.monotonic())):
                now_s = time.monotonic()
                next_s = max(next_s + 1.0 / self.rate_hz, now_s - 0.1)  # after a stall, no burst to catch up
                t_s = now_s - start_s
                silent = self.timeline.silent(t_s)
                if silent != was_silent:
                    log.info("script t=%.2f s: %s", t_s, "going silent" if silent else "sending again")
                    was_silent = silent
                if silent:
                    continue
                if now_s >= next_heartbeat_s:
                    next_heartbeat_s = now_s + 1.0
                    self._send_heartbeat(mav)
                self._send_state(mav, t_s, write_raw)
        finally:
            close()

    def _send_heartbeat(self, mav: Any) -> None:
        m = mavutil.mavlink
        # Not MAV_AUTOPILOT_INVALID: receivers (mavutil included) do not lock onto such senders.
        mav.heartbeat_send(m.MAV_TYPE_GENERIC, m.MAV_AUTOPILOT_GENERIC, 0, 0, m.MAV_STATE_ACTIVE)
        self.sent += 1

    def _send_state(self, mav: Any, t_s: float, write_raw: Callable[[bytes], object]) -> None:
        boot_ms = int(t_s * 1000) % 2**32
        q = self.timeline.attitude_wxyz(t_s)
        roll, pitch, yaw = pin.rpy.matrixToRpy(matrix_from_quat(q))
        messages = [
            lambda: mav.attitude_quaternion_send(boot_ms, *map(float, q), 0.0, 0.0, 0.0),
            lambda: mav.attitude_send(boot_ms, float(roll), float(pitch), float(yaw), 0.0, 0.0, 0.0),
            lambda: mav.manual_control_send(0, 0, 0, 0, 0, buttons_mask(self.timeline.buttons(t_s))),
        ]
        for send in messages if self.send_quaternion else messages[1:]:
            send()
            self.sent += 1
            if self.garbage_every and self.sent % self.garbage_every == 0:
                write_raw(self._junk(mav))
                self.junk_bursts += 1

    def _junk(self, mav: Any) -> bytes:
        """Line noise: stray bytes (a 'bad prefix' to the parser) or a frame with a flipped bit
        (a bad CRC). Stray bytes avoid the frame markers so one burst cannot swallow real frames."""
        if self.junk_bursts % 2 == 0:
            junk = self._rng.integers(0, 253, size=int(self._rng.integers(3, 40)), dtype=np.uint8)
            return junk.tobytes()
        frame = bytearray(mav.attitude_encode(0, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(mav))
        frame[-3] ^= 0x10  # last payload byte: the length still parses, the CRC does not match
        return bytes(frame)

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, args=(self._stop,), name="sim-imu", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="simulated MAVLink attitude device with four buttons")
    parser.add_argument("--target", default="udpout:127.0.0.1:14550", help="udpout:HOST:PORT, pty:LINK or /dev/...")
    parser.add_argument("--script", default=None, help="keyframes: a JSON file or JSON text (default: a demo)")
    parser.add_argument("--rate-hz", type=float, default=100.0)
    parser.add_argument("--loop", action="store_true", help="repeat the script")
    parser.add_argument("--garbage-every", type=int, default=0, help="junk bytes after every N messages (0: none)")
    parser.add_argument("--no-quaternion", action="store_true", help="send ATTITUDE only, no ATTITUDE_QUATERNION")
    parser.add_argument("--baud", type=int, default=57600)
    parser.add_argument("--system-id", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--log-level", default="info")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        frames = parse_script(DEMO_SCRIPT if args.script is None else args.script)
        sim = SimImu(
            target=args.target,
            frames=frames,
            rate_hz=args.rate_hz,
            loop=args.loop or args.script is None,
            garbage_every=args.garbage_every,
            send_quaternion=not args.no_quaternion,
            baud=args.baud,
            system_id=args.system_id,
            seed=args.seed,
        )
    except ValueError as exc:  # json.JSONDecodeError is one too
        parser.error(str(exc))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    sim.run(stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
