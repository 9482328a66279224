"""Both sites on this machine, as two hosts would run them: remote ← (impairment proxy) ← local.

The one way the demo, the benchmark and the tests start a pair of sites: each site its
own ``farside`` process tree with its own router on a free loopback port, the local
router connected to the remote one either directly or through an :class:`ImpairmentProxy`.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from common.impairment.profile import ImpairmentProfile
from common.impairment.proxy import ImpairmentProxy
from common.processes import farside_command, free_port, start_child, stop_processes


@dataclass
class LinkedSites:
    remote_endpoint: str  # the remote site's router (clients of the robot's side connect here)
    local_endpoint: str  # the local site's router (the operator's clients connect here)
    remote: subprocess.Popen
    local: subprocess.Popen
    proxy: ImpairmentProxy | None  # on the router-to-router link, if the link is impaired
    stopped_cleanly: bool = True  # after exit: False if a site had to be killed


def _port(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


@contextmanager
def linked_sites(*, impairment: ImpairmentProfile | None = None, seed: int = 0, log_level: str = "warning",
                 remote_args: tuple[str, ...] = (), local_args: tuple[str, ...] = ()) -> Iterator[LinkedSites]:
    """Start the remote site, the proxy (with ``impairment``) and the local site; stop all on exit."""
    remote_ep, local_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    seeded = ("--seed", str(seed))
    remote = start_child(farside_command("remote", "--listen", remote_ep, *seeded, *remote_args,
                                              log_level=log_level), env=env)
    proxy = local = None
    try:
        link_ep = remote_ep
        if impairment is not None:
            proxy = ImpairmentProxy(listen=("127.0.0.1", 0), upstream=("127.0.0.1", _port(remote_ep)),
                                    profile=impairment).start()
            link_ep = proxy.endpoint
        local = start_child(farside_command("local", "--connect", link_ep, "--listen", local_ep, *seeded,
                                                 *local_args, log_level=log_level), env=env)
        sites = LinkedSites(remote_ep, local_ep, remote, local, proxy)
        yield sites
    finally:
        clean = all(stop_processes({"local site": local, "remote site": remote} if local is not None
                                   else {"remote site": remote}, timeout_s=15.0).values())
        if proxy is not None:
            proxy.stop()
        if local is not None:
            sites.stopped_cleanly = clean
