"""Test harness: real ``farside remote`` / ``farside local`` processes on loopback.

Each run gets its own free ports; the test talks to the sites through its own Zenoh
client session on the local site's router, exactly as any local-site program would.
"""

from __future__ import annotations

import os
import subprocess
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from collections.abc import Iterator

from common import processes
from common.keys import Keys, parse_alive_key
from common.linked_sites import site_link_args
from common.processes import farside_command, free_port
from common.messages import ServiceHealth
from common.node import Node, wait_for
from common.zenoh_session import ZenohConfig, link_endpoint, open_session

REMOTE_SERVICES = ("driver", "base", "camera_main")
LOCAL_SERVICES = ("monitor",)


def farside(*args: str) -> list[str]:
    return farside_command(*args, log_level=os.environ.get("FARSIDE_TEST_LOG", "warning"))


@dataclass
class Sites:
    remote_endpoint: str
    local_endpoint: str
    processes: dict[str, subprocess.Popen]
    node: Node
    alive: set[str] = field(default_factory=set)
    health: dict[str, ServiceHealth] = field(default_factory=dict)

    def wait_alive(self, names: set[str], timeout_s: float = 60.0) -> bool:
        return wait_for(lambda: names <= self.alive, timeout_s)

    def rejected(self, service: str) -> dict[str, int]:
        h = self.health.get(service)
        return dict(h.rejected) if h else {}


def start_sites(
    *, local: bool = True, local_args: tuple[str, ...] = (), link: str | None = None
) -> tuple[str, str, dict[str, subprocess.Popen]]:
    """The sites over ``link`` (tcp, udp; None: tcp), taking it as ``common.linked_sites`` passes it."""
    remote_ep, local_ep = link_endpoint(f"tcp/127.0.0.1:{free_port()}", link), f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    link_args = site_link_args(link=link, secure=None)
    procs = {"remote": subprocess.Popen(farside("remote", "--listen", remote_ep, *link_args), env=env)}
    if local:
        procs["local"] = subprocess.Popen(
            farside("local", "--connect", remote_ep, "--listen", local_ep, *link_args, *local_args), env=env
        )
    return remote_ep, local_ep, procs


def stop_process(p: subprocess.Popen, timeout_s: float = 15.0) -> int:
    """Stop a process a test started; one that had to be killed fails the test."""
    if not processes.stop_process(p, name=" ".join(p.args[2:5]), timeout_s=timeout_s):
        raise subprocess.TimeoutExpired(p.args, timeout_s)
    return p.returncode


@contextmanager
def running_sites(
    *, local: bool = True, test_name: str = "test_client", local_args: tuple[str, ...] = (), link: str | None = None
) -> Iterator[Sites]:
    """Both sites (or only the remote one) and a client; ``local_args`` go to ``farside local``."""
    remote_ep, local_ep, procs = start_sites(local=local, local_args=local_args, link=link)
    connect = local_ep if local else remote_ep
    try:
        with (
            open_session(ZenohConfig(mode="client", connect=(connect,))) as session,
            Node(session, keys=Keys(), site="local", name=test_name) as node,
        ):
            sites = Sites(remote_ep, local_ep, procs, node)

            def on_alive(key: str, up: bool) -> None:
                name = "/".join(parse_alive_key(key))
                (sites.alive.add if up else sites.alive.discard)(name)

            def on_health(msg: ServiceHealth) -> None:
                sites.health[f"{msg.site}/{msg.service}"] = msg

            node.watch_liveliness(node.keys.alive_pattern("*"), on_alive)
            node.subscribe(f"{node.keys.root}/health/**", ServiceHealth, on_health)
            wanted = {f"remote/{s}" for s in REMOTE_SERVICES} | (
                {f"local/{s}" for s in LOCAL_SERVICES} if local else set()
            )
            assert sites.wait_alive(wanted), f"services not up: {sorted(wanted - sites.alive)}"
            yield sites
    finally:
        for p in reversed(list(procs.values())):
            stop_process(p)


def children_of(pid: int) -> list[int]:
    """PIDs of the direct children of ``pid`` (from /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry))
    return out


def pid_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_gone(pids: list[int], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not any(pid_alive(p) for p in pids):
            return True
        time.sleep(0.05)
    return not any(pid_alive(p) for p in pids)
