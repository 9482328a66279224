"""Starting and stopping farside processes from a launcher (the demo, the benchmark, tests)."""

from __future__ import annotations

import logging
import signal
import socket
import subprocess
import sys

log = logging.getLogger("farside")


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def farside_command(*args: str, log_level: str = "warning") -> list[str]:
    """The command line of ``farside ARGS`` with this interpreter."""
    return [sys.executable, "-m", "common.cli", "--log-level", log_level, *args]


def stop_process(process: subprocess.Popen, *, name: str = "process", timeout_s: float = 15.0) -> bool:
    """SIGTERM, then SIGKILL if it has not stopped in ``timeout_s``. True if it stopped by itself."""
    if process.poll() is not None:
        return True
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(timeout_s)
        return True
    except subprocess.TimeoutExpired:
        log.error("%s (pid %d) did not stop in %.0f s: killing it", name, process.pid, timeout_s)
        process.kill()
        process.wait()
        return False
