"""Starting and stopping farside processes from a launcher (the demo, the benchmark, tests).

Every process farside starts goes through :func:`start_child`, so none outlives its
parent: the kernel sends it SIGTERM when the parent dies, even by SIGKILL
(``PR_SET_PDEATHSIG``), and every farside process turns SIGTERM into a prompt stop.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

log = logging.getLogger("farside")
EXIT_BAD_SETTINGS = 78  # EX_CONFIG: a service refused its settings; restarting it would not help

_PR_SET_PDEATHSIG = 1  # from <sys/prctl.h>
# Loaded here, in the parent: a dlopen between fork and exec can deadlock on the loader lock.
_prctl = ctypes.CDLL(None, use_errno=True).prctl


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_or_free(port: int, host: str = "127.0.0.1") -> int:
    """``port`` if nothing listens on it now, else a free one (two demos on one machine)."""
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            return free_port()
    return port


def farside_command(*args: str, log_level: str = "warning") -> list[str]:
    """The command line of ``farside ARGS`` with this interpreter."""
    return [sys.executable, "-m", "common.cli", "--log-level", log_level, *args]


def die_with_parent(signum: int = signal.SIGTERM) -> Callable[[], None]:
    """A ``preexec_fn`` that makes the child get ``signum`` when its parent dies.

    The kernel's "parent" is the *thread* that forked: start children from a thread that
    lives as long as they should. If the parent died before the prctl took effect, the
    child has been reparented already and exits at once instead of running orphaned.
    """
    parent_pid = os.getpid()

    def preexec() -> None:  # runs in the child between fork and exec: no locks, no imports
        if _prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0) != 0:
            os._exit(126)
        if os.getppid() != parent_pid:
            os._exit(0)

    return preexec


def start_child(command: Sequence[str], **popen_kwargs: Any) -> subprocess.Popen:
    """``subprocess.Popen(command)`` for a child that dies with this process."""
    return subprocess.Popen(list(command), preexec_fn=die_with_parent(), **popen_kwargs)


def run_child(command: Sequence[str], *, timeout_s: float, **run_kwargs: Any) -> subprocess.CompletedProcess:
    """``subprocess.run(command)`` for a child that dies with this process."""
    return subprocess.run(list(command), preexec_fn=die_with_parent(), timeout=timeout_s, **run_kwargs)


def stop_processes(processes: dict[str, subprocess.Popen], *, timeout_s: float) -> dict[str, bool]:
    """SIGTERM to all at once, then SIGKILL to each that has not stopped ``timeout_s`` later.
    Per name: True if it stopped by itself (or had already)."""
    running = {name: p for name, p in processes.items() if p.poll() is None}
    for p in running.values():
        p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    clean = dict.fromkeys(processes, True)
    for name, p in running.items():
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.error("%s (pid %d) did not stop in %.1f s: killing it", name, p.pid, timeout_s)
            p.kill()
            p.wait()
            clean[name] = False
    return clean


def stop_process(process: subprocess.Popen, *, name: str = "process", timeout_s: float = 15.0) -> bool:
    """SIGTERM, then SIGKILL if it has not stopped in ``timeout_s``. True if it stopped by itself."""
    return stop_processes({name: process}, timeout_s=timeout_s)[name]
