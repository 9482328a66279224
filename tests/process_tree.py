"""What a test started, found through /proc: every process carrying the test's marker in its
environment (inherited by every descendant, however deep, reparented or not), and the
ports they hold. Zombies are dead: here PID 1 may never reap what it inherits.
"""

from __future__ import annotations

import os
import re
import subprocess
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

MARK_VAR = "FARSIDE_TEST_MARK"


def marked_pids(mark: str) -> dict[int, str]:
    """Live processes whose environment holds ``MARK_VAR=mark``: pid -> command line."""
    needle = f"{MARK_VAR}={mark}".encode()
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if needle not in (entry / "environ").read_bytes().split(b"\0"):
                continue
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:  # gone meanwhile, or not ours
            continue
        if state not in ("Z", "X"):
            found[int(entry.name)] = cmdline
    return found


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    try:
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    except OSError:
        pass
    return inodes


def _bound_sockets() -> dict[str, tuple[str, int]]:
    """inode -> (proto, port) of every listening TCP and bound UDP socket on this host."""
    sockets = {}
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            port, state, inode = int(cols[1].rsplit(":", 1)[1], 16), cols[3], cols[9]
            if proto.startswith("udp") or state == "0A":
                sockets[inode] = (proto.rstrip("6"), port)
    return sockets


def ports_of(pids: Sequence[int]) -> set[tuple[str, int]]:
    """The ports the processes listen on (TCP) or are bound to (UDP)."""
    inodes = set().union(*(_socket_inodes(p) for p in pids)) if pids else set()
    return {where for inode, where in _bound_sockets().items() if inode in inodes}


def ports_still_open(ports: set[tuple[str, int]], mark: str) -> dict[tuple[str, int], str]:
    """Which of ``ports`` are still bound, and by whom; a port some other, unmarked process
    has taken since (another engineer's console on 8080) does not count."""
    bound = {inode: where for inode, where in _bound_sockets().items() if where in ports}
    if not bound:
        return {}
    marked = marked_pids(mark)
    owners: dict[str, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            for inode in _socket_inodes(int(entry.name)) & set(bound):
                owners[inode] = int(entry.name)
    return {
        where: (f"pid {owners[inode]}" if inode in owners else "no visible owner")
        for inode, where in bound.items()
        if inode not in owners or owners[inode] in marked
    }


@dataclass
class Launched:
    """A process started with a marker, its stderr gathered line by line."""

    proc: subprocess.Popen
    mark: str
    lines: list[str] = field(default_factory=list)
    _cond: threading.Condition = field(default_factory=threading.Condition)

    def wait_line(self, pattern: str, timeout_s: float) -> str | None:
        """The first stderr line matching ``pattern`` (a regex), or None at timeout or exit."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                hit = next((line for line in self.lines if regex.search(line)), None)
                if hit is not None or self.proc.poll() is not None:
                    return hit
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.2))

    def pids(self) -> dict[int, str]:
        return marked_pids(self.mark)

    def wait_all_gone(self, timeout_s: float) -> tuple[float, dict[int, str]]:
        """Seconds until no marked process was left, and what is left after ``timeout_s``."""
        start = time.monotonic()
        while time.monotonic() - start < timeout_s:
            if not self.pids():
                return time.monotonic() - start, {}
            time.sleep(0.05)
        return time.monotonic() - start, self.pids()

    def tail(self, n: int = 40) -> str:
        with self._cond:
            return "\n".join(self.lines[-n:])


def launch(command: Sequence[str], *, env: dict[str, str] | None = None) -> Launched:
    """Start ``command`` in a session of its own (a Ctrl-C to its group does not reach the
    test), marked; its stderr is gathered."""
    mark = uuid.uuid4().hex
    full_env = {**(env or os.environ), MARK_VAR: mark, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.Popen(
        list(command),
        env=full_env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        errors="replace",
        start_new_session=True,
    )
    launched = Launched(proc, mark)

    def gather() -> None:
        for line in proc.stderr:
            with launched._cond:
                launched.lines.append(line.rstrip("\n"))
                launched._cond.notify_all()
        with launched._cond:
            launched._cond.notify_all()

    threading.Thread(target=gather, name="stderr", daemon=True).start()
    return launched


def kill_marked(mark: str) -> None:
    """After a failed test: leave nothing behind (only processes carrying this test's mark)."""
    for pid in marked_pids(mark):
        try:
            os.kill(pid, 9)
        except OSError:
            pass
